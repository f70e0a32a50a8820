import os

import numpy as np
import pytest
from hypothesis import settings

# No per-example deadline (timings vary on a shared 2-core machine); in CI the examples
# are derandomised so a run is reproducible, locally hypothesis keeps exploring.
settings.register_profile("tpods", deadline=None, derandomize=bool(os.environ.get("CI")))
settings.load_profile("tpods")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
