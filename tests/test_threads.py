"""One BLAS thread in a process that imports tpods_vision (tpods_vision/threads.py),
read back from the BLAS libraries themselves (threadpoolctl), in fresh interpreters:
whichever of NumPy / tpods_vision comes first, and a user's OPENBLAS_NUM_THREADS kept."""

from __future__ import annotations

import json
import os
import subprocess
import sys

PROBE = """
import json, sys
for name in sys.argv[1:]:
    __import__(name)
import scipy.linalg
from threadpoolctl import threadpool_info
print(json.dumps([i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]))
"""


def _threads(order, env_threads=None):
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if env_threads is not None:
        env["OPENBLAS_NUM_THREADS"] = env_threads
    out = subprocess.run([sys.executable, "-c", PROBE, *order], env=env, check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out)


def test_one_blas_thread_whatever_the_import_order():
    for order in (["tpods_vision", "numpy"], ["numpy", "tpods_vision"]):
        got = _threads(order)
        assert got and all(n == 1 for n in got), (order, got)


def test_a_users_thread_count_is_kept():
    got = _threads(["numpy", "tpods_vision"], env_threads="2")
    assert got and all(n == 2 for n in got), got
