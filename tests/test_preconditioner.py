"""The mechanical preconditioner: SPD, the tangent reference medium, the diagonal pressure block."""
import numpy as np
import pytest

import fftmre
from fftmre import Material
from fftmre.discretization import make_discretization
from fftmre.grid import Grid
from fftmre.materials.model import MechanicsModel
from fftmre.discretization.fe.particle_split import ParticleSplit
from fftmre.preconditioner import MechanicalPreconditioner
from fftmre.solver.increment import CellProblem
from fftmre.solver.krylov import minres

UNIAXIAL_FREE = ~np.array([[False, False, False], [True, False, False], [True, True, True]])


def _problem(phase, materials, pressure_block="diagonal", penalty=50.0):
    disc = make_discretization("fe", Grid(phase.shape, planner="estimate"))
    model = MechanicsModel(materials, phase, disc.nq, disc.weights, 1.0, penalty=penalty)
    pre = MechanicalPreconditioner(disc, 1.0, model.ref_modulus * model.incompressible_mask, lam0=-2.0 / 3.0,
                                   gamma0=penalty, pressure_block=pressure_block)
    pb = CellProblem(disc, model, pre, mixed=True)
    pb.set_control(UNIAXIAL_FREE, np.zeros((3, 3)))
    return pb


def _deform_homogeneous(pb):
    lam = 0.8
    pb.Fbar = np.array([[lam ** -0.5, 0.07, 0.0], [0.0, lam ** -0.5, 0.0], [0.0, 0.0, lam]])
    pb.p[:] = 0.7
    pb.evaluate(pb.u, pb.p, pb.Fbar)


def _iterations(pb, seed=0):
    rng = np.random.default_rng(seed)
    b = pb.apply(rng.standard_normal(pb.size))  # in the range of the operator
    _, info = minres(pb.apply, b, pb.apply_preconditioner, rtol=1e-10, maxiter=3000)
    assert info.converged
    return info.iterations


@pytest.mark.parametrize("pressure_block", ["diagonal", "spectral"])
def test_tangent_reference_is_exact_for_a_homogeneously_deformed_cell(pressure_block):
    """Homogeneous matrix at a finite, sheared Fbar with a pressure: the rebuilt reference is the exact
    tangent, so MINRES needs a handful of iterations (with the exact reference Schur complement;
    the diagonal pressure block is exact only up to the near-null Q1-P0 modes); the rest-state
    reference needs many more."""
    pb = _problem(np.zeros((6, 6, 6), int), [Material(mu=1.0)], pressure_block)
    _deform_homogeneous(pb)
    n_iso = _iterations(pb)
    pb.precond.update_reference(pb)
    pb.set_control(UNIAXIAL_FREE, np.zeros((3, 3)))  # the macro block follows the reference
    n_tan = _iterations(pb)
    limit = 8 if pressure_block == "spectral" else 20
    assert n_tan <= limit < 30 <= n_iso, (n_tan, n_iso)


def test_tangent_reference_at_rest_is_the_isotropic_one():
    pb = _problem(fftmre.lattice("sc", 0.2, 8).phase, [Material(mu=1.0), Material(mu=1e3)])
    pb.evaluate(pb.u, pb.p, pb.Fbar)
    iso = pb.precond.Kinv.copy(), pb.precond.pdiag.copy(), pb.precond.Sinv.copy()
    pb.precond.update_reference(pb)
    np.testing.assert_allclose(pb.precond.Kinv, iso[0], rtol=1e-10, atol=1e-12 * np.abs(iso[0]).max())
    np.testing.assert_allclose(pb.precond.pdiag, iso[1], rtol=1e-10)
    np.testing.assert_allclose(pb.precond.Sinv, iso[2], rtol=1e-10)


@pytest.mark.parametrize("pressure_block", ["diagonal", "spectral"])
def test_preconditioner_is_spd_on_a_deformed_lattice(pressure_block):
    """The block-diagonal metric of the Newton norms (at contrast 1e4 the Krylov preconditioner is
    its particle split, tested below)."""
    pb = _problem(fftmre.lattice("sc", 0.2, 6).phase, [Material(mu=1.0), Material(mu=1e4)], pressure_block)
    rng = np.random.default_rng(3)
    pb.u[...] = 0.02 * rng.standard_normal(pb.u.shape)
    pb.Fbar = np.diag([1.1, 1.1, 1 / 1.21])
    pb.p[:] = rng.standard_normal(pb.nv)
    pb.evaluate(pb.u, pb.p, pb.Fbar)
    pb.precond.update_reference(pb)
    pb.set_control(UNIAXIAL_FREE, np.zeros((3, 3)))
    M = np.array([pb.metric(e) for e in np.eye(pb.size)])
    np.testing.assert_allclose(M, M.T, atol=1e-12 * np.abs(M).max())
    ev = np.linalg.eigvalsh(0.5 * (M + M.T))
    # positive except the three rigid translations (zero mean of the fluctuation)
    assert np.sum(ev <= 1e-12 * ev.max()) == 3
    assert np.all(ev > -1e-12 * ev.max())


def test_diagonal_pressure_block_is_the_augmented_lagrangian_scaling():
    """pdiag = s^2 / max S0 = (gamma + 4/3 mu)-like local weight, and apply_p applies it."""
    pb = _problem(fftmre.lattice("sc", 0.2, 8).phase, [Material(mu=1.0), Material(mu=1e3)])
    pre = pb.precond
    s2 = (pre.s ** 2).ravel()
    ratio = pre.pdiag / s2
    assert np.allclose(ratio, ratio[0]) and 45.0 < ratio[0] < 60.0  # ~ penalty + 4/3 at penalty 50
    r = np.random.default_rng(0).standard_normal(pb.nv)
    out = np.empty(pb.nv)
    np.testing.assert_allclose(pre.apply_p(r, out), pre.pdiag * r)
    with pytest.raises(ValueError, match="pressure_block"):
        MechanicalPreconditioner(pb.disc, 1.0, np.ones(pb.nv), pressure_block="nope")


def test_solver_options_give_the_same_answer():
    """The preconditioner changes the iterations, never the converged state."""
    rve = fftmre.lattice("sc", 0.2, 6)
    mats = [Material(mu=1.0e3), Material(mu=1.0e4)]
    step = fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.9]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                       duration=1.0, increments=2)
    runs = {kw: fftmre.solve(rve, mats, [step], planner="estimate", tol=1e-10, **dict(kw))
            for kw in [(("pressure_block", "diagonal"),), (("pressure_block", "spectral"),),
                       (("reference_medium", "tangent"),)]}
    ref = next(iter(runs.values()))
    for r in runs.values():
        np.testing.assert_allclose(r.P[-1], ref.P[-1], rtol=1e-6, atol=1e-6 * abs(ref.P[-1][2, 2]))
        np.testing.assert_allclose(r.F[-1], ref.F[-1], atol=1e-8)
    with pytest.raises(ValueError, match="reference_medium"):
        fftmre.solve(rve, mats, [step], reference_medium="bogus")


# -- particle split (ParticleSplit) -----------------------------------------------------------


def _split_problem(contrast, n=6, particle_split=True):
    phase = fftmre.lattice("sc", 0.2, n).phase
    disc = make_discretization("fe", Grid(phase.shape, planner="estimate"))
    model = MechanicsModel([Material(mu=1.0), Material(mu=contrast)], phase, disc.nq, disc.weights, 1.0)
    pre = MechanicalPreconditioner(disc, 1.0, model.ref_modulus * model.incompressible_mask, lam0=-2.0 / 3.0,
                                   gamma0=50.0)
    pb = CellProblem(disc, model, pre, mixed=True, particle_split=particle_split)
    pb.set_control(UNIAXIAL_FREE, np.zeros((3, 3)))
    return pb


def test_particle_split_removes_exactly_the_rigid_motions():
    """P (the remainder after the least-squares rigid fit on each cluster) is an orthogonal projector
    that annihilates every rigid motion of a cluster and leaves the soft nodes alone."""
    pb = _split_problem(1e6)
    sp = pb.split
    assert sp is not None and sp.n_clusters == 1
    n = pb.nv
    rng = np.random.default_rng(0)
    P = np.empty((3, n))
    r = rng.standard_normal((3, n))
    sp.remainder(r, P)
    P2 = np.empty_like(P)
    np.testing.assert_allclose(sp.remainder(P, P2), P, atol=1e-12)  # idempotent
    q = rng.standard_normal((3, n))
    Pq = np.empty_like(q)
    sp.remainder(q, Pq)
    assert abs(float((P * q).sum() - (r * Pq).sum())) < 1e-10 * np.abs(P).sum()  # symmetric
    off = np.ones(n, bool)
    off[sp.nodes] = False
    assert np.all(P[:, off] == 0.0)
    # a rigid motion t + w x y on the cluster's nodes: no remainder
    t, w = rng.standard_normal(3), rng.standard_normal(3)
    rig = np.zeros((3, n))
    rig[:, sp.nodes] = (t + np.cross(w, sp.Y)).T
    np.testing.assert_allclose(sp.remainder(rig, P2), 0.0, atol=1e-12)
    # moments() is the transpose of add_affine(): <E G, r> = <G, E^T r>
    G = rng.standard_normal((3, 3))
    EG = np.zeros((3, n))
    sp.add_affine(G, EG)
    assert abs(float((-EG * r).sum()) - float((G * sp.moments(r)).sum())) < 1e-10 * np.abs(EG).sum()
    np.testing.assert_allclose(EG[:, sp.nodes], -(sp.Y @ G.T).T)


def test_particle_split_starts_at_its_modulus_ratio():
    """Below SPLIT_MIN_RATIO (where the plain reference needs fewer iterations: SC 20 %, 24^3, 1e3:
    22813 vs 33015) the particles keep the plain block; from it on (1e4: 66169 vs 38062) they split."""
    from fftmre.discretization.fe.particle_split import SPLIT_MIN_RATIO

    assert _split_problem(0.9 * SPLIT_MIN_RATIO).split is None
    assert _split_problem(SPLIT_MIN_RATIO).split.n_clusters == 1


def test_particle_split_preconditioner_is_spd_and_follows_the_macro_strain():
    pb = _split_problem(1e6)
    rng = np.random.default_rng(3)
    pb.u[...] = 1e-3 * rng.standard_normal(pb.u.shape)
    pb.Fbar = np.diag([1.05, 1.05, 1 / 1.05 ** 2])
    pb.evaluate(pb.u, pb.p, pb.Fbar)
    M = np.array([pb.apply_preconditioner(e) for e in np.eye(pb.size)])
    np.testing.assert_allclose(M, M.T, atol=1e-12 * np.abs(M).max())
    ev = np.sort(np.linalg.eigvalsh(0.5 * (M + M.T)))
    # the three rigid translations of the cell are null, everything else positive (the particle's
    # own deformation is weighted 1/contrast, hence the tiny but positive eigenvalues)
    assert np.all(np.abs(ev[:3]) < 1e-15 * ev.max())
    assert ev[3] > 0 and ev[3] > 1e4 * np.abs(ev[:3]).max()
    # a free macroscopic strain with the particle moved by -dF (X - X_c): the particle does not deform,
    # so the response is at the matrix's scale, not the particle's
    s = pb.slices
    x = np.zeros(pb.size)
    x[s[2]] = 1e-3
    plain = np.abs(pb.apply(x)[s[0]]).max()
    G = np.zeros(9)
    G[pb.free_idx] = 1e-3
    pb.split.add_affine(G.reshape(3, 3), x[s[0]].reshape(3, -1))
    follow = np.abs(pb.apply(x)[s[0]]).max()
    assert follow < 1e-4 * plain


def test_particle_split_keeps_minres_flat_in_contrast():
    """The linear Newton system at rest (a 5 % compression jump, particles following it rigidly) to
    rtol 1e-8 in the Newton metric: with the split, MINRES needs as many iterations at 1e7 as at 1e5,
    and the correction equals the plain preconditioner's to the solve's accuracy."""
    from fftmre.solver.increment import _solve_in_metric

    counts, sols = {}, {}
    for split in (False, True):
        for c in (1e5, 1e7):
            pb = _split_problem(c, n=8, particle_split=split)
            assert (pb.split is not None) == split
            R, _ = pb.evaluate(pb.u, pb.p, pb.Fbar)
            jump = np.zeros((3, 3))
            jump[2, 2] = -0.05
            x = np.zeros(pb.size)
            ParticleSplit(pb.rigid, pb.model.ref_modulus.reshape(pb.grid.shape)).add_affine(
                jump, x[pb.slices[0]].reshape(3, -1))
            b = -R - pb.apply(x, dFbar_given=jump)
            dx, info = _solve_in_metric(minres, pb.apply, b, pb.apply_preconditioner, pb.metric, 1e-8, 6000, {},
                                        fallback=0)
            assert info.converged
            counts[split, c] = info.iterations
            sols[split, c] = dx[pb.slices[0]] + x[pb.slices[0]]
    assert counts[True, 1e7] < 1.3 * counts[True, 1e5]
    for c in (1e5, 1e7):
        ref = np.abs(sols[False, c]).max()
        np.testing.assert_allclose(sols[True, c], sols[False, c], atol=1e-5 * ref)
