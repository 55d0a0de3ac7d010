"""The benchmark suite's time budget (``python -m bench``): a case is stopped at the budget and a part
not yet started is skipped, so the full mode cannot overrun its hour."""
import json
import os
import sys
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from bench import accuracy  # noqa: E402


def test_case_is_stopped_at_the_budget(monkeypatch):
    monkeypatch.setenv(accuracy.DEADLINE_ENV, str(time.time() + 2.0))
    t0 = time.perf_counter()
    # a worker that would sleep 60 s; the budget leaves it about 2
    res, status, err, el = accuracy.run_case("bench._sleeper", "sleep", {"seconds": 60}, timeout=600)
    assert time.perf_counter() - t0 < 30
    assert status.startswith("killed at the suite's time budget"), status


def test_parts_after_the_budget_are_skipped(monkeypatch, tmp_path):
    monkeypatch.setenv(accuracy.DEADLINE_ENV, str(time.time() - 1.0))
    monkeypatch.setattr(accuracy, "SUITE_LOG", str(tmp_path / "suite.json"))
    ran = []

    class Args:
        quick = True
        parts = "a,b"

    path = str(tmp_path / "bench.json")
    rc = accuracy.run_parts(None, Args(), "x", path, {"a": lambda cfg: ran.append("a") or {},
                                                       "b": lambda cfg: ran.append("b") or {}}, ("a", "b"), {})
    assert rc == 0 and ran == []
    assert not os.path.exists(path)  # an earlier run's stored result is left as it was
    log = json.load(open(tmp_path / "suite.json"))["quick"]["parts"]
    assert [(p["part"], p["status"]) for p in log] == [("a", "skipped (time budget spent)"),
                                                        ("b", "skipped (time budget spent)")]


def test_outside_a_suite_run_there_is_no_budget(monkeypatch):
    monkeypatch.delenv(accuracy.DEADLINE_ENV, raising=False)
    assert accuracy.budget_left() is None
    monkeypatch.setenv(accuracy.DEADLINE_ENV, str(time.time() + 100.0))
    assert 90.0 < accuracy.budget_left() <= 100.0


def test_suite_rejects_a_bad_budget():
    from bench.__main__ import run_suite
    with pytest.raises(SystemExit):
        run_suite(["--budget", "-5"])


def test_hard_case_evidence_tells_contact_from_a_narrowing_gap():
    """bench.hard_cases.evidence: a load that brings the particles into contact says so; one that
    does not reports the closest gap (affine motion, in voxels) at the failing increment."""
    from bench import hard_cases

    rec = {"status": "ConvergenceError", "options": {"tol": 1e-7}, "at_increment": 3}
    start = {"event": "start", "t": 0.0, "min_gap_voxels": 2.04, "pair_diameter_voxels": 8.0,
             "contact_ratio_end": 1.09, "contact_ratio_by_increment": [1.2, 1.16, 1.125, 1.09]}
    newton = {"event": "newton", "t": 1.0, "loading": False, "eq": 1e-5, "J": 1e-6, "stress": 1e-6}
    note = hard_cases.evidence(rec, [start, newton], 0.5)
    assert "narrows from 2.04 voxels to 1.00 at the end of increment 3 and 0.72 at the end" in note
    assert "contact:" not in note
    start_contact = dict(start, contact_ratio_end=0.96, contact_ratio_by_increment=[1.1, 1.05, 0.99, 0.96])
    note = hard_cases.evidence(rec, [start_contact, newton], 0.5)
    assert "the load brings rigid particles into contact" in note and "narrows" not in note



def test_hard_case_evidence_follows_the_gap_a_field_closes():
    """A load the end-of-load estimate does not cover (stress-free magnetostriction): the evidence
    gives the closest gap at every converged Fbar and says when it has closed below one voxel."""
    from bench import hard_cases

    rec = {"status": "ConvergenceError", "options": {"tol": 1e-7}, "at_increment": 3}
    start = {"event": "start", "t": 0.0, "rest_gap_voxels": 2.2, "contact_ratio_end": None}
    inc = [{"event": "increment", "t": 1.0 + k, "k": k + 1, "contact_ratio": c, "gap_voxels": g}
           for k, (c, g) in enumerate([(1.34, 1.98), (1.16, 0.95)])]
    newton = {"event": "newton", "t": 4.0, "loading": False, "eq": 1e-1, "J": 1e-4, "stress": 1e-1}
    note = hard_cases.evidence(rec, [start, *inc, newton], 2.0)
    assert "1.98, 0.95 voxels apart (2.20 at rest), 1.16 of the contact distance" in note
    assert "pulled into contact" in note
    inc[1].update(gap_voxels=1.5)
    assert "pulled into contact" not in hard_cases.evidence(rec, [start, *inc, newton], 2.0)


@pytest.mark.parametrize("n", [6, 8])
def test_probed_displacement_block_is_the_operator(n):
    """bench.studies.deformed_krylov's coloured probing (period 3 at 6^3, 4 at 8^3) recovers A_uu exactly:
    A x equals the operator's displacement rows for a random x, and A is symmetric."""
    import numpy as np

    import fftmre
    from bench.core import build_problem, materials_for
    from bench.studies.deformed_krylov import probe_block
    pb, _ = build_problem(fftmre.lattice("sc", 0.2, n), materials_for(1e3), threads=1, planner="estimate")
    pb.set_control(np.zeros((3, 3), bool), np.zeros((3, 3)))
    rng = np.random.default_rng(1)
    pb.u[...] = 0.02 * rng.standard_normal(pb.u.shape) / n  # a deformed, heterogeneous state
    pb.evaluate(pb.u, pb.p, np.diag([1.05, 1.0, 1 / 1.05]))
    N = pb.nv
    A = probe_block(pb.apply, pb.size, 3 * N, pb.grid.shape)
    x = np.zeros(pb.size)
    x[:3 * N] = rng.standard_normal(3 * N)
    y = pb.apply(x)[:3 * N]
    yA = (A @ x[:3 * N].reshape(3, N).T.ravel()).reshape(N, 3).T.ravel()
    assert np.abs(y - yA).max() <= 1e-12 * np.abs(y).max()
    assert abs(A - A.T).max() <= 1e-12 * abs(A).max()
    assert A.nnz <= 81 * 3 * N  # 27 neighbours x 3 components per row


def test_stability_report_names_the_cap_and_commit_of_every_rerun_case():
    from bench import hard_cases

    cases = {"a": {"cap": 600.0, "commit": "abc"}, "b": {"cap": 600.0, "commit": "abc"},
             "c": {"cap": 3600.0, "commit": "def", "dirty": True}}
    assert hard_cases._per_case(cases, "cap", None, "{:g} s") == "600 s (the other cases); 3600 s: c"
    assert hard_cases._per_case(cases, "commit", "?") == "abc (the other cases); def + local changes: c"
    assert hard_cases._per_case({"a": {}}, "cap", 50.0, "{:g} s") == "50 s"


def test_hard_case_evidence_tells_solves_at_their_bound_from_early_stalls():
    """The bound in force for each Krylov solve follows the logged raises: a solve under it that did not
    converge quit early (no progress), one at it was cut off."""
    from bench import hard_cases

    rec = {"status": "ConvergenceError", "options": {"tol": 1e-7, "max_krylov": 100}, "at_increment": 1}
    kry = lambda n, conv=False: {"event": "krylov", "t": 1.0, "iterations": n, "converged": conv, "ratio": 0.95,
                                 "negative_curvature": False, "ritz": None}
    newton = {"event": "newton", "t": 1.0, "loading": False, "eq": 1e-5, "J": 1e-6, "stress": 1e-6}
    events = [{"event": "start", "t": 0.0}, newton, kry(100), {"event": "bound", "t": 1.0, "value": 200},
              kry(200), kry(150), kry(40, conv=True)]
    note = hard_cases.evidence(rec, events, 0.5)
    assert "3 of 4 Krylov solves of the last attempt did not converge, 2 at their bound and 1 before it" in note
    note = hard_cases.evidence(rec, events[:5], 0.5)
    assert "2 of 2 Krylov solves of the last attempt did not converge, all at their bound" in note
