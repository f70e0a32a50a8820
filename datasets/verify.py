"""Re-hash every file of a dataset against its manifest."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tpods_vision.datasets.format import MANIFEST, sha256_file
from tpods_vision.datasets.manifest import read_manifest, safe_path


@dataclass(frozen=True)
class VerifyReport:
    """Result of :func:`verify`.

    Attributes
    ----------
    checked : int
        Files listed in the manifest.
    missing : tuple of str
        Listed but absent.
    corrupt : tuple of str
        Present but with another size or SHA-256.
    extra : tuple of str
        Present on disk but not listed (temporary files of a killed run included).
    """

    checked: int
    missing: tuple[str, ...]
    corrupt: tuple[str, ...]
    extra: tuple[str, ...]

    @property
    def ok(self) -> bool:
        """True when nothing is missing, corrupt or extra."""
        return not (self.missing or self.corrupt or self.extra)


def verify(root: str | Path, progress: bool = False) -> VerifyReport:
    """Check the files of dataset ``root`` against its manifest (size, then SHA-256)."""
    from tpods_vision.report import progress as _progress

    root = Path(root)
    man = read_manifest(root)
    missing, corrupt = [], []
    for rel, entry in _progress(sorted(man["files"].items()), enabled=progress, unit="file",
                           desc="verify"):
        p = safe_path(root, rel)
        if not p.is_file():
            missing.append(rel)
        elif p.stat().st_size != entry["bytes"] or sha256_file(p) != entry["sha256"]:
            corrupt.append(rel)
    from tpods_vision.datasets.randomise import check_dataset

    # domain-randomisation records: present, listed, readable, one row per frame x camera
    corrupt += [rel for rel in check_dataset(root, man) if rel not in missing + corrupt]
    listed = set(man["files"]) | {MANIFEST}
    extra = sorted(p.relative_to(root).as_posix() for p in root.rglob("*")
                   if (p.is_file() or p.is_symlink())
                   and p.relative_to(root).as_posix() not in listed)
    return VerifyReport(len(man["files"]), tuple(missing), tuple(corrupt), tuple(extra))
