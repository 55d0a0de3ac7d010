"""Importing fftmre makes numba's OpenMP threads sleep between parallel regions, unless the user chose."""
import os
import subprocess
import sys

import pytest

PROBE = ("import os, fftmre, numba; numba.set_num_threads(1); print(os.environ.get('OMP_WAIT_POLICY'), "
         "numba.threading_layer())")


@pytest.mark.parametrize("given, expected", [(None, "PASSIVE"), ("ACTIVE", "ACTIVE")])
def test_omp_wait_policy_set_before_numba_starts_its_threads(given, expected):
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if given is not None:
        env["OMP_WAIT_POLICY"] = given
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    policy, layer = out.stdout.split()
    assert policy == expected
    assert layer in ("omp", "tbb", "workqueue")
