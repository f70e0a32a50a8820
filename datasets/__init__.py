"""Synthetic datasets: generate, store, verify, load (installed as ``tpods_vision.datasets``;
Hugging Face's ``datasets`` can sit beside it, see FORMAT.md).

Public API::

    datasets.open(DIR) -> Dataset             # datasets.loader
    datasets.load_recipe(PATH) -> Recipe      # datasets.recipe
    datasets.generate(recipe, out, workers=1, scheduler=None) -> GenerateResult
    datasets.verify(DIR) -> VerifyReport
    datasets.export_bop(dataset, out) -> counts
    datasets.pose_records(dataset) -> iterator of pose_accuracy_table records

Submodules are imported on first use, so ``import tpods_vision.datasets`` stays cheap.
"""

from __future__ import annotations

import sys
import types
from typing import Any

__all__ = ["open", "load_recipe", "generate", "verify", "export_bop", "pose_records",
           "FORMAT_VERSION"]

FORMAT_VERSION = 1


def open(root: Any):  # noqa: A001 - the API the issue asks for: datasets.open(DIR)
    """Open a dataset directory (see :func:`datasets.loader.open_dataset`)."""
    from tpods_vision.datasets.loader import open_dataset

    return open_dataset(root)


def load_recipe(path: Any):
    """Read and validate a recipe TOML (see :func:`datasets.recipe.load_recipe`)."""
    from tpods_vision.datasets.recipe import load_recipe as _load

    return _load(path)


def generate(recipe: Any, out: Any, workers: int = 1, scheduler: str | None = None,
             progress: bool = True, client: Any = None):
    """Generate or resume a dataset (see :func:`datasets.generate.generate`)."""
    from tpods_vision.datasets.generate import generate as _gen

    return _gen(recipe, out, workers=workers, scheduler=scheduler, progress=progress,
                client=client)


def verify(root: Any, progress: bool = False):
    """Re-hash a dataset against its manifest (see :func:`datasets.verify.verify`)."""
    from tpods_vision.datasets.verify import verify as _verify

    return _verify(root, progress=progress)


def export_bop(dataset: Any, out: Any, **kwargs: Any):
    """Export to the BOP layout (see :func:`datasets.bop.export_bop`)."""
    from tpods_vision.datasets.bop import export_bop as _export

    return _export(dataset, out, **kwargs)


def pose_records(dataset: Any, **kwargs: Any):
    """Pose-evaluation records of a dataset (see :func:`datasets.evaluate.pose_records`)."""
    from tpods_vision.datasets.evaluate import pose_records as _records

    return _records(dataset, **kwargs)



class _Package(types.ModuleType):
    """This package's module type. Importing the submodule ``generate`` or ``verify``
    (``from tpods_vision.datasets.verify import check``) binds it as an attribute of the
    package, which would replace the public function of the same name; the functions stay
    (the submodules remain in ``sys.modules``)."""

    def __setattr__(self, name: str, value: Any) -> None:
        if name in _FUNCTIONS_NAMED_LIKE_SUBMODULES and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


_FUNCTIONS_NAMED_LIKE_SUBMODULES = ("generate", "verify")
sys.modules[__name__].__class__ = _Package
