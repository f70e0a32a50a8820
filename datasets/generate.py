"""Dataset generation: shards (one per sequence) on local processes or a Dask cluster.

Determinism: a shard's content is a function of (recipe, sequence index) only
(:mod:`datasets.plan`), each file is encoded deterministically (:mod:`datasets.format`),
and the manifest is assembled from the shards' completion markers in sequence order.
So the directory is bit-identical for any number of workers and either backend.

Crash safety: every file is written to a temporary name in its folder and renamed.
A shard is done when its marker ``shards/seq_K.done`` exists (written, with fsync,
after all its files) and the files it lists have their recorded sizes; on resume,
other shards are redone from scratch (their leftover files removed first) and
finished shards are not touched.
``manifest.json`` is written last, so its presence means the dataset is complete.

One writer at a time: :func:`generate` and :func:`repair` hold an exclusive ``flock``
on the dataset folder itself (no lock file to list or leave behind; the kernel drops
it when the process dies), and a second writer is refused with a one-line message.
Workers die with their parent: each local worker asks the kernel for SIGKILL when its
parent (the fork server, which exits when this process does) dies
(``PR_SET_PDEATHSIG``), and a watchdog thread exits the worker when the generating
process is gone, so ``kill -9`` of ``tpods dataset generate`` leaves no process
writing into the folder.

Workers start by ``forkserver`` (or ``spawn``), never plain ``fork``: EGL contexts do
not survive ``fork``. Each
worker process (or Dask worker thread) creates its renderer once and reuses it for
every shard it is given. Only JSON-compatible values (the recipe as canonical JSON,
the output path, the sequence index) cross process boundaries.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os
import platform
import signal
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tpods_vision.datasets.format import (
    FORMAT_VERSION,
    MANIFEST,
    RECIPE,
    DatasetError,
    canonical_json,
    encode_png,
    image_path,
    marker_path,
    truth_bytes,
    truth_path,
)
from tpods_vision.datasets.plan import plan_sequence
from tpods_vision.datasets.recipe import Recipe, recipe_from_dict

from tpods_vision.geometry import invert
from tpods_vision.io import write_bytes
from tpods_vision.vision.rig import module_tags

_LOCAL = threading.local()


@dataclass(frozen=True)
class GenerateResult:
    """Outcome of :func:`generate`.

    Attributes
    ----------
    out : Path
        Dataset directory.
    shards_total, shards_done_before, shards_generated : int
        Shard counts: in the recipe, already complete when the run began, made now.
    frames_generated : int
        Instants rendered by this run (each renders every camera).
    images_generated : int
        Camera images written by this run.
    seconds : float
        Wall-clock time of the run [s].
    """

    out: Path
    shards_total: int
    shards_done_before: int
    shards_generated: int
    frames_generated: int
    images_generated: int
    seconds: float


def _renderer(recipe_json: str):
    """The calling process's (thread's) renderer for this recipe, created once."""
    cache = getattr(_LOCAL, "renderers", None)
    if cache is None:
        cache = _LOCAL.renderers = {}
    if recipe_json not in cache:
        from tpods_vision.datasets.render import DatasetRenderer

        cache.clear()  # one live renderer per worker (GL resources are large)
        cache[recipe_json] = DatasetRenderer(recipe_from_dict(json.loads(recipe_json)))
    return cache[recipe_json]


def shard_files(recipe: Recipe, sequence: int) -> list[str]:
    """Relative paths of every file shard ``sequence`` writes (marker last)."""
    F = recipe.dataset.frames_per_sequence
    files = [image_path(c, sequence * F + i) for i in range(F) for c in recipe.cameras]
    if recipe.randomise.active:  # domain randomisation records (datasets.randomise)
        from tpods_vision.datasets.randomise import random_path

        files.append(random_path(sequence))
    return files + [truth_path(sequence), marker_path(sequence)]


def _clean_partial(out: Path, recipe: Recipe, sequence: int) -> None:
    """Remove whatever an interrupted attempt at ``sequence`` left behind."""
    files = shard_files(recipe, sequence)
    for rel in [files[-1], *files[:-1]]:  # the marker first: a shard is never half-done
        p = out / rel
        if p.exists():
            p.unlink()


def build_rows(recipe: Recipe, sequence: int, index: int, t: float,
               truth: dict[str, Any]) -> list[dict[str, Any]]:
    """Ground-truth table rows (one per camera) of one instant from the renderer's truth.

    Derived columns: ``T_c_b = inv(T_w_c) T_w_b`` (each module in this camera) and
    ``T_o_t = inv(T_w_o) T_w_b`` (each module in the frame of the module carrying
    this camera).
    """
    frame = sequence * recipe.dataset.frames_per_sequence + index
    T_w_b = {m["module"]: np.asarray(m["T_w_b"], dtype=np.float64) for m in truth["modules"]}
    states = {m["module"]: np.asarray(m["state"], dtype=np.float64) for m in truth["modules"]}
    rows = []
    for cam in recipe.cameras:
        c = truth["cameras"][cam]
        T_c_w = invert(np.asarray(c["T_w_c"], dtype=np.float64))
        T_o_w = invert(T_w_b[c["module"]])
        mods = [{"module": k, "T_w_b": T_w_b[k], "state": states[k], "T_c_b": T_c_w @ T_w_b[k],
                 "T_o_t": T_o_w @ T_w_b[k]} for k in sorted(T_w_b)]
        rows.append({"frame": frame, "sequence": sequence, "index": index, "time_s": float(t),
                     "camera": cam, "module": c["module"], "face": c["face"],
                     "image": image_path(cam, frame), "T_w_c": c["T_w_c"], "T_b_c": c["T_b_c"],
                     "modules": mods, "tags": c["tags"]})
    return rows


def _write_shard_file(path: Path, data: bytes) -> None:
    """Write one shard file whole or not at all: temporary name, then ``os.replace``.

    No fsync per file (it tripled the cost of a QQVGA image here): a killed process
    loses nothing the kernel has accepted, and a power cut can at worst tear files of
    shards whose marker is on disk; resume checks those files' sizes and ``verify``
    their hashes. Markers and the manifest are written with fsync
    (``tpods_vision.io.write_bytes``).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _shard_intact(out: Path, sequence: int) -> bool:
    """Whether shard ``sequence`` has its marker and every file it lists, at full size."""
    mp_ = out / marker_path(sequence)
    if not mp_.exists():
        return False
    try:
        marker = json.loads(mp_.read_bytes())
        return all((out / rel).stat().st_size == e["bytes"]
                   for rel, e in marker["files"].items())
    except (OSError, ValueError, KeyError, TypeError):
        return False


_WRITER: Any = None


def _writer() -> Any:
    """This process's single writer thread (PNG encoding, hashing, file writes)."""
    global _WRITER
    if _WRITER is None:
        from concurrent.futures import ThreadPoolExecutor

        _WRITER = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tpods-dataset-writer")
    return _WRITER


def _encode_write(root: Path, rel: str, image: np.ndarray, level: int) -> tuple[str, str, int]:
    """Encode one image as PNG, write it atomically; return (path, SHA-256, size)."""
    from tpods_vision.datasets.format import sha256_bytes

    data = encode_png(image, level)
    _write_shard_file(root / rel, data)
    return rel, sha256_bytes(data), len(data)


def generate_shard(out: str, recipe_json: str, sequence: int,
                   on_frame: Callable[[int], None] | None = None) -> str:
    """Render and write shard ``sequence``; return its marker as JSON text.

    Runs in a worker. Leftovers of an earlier attempt are removed first; the marker
    (file list with SHA-256 and sizes, camera calibration of the shard) is written last.
    PNG encoding and writing of frame i run on a writer thread while frame i + 1
    renders (each file's bytes depend only on its image, so order does not matter).
    """
    recipe = recipe_from_dict(json.loads(recipe_json))
    root = Path(out)
    _clean_partial(root, recipe, sequence)
    renderer = _renderer(recipe_json)
    plan = plan_sequence(recipe, sequence)
    files: dict[str, dict[str, Any]] = {}
    rows: list[dict[str, Any]] = []
    cameras: dict[str, Any] = {}
    level = recipe.dataset.png_compression
    from tpods_vision.datasets.format import sha256_bytes

    writer = _writer()
    inflight: list = []

    def finish(futs: list) -> None:
        for f in futs:
            rel, digest, size = f.result()
            files[rel] = {"sha256": digest, "bytes": size}
        if futs and on_frame is not None:
            on_frame(1)

    draws = renderer.draws(plan)   # domain randomisation (None: off)
    for i in range(len(plan.times)):
        images, truth = renderer.render_instant(plan, i, None if draws is None else draws[i])
        finish(inflight)  # frame i-1's files are written while frame i renders
        rows += build_rows(recipe, sequence, i, float(plan.times[i]), truth)
        frame = sequence * recipe.dataset.frames_per_sequence + i
        inflight = [writer.submit(_encode_write, root, image_path(cam, frame), images[cam],
                                  level) for cam in recipe.cameras]
        if i == 0:
            cameras = {cam: {"intrinsics": truth["cameras"][cam]["intrinsics"],
                             "T_b_c": truth["cameras"][cam]["T_b_c"]} for cam in recipe.cameras}
    finish(inflight)
    if draws is not None:
        from tpods_vision.datasets.randomise import random_path, record_bytes, record_rows

        intr = renderer.renderer.intrinsics
        rdata = record_bytes(record_rows(recipe, sequence, draws, intr.width, intr.height))
        _write_shard_file(root / random_path(sequence), rdata)
        files[random_path(sequence)] = {"sha256": sha256_bytes(rdata), "bytes": len(rdata)}
    data = truth_bytes(rows)
    _write_shard_file(root / truth_path(sequence), data)
    files[truth_path(sequence)] = {"sha256": sha256_bytes(data), "bytes": len(data)}
    marker = {"sequence": sequence, "frames": len(plan.times), "cameras": cameras,
              "files": dict(sorted(files.items()))}
    text = canonical_json(marker)
    write_bytes(root / marker_path(sequence), text)
    return text.decode("utf-8")


_PROGRESS: Any = None  # per-worker queue of finished-frame counts (local pool only)


def _die_with_parent(owner_pid: int) -> None:
    """Make this worker process end when its parent or the generating process dies.

    ``PR_SET_PDEATHSIG`` (Linux ``prctl(2)``): SIGKILL when the parent (the fork server
    or the generating process itself) exits. A daemon thread also polls, every 0.2 s,
    that the parent is unchanged and ``owner_pid`` (the generating process) is alive,
    and ends the worker with ``os._exit`` otherwise (covers non-Linux and a parent
    that died before the ``prctl`` call).
    """
    ppid = os.getppid()
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass

    def watch() -> None:
        while True:
            time.sleep(0.2)
            try:
                os.kill(owner_pid, 0)
                alive = os.getppid() == ppid
            except ProcessLookupError:
                alive = False
            except PermissionError:  # pragma: no cover - pid reused by another user
                alive = False
            if not alive:
                os._exit(70)

    threading.Thread(target=watch, name="tpods-parent-watchdog", daemon=True).start()
    if os.getppid() != ppid:  # pragma: no cover - parent died during start-up
        os._exit(70)


def _init_worker(queue: Any, single_thread: bool, owner_pid: int | None = None) -> None:
    """Process-pool initializer: die with the generating process (``owner_pid``),
    remember the progress queue; with several workers, keep OpenCV and Mesa's llvmpipe
    rasteriser to one thread each (they default to one thread per CPU, so N workers
    would oversubscribe the machine N times)."""
    global _PROGRESS
    if owner_pid is not None:
        _die_with_parent(owner_pid)
    _PROGRESS = queue
    if single_thread:
        import cv2

        os.environ["LP_NUM_THREADS"] = "1"  # read when the EGL context is created
        cv2.setNumThreads(1)


def _shard_entry(out: str, recipe_json: str, sequence: int) -> int:
    """Pool / Dask entry point: generate one shard, return its frame count."""
    q = _PROGRESS
    marker = json.loads(generate_shard(out, recipe_json, sequence,
                                       on_frame=None if q is None else q.put))
    return int(marker["frames"])


_PRELOAD = ["tpods_vision.datasets.generate", "tpods_vision.datasets.render",
            "tpods_vision.rendering.renderer", "cv2",
            "pyarrow.parquet", "scipy.spatial.transform"]


def _mp_context() -> Any:
    """``forkserver`` (Linux/macOS) with the heavy modules preloaded, else ``spawn``.

    The fork server imports modules but never creates a GL context, so every worker
    forked from it starts without EGL state (EGL contexts do not survive fork) and
    creates its own; preloading halves the pool's start-up here (4.8 -> 2.4 s).
    """
    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(_PRELOAD)
        return ctx
    return mp.get_context("spawn")


def warm_worker(recipe_json: str) -> int:
    """Build this process's renderer for a recipe (pool warm-up; returns the pid)."""
    _renderer(recipe_json)
    return os.getpid()


def _run_local(out: str, recipe_json: str, pending: list[int], workers: int,
               bar: Any) -> None:
    """Shards on a pool of worker processes; per-frame progress through a queue."""
    import queue as _queue

    ctx = _mp_context()
    q = ctx.Queue()
    shown = 0

    def drain() -> None:
        nonlocal shown
        while True:
            try:
                k = q.get_nowait()
            except _queue.Empty:
                return
            bar.update(k)
            shown += k

    with ProcessPoolExecutor(max_workers=min(workers, len(pending)), mp_context=ctx,
                             initializer=_init_worker,
                             initargs=(q, min(workers, len(pending)) > 1,
                                       os.getpid())) as pool:
        remaining = {pool.submit(_shard_entry, out, recipe_json, s) for s in pending}
        total = 0
        while remaining:
            done, remaining = wait(remaining, timeout=0.2, return_when=FIRST_COMPLETED)
            for f in done:
                total += f.result()
            drain()
    time.sleep(0.05)
    drain()
    if total > shown:  # messages still in flight: the count returned is authoritative
        bar.update(total - shown)


def _remove_temporaries(out: Path) -> None:
    """Delete temporary files (``.name.XXXX.tmp``) left by a killed writer."""
    for p in out.rglob(".*.tmp"):
        if p.is_file():
            p.unlink()


def _versions() -> dict[str, str]:
    import cv2
    import pyarrow

    import tpods_vision

    return {"tpods_vision": tpods_vision.__version__, "numpy": np.__version__,
            "opencv": cv2.__version__, "pyarrow": pyarrow.__version__,
            "python": platform.python_version()}


def build_manifest(out: Path, recipe: Recipe) -> dict[str, Any]:
    """Assemble the manifest from the completion markers (all must exist)."""
    files: dict[str, dict[str, Any]] = {}
    rec = canonical_json(recipe.to_dict())
    files[RECIPE] = {"sha256": _sha(rec), "bytes": len(rec)}
    first: dict[str, Any] | None = None
    for s in range(recipe.dataset.sequences):
        mp_ = out / marker_path(s)
        raw = mp_.read_bytes()
        marker = json.loads(raw)
        if first is None:
            first = marker
        files.update(marker["files"])
        files[marker_path(s)] = {"sha256": _sha(raw), "bytes": len(raw)}
    assert first is not None
    edge = 0.10
    tags = {str(k): [{"id": t.tag_id, "face": t.face, "edge_m": t.edge_m, "T_b_t": t.T_b_t}
                     for t in module_tags(k, recipe.rig, edge)]
            for k in range(recipe.scene.modules)}
    F = recipe.dataset.frames_per_sequence
    return {
        "format_version": FORMAT_VERSION,
        "generator": _versions(),
        "name": recipe.dataset.name,
        "seed": recipe.dataset.seed,
        "recipe": recipe.to_dict(),
        "world_frame": "table centre, z up; module body origin at the cube centre, z = edge/2",
        "module_edge_m": edge,
        "counts": {"sequences": recipe.dataset.sequences, "frames_per_sequence": F,
                   "frames": recipe.n_frames, "cameras": len(recipe.cameras),
                   "images": recipe.n_frames * len(recipe.cameras),
                   "files": len(files) + 1},
        "cameras": {cam: {"module": int(cam[1:cam.index("/")]), "face": cam.split("/")[1],
                          **first["cameras"][cam]} for cam in recipe.cameras},
        "tags": tags,
        "truth": [truth_path(s) for s in range(recipe.dataset.sequences)],
        "files": dict(sorted(files.items())),
    }


def _sha(data: bytes) -> str:
    from tpods_vision.datasets.format import sha256_bytes

    return sha256_bytes(data)


@contextlib.contextmanager
def dataset_lock(out: Path) -> Iterator[None]:
    """Hold an exclusive lock on dataset folder ``out`` (``flock`` on the folder).

    Raises
    ------
    DatasetError
        Another process (a ``generate`` or ``repair``) holds it.
    """
    import fcntl

    fd = os.open(out, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DatasetError(f"{out}: another `tpods dataset generate` or `verify --repair` "
                               "is writing this dataset; wait for it to end or use another "
                               "--out") from None
        yield
    finally:
        os.close(fd)  # releases the lock


def check_scheduler(address: str, timeout_s: float = 5.0) -> None:
    """Refuse an unreachable Dask scheduler address in seconds, before any work.

    ``tcp://host:port`` (or ``host:port``) is probed with a TCP connection; other
    schemes are left to Dask.
    """
    import socket
    from urllib.parse import urlsplit

    from tpods_vision.config import InputError

    url = urlsplit(address if "://" in address else f"tcp://{address}")
    if url.scheme != "tcp":
        return
    try:
        host, port = url.hostname, url.port
    except ValueError:
        host, port = None, None
    if not host or port is None:
        raise InputError(f"--scheduler {address!r}: expected tcp://HOST:PORT")
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as e:
        raise InputError(f"--scheduler {address}: cannot connect "
                         f"({e.strerror or type(e).__name__})") from None


def _prepare(out: Path, recipe: Recipe) -> None:
    """Create ``out`` or check that it was started with the same recipe."""
    out.mkdir(parents=True, exist_ok=True)
    rec = canonical_json(recipe.to_dict())
    rp = out / RECIPE
    if rp.exists():
        if rp.read_bytes() != rec:
            raise DatasetError(f"{out}: holds a dataset of a different recipe ({rp}); "
                             "use a new --out directory")
    else:
        others = [p for p in out.iterdir() if not p.name.startswith(".")]
        if others:
            raise DatasetError(f"{out}: not empty and not a dataset directory; use a new --out")
        write_bytes(rp, rec)


def generate(recipe: Recipe, out: str | Path, workers: int = 1, scheduler: str | None = None,
             progress: bool = True, client: Any = None) -> GenerateResult:
    """Generate (or resume) the dataset of ``recipe`` into ``out``.

    Parameters
    ----------
    recipe : Recipe
        What to generate.
    out : path
        Dataset directory (created; a partial dataset of the same recipe is resumed).
    workers : int
        Local worker processes (``forkserver``/``spawn`` start); 1 renders in this process.
    scheduler : str, optional
        Address of a running Dask distributed scheduler; shards become Dask tasks.
        Workers must see ``out`` at the same path (a shared filesystem).
    progress : bool
        Show a tqdm bar (frames, frames/s, ETA) on stderr.
    client : distributed.Client, optional
        An existing Dask client (used instead of ``scheduler``; e.g. a LocalCluster's).
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    out = Path(out).resolve()
    if scheduler is not None and client is None:
        check_scheduler(scheduler)
    out.mkdir(parents=True, exist_ok=True)
    with dataset_lock(out):
        return _generate_locked(recipe, out, workers, scheduler, progress, client)


def _generate_locked(recipe: Recipe, out: Path, workers: int, scheduler: str | None,
                     progress: bool, client: Any) -> GenerateResult:
    """:func:`generate` with the folder's lock held."""
    _prepare(out, recipe)
    _remove_temporaries(out)
    t0 = time.perf_counter()
    S, F = recipe.dataset.sequences, recipe.dataset.frames_per_sequence
    pending = [s for s in range(S) if not _shard_intact(out, s)]
    rj = recipe.to_json()
    from tpods_vision.report import progress as _progress

    bar = _progress(total=S * F, initial=(S - len(pending)) * F, unit="frame", enabled=progress,
               desc="dataset", smoothing=0.1)
    try:
        if scheduler is not None or client is not None:
            _run_dask(str(out), rj, pending, scheduler, client, bar)
        elif workers == 1 or len(pending) <= 1:
            for s in pending:
                generate_shard(str(out), rj, s, on_frame=bar.update)
        else:
            _run_local(str(out), rj, pending, workers, bar)
    finally:
        bar.close()
    manifest = build_manifest(out, recipe)
    from tpods_vision.datasets.card import add_card

    manifest = add_card(out, manifest)  # README.md + contact sheet, listed in the manifest
    write_bytes(out / MANIFEST, canonical_json(manifest))
    n_cam = len(recipe.cameras)
    return GenerateResult(out, S, S - len(pending), len(pending), len(pending) * F,
                          len(pending) * F * n_cam, time.perf_counter() - t0)


def _run_dask(out: str, recipe_json: str, pending: list[int], scheduler: str | None,
              client: Any, bar: Any) -> None:
    """Submit one Dask task per pending shard and wait for all of them."""
    from distributed import Client
    from distributed import as_completed as dask_completed

    own = client is None
    if own:
        client = Client(scheduler, timeout="10s")
    try:
        tag = _sha((recipe_json + "\0" + out).encode())[:12]  # unique per recipe and --out
        futs = [client.submit(_shard_entry, out, recipe_json, s, key=f"tpods-shard-{tag}-{s}",
                              pure=False, retries=1) for s in pending]
        for f in dask_completed(futs):
            bar.update(f.result())
    finally:
        if own:
            client.close()


@dataclass(frozen=True)
class RepairResult:
    """Outcome of :func:`repair`.

    Attributes
    ----------
    bad_files : tuple of str
        Files ``verify`` found missing or corrupt (or all, if the manifest was unreadable).
    shards_repaired : tuple of int
        Sequences regenerated.
    removed : tuple of str
        Leftover temporary files removed (``verify``'s "extra" ``.*.tmp`` files).
    generate : GenerateResult
        The regeneration run.
    """

    bad_files: tuple[str, ...]
    shards_repaired: tuple[int, ...]
    removed: tuple[str, ...]
    generate: GenerateResult


def repair(out: str | Path, workers: int = 1, scheduler: str | None = None,
           progress: bool = True) -> RepairResult:
    """Regenerate exactly the shards of ``out`` with missing or corrupt files.

    The recipe comes from ``shards/recipe.json`` (its own corruption cannot be
    repaired). A shard is bad if any file it writes (images, truth table, marker) is
    missing or has another size or SHA-256 than the manifest lists; its files are
    removed and the shard is rendered again, which gives the same bytes as a clean run
    (a shard depends on the recipe and its index only), and the manifest is rebuilt.
    An unreadable manifest is rebuilt from the markers (shards whose marker is bad are
    regenerated). Extra files other than writer temporaries are left alone (and still
    reported by ``verify``).
    """
    from tpods_vision.datasets.manifest import read_manifest
    from tpods_vision.datasets.verify import verify

    out = Path(out).resolve()
    rp = out / RECIPE
    if not rp.is_file():
        raise DatasetError(f"{rp}: missing: not a dataset directory (nothing to repair)")
    if scheduler is not None:
        check_scheduler(scheduler)
    with dataset_lock(out):
        try:
            recipe = recipe_from_dict(json.loads(rp.read_bytes()))
        except (ValueError, UnicodeDecodeError) as e:
            raise DatasetError(f"{rp}: unreadable recipe, cannot repair ({e})") from None
        bad: set[str] = set()
        extra: list[str] = []
        try:
            man = read_manifest(out)
        except DatasetError:
            man = None
        if man is not None:
            rep = verify(out)
            bad = set(rep.missing) | set(rep.corrupt)
            extra = list(rep.extra)
            if RECIPE in bad:
                raise DatasetError(f"{rp}: does not match the manifest; cannot repair")
        else:  # rebuild the manifest; markers decide (resume semantics)
            (out / MANIFEST).unlink(missing_ok=True)
        S = recipe.dataset.sequences
        shards = tuple(s for s in range(S) if bad & set(shard_files(recipe, s)))
        for s in shards:
            _clean_partial(out, recipe, s)
        removed = tuple(e for e in extra if Path(e).name.startswith(".")
                        and Path(e).name.endswith(".tmp"))
        if shards or man is None:
            (out / MANIFEST).unlink(missing_ok=True)  # complete again only when rebuilt
        res = _generate_locked(recipe, out, max(1, workers), scheduler, progress, None)
    return RepairResult(tuple(sorted(bad)), shards, removed, res)


def default_workers() -> int:
    """A sensible local worker count: the CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)
