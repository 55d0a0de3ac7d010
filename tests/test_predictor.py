"""The start state of an increment extrapolated from the accepted states before it."""
import warnings

import numpy as np
import pytest

import fftmre
from fftmre import Material, Step
from fftmre.solver import predictor, stepping

MATRIX = Material(mu=1.0e3)


def _sc(n):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fftmre.lattice("sc", 0.2, n)


def test_lagrange_weights_reproduce_polynomials_at_uneven_times():
    times = [0.1, 0.35, 0.5]
    t = 0.62
    c = predictor.lagrange_weights(times, t)
    for poly in (lambda s: 3.0 + 0 * s, lambda s: 2.0 - 5.0 * s, lambda s: 1.0 + s - 4.0 * s ** 2):
        assert c @ np.array([poly(s) for s in times]) == pytest.approx(poly(t), rel=1e-13)
    # two points: the secant
    assert predictor.lagrange_weights([0.0, 1.0], 1.5) == pytest.approx([-0.5, 1.5])


def test_predicted_starts_save_newton_steps_and_keep_the_answer():
    """SC 20 % at 8e7 (rigid particles), 12 % compression in 6 increments: the quadratic predictor
    needs fewer Newton steps than the last accepted state as start, and the stress history agrees
    within the tolerances (tol_J = 1e-6 fixes the answer to ~1e-6)."""
    mats = [MATRIX, Material(mu=7.94e7 * MATRIX.mu)]
    step = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.88]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                increments=6)
    runs = {p: fftmre.solve(_sc(8), mats, step, predictor=p) for p in ("none", "linear", "quadratic")}
    newton = {p: int(r.newton_iterations.sum()) for p, r in runs.items()}
    assert newton["quadratic"] < newton["none"] and newton["linear"] < newton["none"]
    ref = runs["none"].P[:, 2, 2]
    for p in ("linear", "quadratic"):
        assert runs[p].info["rigid_particles"]
        assert np.allclose(runs[p].P[:, 2, 2], ref, rtol=3e-6, atol=0)


def test_rigid_bodies_are_extrapolated_by_a_rigid_motion(monkeypatch):
    """Under 40 % shear the particles rotate; the predicted start moves every body's nodes rigidly
    (their distances are the reference ones to round-off), where extrapolating the nodal
    displacements themselves would strain them by ~ angle^2 at the particles' modulus."""
    mats = [MATRIX, Material(mu=1e7 * MATRIX.mu)]
    step = Step(F=[[1, 0, 0.4], [0, 1, 0], [0, 0, 1]], increments=4)
    checked = []
    real = stepping.extrapolate

    def check(problem, history, t_now, t_next, F_target):
        c = predictor.lagrange_weights([h[0] for h in history] + [t_now], t_next)
        naive = c[-1] * problem.u + sum(ci * h[1][0] for ci, h in zip(c[:-1], history))
        ok = real(problem, history, t_now, t_next, F_target)
        uf, nf = problem.u.reshape(3, -1), naive.reshape(3, -1)
        for flat, X in problem.bodies.rigid.clusters:
            ref = np.linalg.norm(X[:, None] - X[None], axis=-1)
            for v, kind in ((uf, "rigid"), (nf, "naive")):
                x = X @ problem.Fbar.T + v[:, flat].T
                d = np.linalg.norm(x[:, None] - x[None], axis=-1)
                checked.append((kind, ok, np.abs(d - ref).max() / ref.max()))
        return ok

    monkeypatch.setattr(stepping, "extrapolate", check)
    res = fftmre.solve(_sc(8), mats, step)
    assert res.info["rigid_particles"] and checked
    assert all(ok for _, ok, _ in checked)
    rigid = max(e for kind, _, e in checked if kind == "rigid")
    naive = max(e for kind, _, e in checked if kind == "naive")
    assert rigid < 1e-12 < 1e-6 < naive
