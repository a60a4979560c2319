"""``import mri3d`` runs BLAS single-threaded unless the user said otherwise (mri3d.BLAS_THREADS_VARIABLE)."""

import json
import os
import subprocess
import sys

import pytest

PROBE = """
import json, sys
first = sys.argv[1]
if first == "numpy":
    import numpy
import mri3d
import numpy, scipy.linalg
from threadpoolctl import threadpool_info
print(json.dumps({"variable": __import__("os").environ.get("OPENBLAS_NUM_THREADS"),
                  "threads": {i["prefix"]: i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"
                              and "scipy_openblas" in i["prefix"]}}))
"""


def probe(first: str, **env) -> dict:
    clean = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    done = subprocess.run([sys.executable, "-c", PROBE, first], capture_output=True, text=True, check=True,
                          env={**clean, **env})
    return json.loads(done.stdout)


@pytest.mark.parametrize("first", ["mri3d", "numpy"])
def test_numpy_and_scipy_blas_run_one_thread_whichever_is_imported_first(first):
    found = probe(first)
    assert found["variable"] == "1"
    assert found["threads"] and set(found["threads"].values()) == {1}, found


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="OpenBLAS never uses more threads than cores")
def test_a_users_own_setting_is_kept():
    found = probe("numpy", OPENBLAS_NUM_THREADS="2")
    assert found["variable"] == "2"
    assert set(found["threads"].values()) == {2}, found
