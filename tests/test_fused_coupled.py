"""The fused coupled Q1 operator (mechanics + field + cross terms in one pass) equals the per-point path."""
import numpy as np
import pytest

import fftmre
from fftmre import Material, Step
from fftmre.discretization import make_discretization
from fftmre.discretization.fe import TrilinearFE
from fftmre.grid import Grid
from fftmre.materials.magnetic_model import MagneticModel
from fftmre.materials.model import MechanicsModel
from fftmre.preconditioner import MagneticPreconditioner, MechanicalPreconditioner
from fftmre.solver.increment import CellProblem

# scaled units (sigma0 = 1 Pa): B0 = mu0 H0 ~ 1.1 mT, so mu0 ms = 1 mT is ms ~ 0.9 and the field
# below (|H| ~ 1) drives chi |h| / ms ~ 2: well inside the tanh's nonlinear range
SATURATING = Material(mu=30.0, chi=2.0, mu0_ms=1.0e-3)
MATRIX = Material(mu=1.0)
VISCOUS = Material(mu=1.0, mu_v=1.5, eta_v=0.3)
CASES = {
    "saturation": ([MATRIX, SATURATING], None),
    "linear": ([MATRIX, SATURATING], np.inf),  # ms = inf: a linear phase of susceptibility chi
    "vacuum": ([MATRIX, Material(mu=30.0)], None),  # the Maxwell term alone
    "viscous": ([VISCOUS, SATURATING], None),
    "compressible": ([Material(mu=1.0, kappa=4.0, chi=3.0, mu0_ms=2e-3), Material(law="svk", mu=20.0, K=50.0)],
                     None),
}
CONTROLS = {
    # (free Fbar components, H_free, B target, stress measure)
    "fixed": (np.zeros((3, 3), bool), None, None, "paper"),
    "stress_free_paper": (np.array([[1, 1, 0], [0, 1, 0], [0, 0, 1]], bool), np.array([False, True, True]),
                          np.array([0.0, 0.2, 0.5]), "paper"),
    "stress_free_danas_b": (np.array([[1, 0, 0], [1, 1, 0], [0, 1, 1]], bool), np.array([True, False, True]),
                            lambda Fbar: Fbar @ np.array([0.1, 0.0, 0.6]) / np.linalg.det(Fbar), "danas"),
}


def _coupled(mats, shape=(6, 7, 8), mixed=True, control="stress_free_paper", ms=None, seed=11, amp=0.02):
    rng = np.random.default_rng(seed)
    phase = (rng.random(shape) < 0.3).astype(np.int8)
    g = Grid(shape, planner="estimate")
    d = make_discretization("fe", g)
    model = MechanicsModel(mats, phase, d.nq, d.weights, 1.0, penalty=7.0)
    inc = model.inc_vox.size > 0
    pre = MechanicalPreconditioner(d, 1.0, model.ref_modulus, lam0=-2 / 3 if inc else 0.5, gamma0=7.0 if inc else 0)
    mag = MagneticModel(model.phases, g.n_voxels * d.nq, 1.0)
    if ms is not None:
        mag.groups = [(pts, chi, ms if chi > 0 else 0.0) for pts, chi, _ in mag.groups]
    pb = CellProblem(d, model, pre, mixed=mixed, magnetic=mag, magnetic_precond=MagneticPreconditioner(d, 1.0))
    free, H_free, B_target, measure = CONTROLS[control]
    pb.set_control(free, np.zeros((3, 3)), H_free=H_free, B_target=B_target, stress_measure=measure)
    if model.has_state:
        model.begin_increment(0.05)
    pb.u[...] = amp * rng.standard_normal(pb.u.shape)
    pb.p[pb.inc] = 0.3 * rng.standard_normal(pb.inc.size)
    pb.Fbar = np.eye(3) + 0.1 * rng.standard_normal((3, 3))
    pb.phi[...] = 5 * amp * rng.standard_normal(pb.phi.shape)
    pb.Hbar = np.array([0.3, -0.2, 0.9])
    pb.evaluate(pb.u, pb.p, pb.Fbar, pb.phi, pb.Hbar)
    assert np.isfinite(pb.P).all()
    return pb


def _compare(pb):
    """Fused and per-point operator on a random vector and macroscopic jumps, block by block."""
    assert pb.fused, "the fe scheme declares the fused coupled operator"
    rng = np.random.default_rng(5)
    x = rng.standard_normal(pb.size)
    jF = 0.01 * rng.standard_normal((3, 3))
    jH = 0.05 * rng.standard_normal(3)
    pb.fused = False
    y0 = pb.apply(x, dFbar_given=jF, dHbar_given=jH)
    pb.fused = True
    y1 = pb.apply(x, dFbar_given=jF, dHbar_given=jH)
    out = np.full(pb.size, np.nan)
    y2 = pb.apply(x, dFbar_given=jF, dHbar_given=jH, out=out)
    assert y2 is out and np.array_equal(y1, y2)
    assert np.isfinite(y1).all()
    for k, s in enumerate(pb.slices):
        if s.stop == s.start:
            continue
        scale = np.abs(y0[s]).max()
        assert scale > 0.0, f"block {k} is zero: the comparison would not test it"
        err = np.abs(y1[s] - y0[s]).max()
        assert err <= 1e-12 * scale, f"block {k}: relative difference {err / scale:.2e}"


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("control", list(CONTROLS))
def test_fused_coupled_operator_equals_reference(case, control):
    mats, ms = CASES[case]
    _compare(_coupled(mats, control=control, ms=ms))


@pytest.mark.parametrize("mixed", [True, False])
def test_fused_coupled_odd_axes_and_penalty(mixed):
    """Odd first axis (the wrap-around slab alone), a partial tile along the last axis (n3 > TILE)."""
    pb = _coupled(CASES["viscous"][0], shape=(5, 3, 37), mixed=mixed, amp=0.003)  # h3 = 1/37: a smaller u
    assert pb.model.failed_points == 0
    _compare(pb)


def test_fused_coupled_multiplier_geometry():
    pb = _coupled(CASES["saturation"][0])
    pb.model.multiplier_geometry = True
    _compare(pb)


def test_cross_terms_and_field_terms_are_exercised():
    """The field's share of the operator is not small at the test state: a wrong cross term would show."""
    pb = _coupled(CASES["saturation"][0], control="fixed")
    s = pb.slices
    x = np.zeros(pb.size)
    x[s[3]] = np.random.default_rng(2).standard_normal(pb.nv)  # dphi only: dP comes from the cross terms
    y = pb.apply(x)
    pb.fused = False
    y0 = pb.apply(x)
    assert np.abs(y0[s[0]]).max() > 1e-2 * np.abs(y0[s[3]]).max()
    assert np.abs(y[s[0]] - y0[s[0]]).max() <= 1e-12 * np.abs(y0[s[0]]).max()


def test_solver_asks_the_discretization(monkeypatch):
    """No coupled fusion where the scheme does not declare it, or where the magnetic tangent is not matrix-free."""
    monkeypatch.setattr(TrilinearFE, "fused_coupled", False)
    assert not _coupled(CASES["saturation"][0]).fused
    monkeypatch.undo()
    monkeypatch.setattr(MagneticModel, "matrix_free", False)
    assert not _coupled(CASES["saturation"][0]).fused


def _solve(fused, monkeypatch, steps, mats):
    with monkeypatch.context() as m:
        if not fused:
            m.setattr(TrilinearFE, "fused_coupled", False)
        rve = fftmre.lattice("sc", 0.2, 8)
        # no predictor: the two operators' round-off would move its extrapolated starts apart
        return fftmre.solve(rve, mats, steps, tol=1e-9, predictor="none")


STRESS_FREE = dict(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, "x"]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", 0]])


@pytest.mark.parametrize("load", ["b_stress_free", "H_fixed_F"])
def test_coupled_solve_same_history_fused_or_not(monkeypatch, load):
    """A whole coupled solve (viscous matrix, saturating particles): same Newton/Krylov counts, same answer."""
    mats = [Material(mu=1.0e3, mu_v=1.5e3, eta_v=0.2e3), Material(mu=1.0e4, chi=30.0, mu0_ms=2.5)]
    if load == "b_stress_free":
        # 30 mT: at 50 mT this 8^3 cell's second increment sits near a bifurcation (the GMRES solves
        # take ~1600 iterations of 2560 unknowns, and at tol 1e-8 the two operators' round-off led
        # Newton to F33 = 0.96897 and 0.96714), which no longer tells the operators apart
        steps = [Step(b=[0, 0, 0.03], increments=2, duration=1.0, **STRESS_FREE)]
    else:  # Fbar given, H given: the symmetric system (MINRES)
        # (Fbar = I: every component given to an incompressible RVE, which the field still deforms inside)
        steps = [Step(F=np.eye(3).tolist(), H=[0, 0, 2e4], increments=2, duration=1.0)]
    a = _solve(True, monkeypatch, steps, mats)
    b = _solve(False, monkeypatch, steps, mats)
    assert a.converged and b.converged
    assert np.array_equal(a.newton_iterations, b.newton_iterations)
    # the two operators differ by round-off (1e-16 relative: F, H are recomputed from the nodes); the
    # increments take hundreds of Krylov iterations in all (contrast 10, 8^3), where such a difference
    # moves the crossing of the tolerance by a few iterations (fused 282, 468 against 281, 469 for
    # b, 314, 1064 against 306, 1064 for H) - not by more
    ka, kb = a.krylov_iterations, b.krylov_iterations
    assert np.all(np.abs(ka - kb) <= 0.05 * kb + 2), (ka, kb)
    # each history against its own scale, to the solves' tolerance (tol = 1e-9: two Newton paths to the
    # same solution agree to it, not to round-off); the stresses against the matrix modulus (the stress
    # unit: the stress-free controls drive P_mech to ~ tol * mu, which is no scale of its own)
    for key, floor in (("F", 1.0), ("P", mats[0].mu), ("P_mech", mats[0].mu), ("b", 0.0), ("h", 0.0)):
        va, vb = np.asarray(getattr(a, key)), np.asarray(getattr(b, key))
        scale = max(np.abs(vb).max(), floor)
        assert scale > 0.0
        assert np.abs(va - vb).max() <= 1e-9 * scale, (key, np.abs(va - vb).max() / scale)
