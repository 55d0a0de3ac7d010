"""bench/studies/eigen_scaling.py measures the spectrum of the preconditioned Newton operator by
symbols (homogeneous cells) and by Lanczos (SC cells): both against the dense spectrum of the
solver's own operators on small grids."""
import os
import sys
import warnings

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from bench.studies.spectrum import _dense, preconditioned_spectrum  # noqa: E402
from bench.studies import eigen_scaling as es  # noqa: E402


def test_stencil_symbol_is_the_operator():
    chk = es.check_symbols(n=10, F33=0.85)
    assert chk["operator_F33=1.0"] < 1e-12
    assert chk["operator_F33=0.85"] < 1e-12
    assert abs(chk["outside_stencil_F33=1.0"]) < 1e-12
    assert chk["preconditioner_u"] < 1e-10
    assert chk["pdiag_rel"] < 1e-12


@pytest.mark.parametrize("F33", [1.0, 0.8])
def test_symbol_spectrum_is_the_dense_spectrum(F33):
    n = 6
    S0, _ = es.stencil(es.homogeneous_problem(8, 1.0))
    S, _ = es.stencil(es.homogeneous_problem(8, F33))
    st, theta = es.symbol_spectrum(S, S0, n)
    assert st["exact_null"] == 3 * n - 2  # the plane checkerboards (the full one counted once)
    pb = es.homogeneous_problem(n, F33)
    A, M = _dense(pb.apply, pb.size), _dense(pb.apply_preconditioner, pb.size)
    dense, _ = preconditioned_spectrum(A, M)
    # the dense range of M drops k = 0 (3 translations, the gauged mean pressure); the exact null
    # pressure modes are zeros of the dense spectrum, out of the symbol's list
    dense = np.sort(dense[np.abs(dense) > 1e-9])
    assert dense.size == theta.size
    assert np.allclose(dense, np.sort(theta), rtol=1e-8, atol=1e-10)


def test_lanczos_in_the_range_of_the_preconditioner_finds_the_dense_low_end():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        problem, rve = es.rest_operator(6, 1e2, "block+filter")
    A, M = _dense(problem.apply, problem.size), _dense(problem.apply_preconditioner, problem.size)
    dense, _ = preconditioned_spectrum(A, M)
    r = es.run_lanczos(6, 1e2, "block+filter", 600, log=lambda *a: None, state=(problem, rve))
    assert r["orthogonality"] < 1e-10
    conv = [d for d in r["smallest"] if es._converged(d)]
    assert conv and es._resolved(r)
    assert abs(r["min_abs"] - np.abs(dense).min()) <= 1e-8 * np.abs(dense).min()
    # every converged harmonic Ritz value is an eigenvalue
    for d in conv:
        assert np.abs(dense - d["theta"]).min() <= 1e-6 * abs(d["theta"])
