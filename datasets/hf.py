"""A dataset's ground truth as a Hugging Face ``datasets`` dataset (optional package).

Hugging Face ``datasets`` is not a dependency of tpods-vision; install it beside
(``pip install datasets``). The dataset folder is already what it reads: the card
(``README.md``) names ``truth/*.parquet`` in its ``configs`` front matter, so the
one-liner is::

    import datasets; truth = datasets.load_dataset("DIR", split="train")

(equivalently ``datasets.load_dataset("parquet", data_files="DIR/truth/*.parquet",
split="train")``, which also works for a dataset written before the card existed).
One row per (frame, camera) with the columns of ``datasets/FORMAT.md``: matrices are
``List(float64, length=16)`` (row-major 4x4), ``modules`` and ``tags`` lists of
structs, ``image`` the PNG's path relative to DIR. :func:`load_truth` does the same
from the manifest's table list and, with ``images=True``, turns ``image`` into a
``datasets.Image()`` column that decodes the PNG.

This module is ``tpods_vision.datasets.hf``; ``import datasets`` inside it is the
Hugging Face package (absolute import), unless a folder named ``datasets`` shadows it
on ``sys.path`` (e.g. running Python from a checkout of this repository): then a
one-line error says so.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tpods_vision.datasets.format import DatasetError


def _hf() -> Any:
    """The Hugging Face ``datasets`` module, or a one-line error."""
    try:
        import datasets as hf
    except ImportError:
        raise DatasetError("Hugging Face `datasets` is not installed (pip install datasets)") \
            from None
    if not callable(getattr(hf, "load_dataset", None)):
        raise DatasetError(f"`import datasets` found {getattr(hf, '__file__', hf)}, not Hugging "
                           "Face datasets (a folder named 'datasets' on sys.path shadows it)")
    return hf


def truth_files(root: str | Path) -> list[str]:
    """Absolute paths of the dataset's ground-truth tables, in sequence order."""
    from tpods_vision.datasets.manifest import read_manifest, safe_path

    root = Path(root)
    man = read_manifest(root)
    return [str(safe_path(root, rel, "truth table").resolve()) for rel in man["truth"]]


def load_truth(root: str | Path, images: bool = False, cache_dir: str | Path | None = None,
               split: str = "train") -> Any:
    """The ground truth of dataset ``root`` as a Hugging Face ``datasets.Dataset``.

    Parameters
    ----------
    root : path
        Dataset directory (its manifest lists the tables).
    images : bool
        Replace the relative ``image`` path by an absolute one cast to ``datasets.Image()``
        (rows then decode their PNG as a PIL image).
    cache_dir : path, optional
        Hugging Face's cache folder (default: its own, ``~/.cache/huggingface``).
    split : str
        Split name given to the rows.
    """
    hf = _hf()
    root = Path(root).resolve()
    ds = hf.load_dataset("parquet", data_files={split: truth_files(root)}, split=split,
                         cache_dir=None if cache_dir is None else str(cache_dir))
    if images:
        ds = ds.map(lambda r: {"image": str(root / r["image"])})
        ds = ds.cast_column("image", hf.Image())
    return ds
