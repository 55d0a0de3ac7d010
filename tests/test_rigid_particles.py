"""Near-rigid particles as exact rigid bodies (``rigid_particles``): the full system's answer at the
real contrast, exact rigidity at finite rotation, the particles' reaction in the average stress, the
exact Newton operator on the rotation manifold, Krylov counts that do not grow with the contrast,
and the scenes where it does not apply."""
import warnings

import numpy as np
import pytest

import fftmre
from fftmre import ConvergenceError, Material, Step
from fftmre.cell import DEFAULT_DELTA

from _rigid import directional_derivative

MATRIX = fftmre.paper_materials()[0].with_(mu_v=0.0)
CONTRAST = 7.94e7  # the paper's particle / matrix shear modulus ratio
UNIAXIAL_F = [["x", "x", "x"], [0, "x", "x"], [0, 0, None]]
UNIAXIAL_P = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]
SHEAR_P = [[0, 0, "x"], ["x", 0, 0], ["x", "x", 0]]
#: MINRES iterations per Newton step, rigid particles, SC 20 % at 8e7 (measured 12^3: 23-35 at rest,
#: 35-54 to 10 % compression; the full system needs 250-1300 there)
KRYLOV_PER_NEWTON = 150


def _sc(n):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fftmre.lattice("sc", 0.2, n)


def _materials(contrast=CONTRAST, matrix=MATRIX):
    return [matrix, Material(mu=contrast * matrix.mu)]


def _uniaxial(F33, increments):
    F = [row[:] for row in UNIAXIAL_F]
    F[2][2] = F33
    return Step(F=F, P=UNIAXIAL_P, increments=increments)


def _shear(g, increments):
    return Step(F=[["x", "x", g], [0, "x", "x"], [0, 0, "x"]], P=SHEAR_P, increments=increments)


def _particle_F(res):
    f = res.fields
    return f["F"][f["phase"] == 1], f["J"][f["phase"] == 1]


def _rotation_error(F):
    return float(np.abs(np.einsum("nki,nkj->nij", F, F) - np.eye(3)).max())


@pytest.mark.parametrize("F33, increments", [(0.98, 1), (0.90, 2)])
def test_sc_real_contrast_matches_full_system(F33, increments):
    """SC 20 % at 8e7, 12^3, at rest (2 % compression) and to 10 % compression: the full system's
    stress and lateral stretch to 1e-5, in far fewer Krylov iterations per Newton step."""
    rve, mats, step = _sc(12), _materials(), _uniaxial(F33, increments)
    full = fftmre.solve(rve, mats, step, rigid_particles=False)
    rigid = fftmre.solve(rve, mats, step, rigid_particles=True, fields=True)
    assert rigid.info["rigid_particles"] and not full.info["rigid_particles"]
    for k in range(1, increments + 1):
        assert rigid.P[k][2, 2] == pytest.approx(full.P[k][2, 2], rel=1e-5)
        assert rigid.F[k][0, 0] == pytest.approx(full.F[k][0, 0], rel=1e-5)
    per_newton = rigid.krylov_iterations[1:] / np.maximum(rigid.newton_iterations[1:], 1)
    assert per_newton.max() <= KRYLOV_PER_NEWTON
    full_per_newton = full.krylov_iterations[1:] / np.maximum(full.newton_iterations[1:], 1)
    assert full_per_newton.min() > 2 * KRYLOV_PER_NEWTON  # the bound tells the two paths apart
    # the voxel stresses with the particles' reactions average to the macroscopic stress; the stiff
    # particle carries more than the matrix (its own constitutive stress at a rotation is zero)
    P = rigid.fields["P"]
    assert np.allclose(P.mean(axis=(0, 1, 2)), rigid.P[-1], rtol=0, atol=1e-9 * abs(rigid.P[-1][2, 2]))
    phase = rigid.fields["phase"]
    assert abs(P[phase == 1][:, 2, 2].mean()) > abs(P[phase == 0][:, 2, 2].mean())
    # and its pressure field is that stress's mean over the particle, one value (not mu_particle, from
    # a constitutive law it left; its voxels differ by their own stress at F = R, a strain of ~1e-10
    # at 8e7: 3e-6 of it here)
    Fv = rigid.fields["F"][phase == 1]
    sig = np.einsum("nij,nkj->nik", P[phase == 1], Fv)
    assert np.allclose(rigid.fields["pressure"][phase == 1], np.mean(-np.trace(sig, axis1=1, axis2=2) / 3),
                       rtol=1e-12, atol=1e-9 * abs(rigid.P[-1][2, 2]))
    assert np.ptp(rigid.fields["pressure"][phase == 1]) == 0.0
    F, J = _particle_F(rigid)
    assert _rotation_error(F) < 1e-10
    assert np.abs(J - 1.0).max() < 1e-12


def test_particles_stay_rigid_at_finite_rotation():
    """Simple shear of 40 % rotates the particle by about 0.2 rad: its deformation gradient stays a
    rotation to round-off (a linear update would stretch it by theta^2 / 2 ~ 2e-2)."""
    res = fftmre.solve(_sc(8), _materials(), _shear(0.4, 4), rigid_particles=True, fields=True)
    assert res.converged
    F, J = _particle_F(res)
    angle = np.arccos(np.clip((np.trace(F, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    assert angle.min() > 0.1
    assert _rotation_error(F) < 1e-10
    assert np.abs(J - 1.0).max() < 1e-12
    per_newton = res.krylov_iterations[1:] / np.maximum(res.newton_iterations[1:], 1)
    assert per_newton.max() <= KRYLOV_PER_NEWTON


def test_shear_matches_full_system():
    """10 % shear at contrast 1e6 (the full system still converges in a few seconds): the shear
    stress and the lateral stretch of the full system, the matrix's pressures stabilised in both
    (one discrete problem: the same faces carry the jump term)."""
    rve, mats, step = _sc(8), _materials(1e6), _shear(0.1, 1)
    full = fftmre.solve(rve, mats, step, rigid_particles=False)
    rigid = fftmre.solve(rve, mats, step, rigid_particles=True)
    assert rigid.info["pressure_stabilisation"] == full.info["pressure_stabilisation"] == DEFAULT_DELTA
    assert rigid.P[-1][0, 2] == pytest.approx(full.P[-1][0, 2], rel=1e-5)
    assert rigid.F[-1][0, 0] == pytest.approx(full.F[-1][0, 0], rel=1e-6)


@pytest.mark.parametrize("case", ["fully_prescribed", "penalty", "viscous", "spectral", "tangent"])
def test_other_formulations_match_full_system(case):
    """Fbar fully prescribed (the mean pressure gauge), the penalty formulation (CG), a viscous
    matrix, the spectral pressure block and the tangent reference medium: the full system's stress
    at 8e7."""
    matrix = fftmre.paper_materials()[0] if case == "viscous" else MATRIX
    kw = {"penalty": {"incompressibility": "penalty"}, "spectral": {"pressure_block": "spectral"},
          "tangent": {"reference_medium": "tangent"}}.get(case, {})
    if case == "fully_prescribed":
        step = Step(F=np.diag([0.95 ** -0.5, 0.95 ** -0.5, 0.95]).tolist(), increments=1)
    else:
        step = _uniaxial(0.95, 2)
    rve, mats = _sc(8), _materials(matrix=matrix)
    full = fftmre.solve(rve, mats, step, rigid_particles=False, **kw)
    rigid = fftmre.solve(rve, mats, step, rigid_particles=True, **kw)
    assert rigid.info["rigid_particles"]
    # the full system at 8e7 meets its stress control only to its round-off floor (tol is raised to
    # it: Result.info["equilibrium_floor"], in units of the matrix modulus), so a controlled zero
    # (P11) agrees to that floor, not to a fraction of P33
    floor = 4 * full.info["equilibrium_floor"][-1] * matrix.mu
    for i, j in ((2, 2), (0, 0)):
        assert rigid.P[-1][i, j] == pytest.approx(full.P[-1][i, j], rel=1e-5,
                                                  abs=max(1e-6 * abs(full.P[-1][2, 2]), floor))
    assert rigid.F[-1][0, 0] == pytest.approx(full.F[-1][0, 0], rel=1e-6)


def _problem(rve, mats):
    """The CellProblem fftmre.solve builds, rigid particles on."""
    from fftmre.discretization import make_discretization
    from fftmre.grid import Grid
    from fftmre.materials.model import MechanicsModel
    from fftmre.preconditioner import MechanicalPreconditioner
    from fftmre.solver.increment import CellProblem
    phase = np.asarray(rve.phase)
    sigma0 = min(m.rest_modulus for m in mats)
    disc = make_discretization("fe", Grid(phase.shape, rve.size))
    model = MechanicsModel(mats, phase, disc.nq, disc.weights, sigma0, penalty=50.0)
    precond = MechanicalPreconditioner(disc, 1.0, model.ref_modulus * model.incompressible_mask,
                                       lam0=-2.0 / 3.0, gamma0=50.0)
    return CellProblem(disc, model, precond, pressure_filter="auto", rigid_particles=True)


def _sheared_equilibrium():
    """The rigid-body CellProblem of SC 20 %, 8^3, 1e3, at equilibrium under 20 % shear (F13 given)."""
    from fftmre.solver.increment import NewtonOptions, newton_solve
    pb = _problem(_sc(8), _materials(1e3))
    given = np.array([[0, 0, 1], [1, 0, 0], [1, 1, 0]], bool)
    pb.set_control(~given, np.zeros((3, 3)))
    F = np.eye(3)
    F[0, 2] = 0.2
    newton_solve(pb, F, NewtonOptions(tol=1e-11))
    return pb


def test_newton_operator_is_the_derivative_on_the_rotation_manifold():
    """At a sheared equilibrium (reaction forces on the particle's nodes) the rigid-space operator
    is the central difference of the rigid-space residual along the finite update Newton takes
    (exp of the rotation): Z^T A Z plus the reactions' geometric stiffness; Z^T A Z alone is off by
    4e-4 of the torque rows there, 3e4 x the difference quotient's own error."""
    pb = _sheared_equilibrium()
    bodies = pb.bodies
    xi = np.random.default_rng(3).standard_normal(bodies.size)
    fd, Ax = directional_derivative(pb, xi)
    scale = np.abs(Ax).max()
    assert np.abs(fd - Ax).max() < 1e-6 * scale
    plain = bodies.ZT(pb.apply(bodies.Z(xi)))  # without the geometric stiffness
    q = bodies.sl[1]  # the force and torque rows
    assert np.abs(fd - Ax)[q].max() < 1e-3 * np.abs(fd - plain)[q].max()
    assert np.abs(fd - plain)[q].max() > 1e-4 * np.abs(Ax[q]).max()


def test_rigid_space_maps_are_their_definitions_and_adjoint():
    """Z puts t + w x y - G X on a body's nodes (y its current offsets, X its reference ones, G the
    free Fbar increment), Z^T is its transpose, and B0 = W^T M0 W is symmetric: the numba maps of
    the rigid space against their definitions in numpy, on a sheared equilibrium."""
    pb = _sheared_equilibrium()
    b = pb.bodies
    rng = np.random.default_rng(7)
    xi, eta = rng.standard_normal(b.size), rng.standard_normal(b.size)
    x = rng.standard_normal(pb.size)
    z = b.Z(xi)
    q = xi[b.sl[1]].reshape(-1, 2, 3)
    G = np.zeros(9)
    G[pb.free_idx] = xi[b.sl[3]]
    G = G.reshape(3, 3)
    want = q[b.cid, 0] + np.cross(q[b.cid, 1], b.Y) - b.X @ G.T
    zu = z[pb.slices[0]].reshape(3, -1)
    assert np.abs(zu[:, b.nodes].T - want).max() < 1e-14 * np.abs(want).max()
    assert np.array_equal(zu[:, b.soft_nodes].ravel(), xi[b.sl[0]])
    assert abs(b.ZT(x) @ xi - x @ z) < 1e-12 * np.abs(x).sum() * np.abs(z).max()
    Ma, Mb = b.metric(xi), b.metric(eta)
    assert abs(Ma @ eta - Mb @ xi) < 1e-12 * np.abs(Ma).max() * np.abs(eta).sum()


def test_operator_skips_the_voxels_inside_the_bodies_without_changing_it():
    """The rigid-space operator walks only the voxels not inside a body (a voxel inside one stays a
    rotation with zero stress, so it adds nothing): at a sheared equilibrium it equals the walk over
    every voxel to round-off of the particles' stiffness, and skips all of the particles' voxels."""
    pb = _sheared_equilibrium()
    bodies = pb.bodies
    row_ptr, seg = pb._rigid_tiles
    stiff = pb.model.ref_modulus > 100 * pb.model.ref_modulus.min()
    assert seg[:, 1].sum() == np.count_nonzero(~bodies.inside) <= np.count_nonzero(~stiff)
    xi = np.random.default_rng(4).standard_normal(bodies.size)
    skipped = bodies.apply(xi).copy()
    pb._rigid_tiles = None
    every = bodies.apply(xi)
    assert np.abs(skipped - every).max() < 1e-9 * np.abs(every).max()


def test_laminate_and_spanning_cluster_keep_the_full_system():
    """A stiff layer (and a stiff rod through the cell) percolates: it must deform with Fbar, so
    'auto' keeps the full system, whose laminate answers at 8e7 stay exact (a stretch along the
    layers: P = <mu> (lam - lam^-2); a shear along them: tau = g / <1/mu>), and True says why not."""
    rve = fftmre.laminate(0.25, 8, normal=2)
    mats = _materials()
    c = rve.volume_fraction
    lam, g = 1.05, 0.1
    stretch = Step(F=[[lam, "x", "x"], [0, "x", "x"], [0, 0, "x"]], P=[["x", 0, 0], ["x", 0, 0], ["x", "x", 0]],
                   increments=1)
    res = fftmre.solve(rve, mats, stretch, rigid_particles="auto")
    assert res.info["rigid_particles"] is False
    mubar = (1 - c) * mats[0].mu + c * mats[1].mu
    assert res.P[-1][0, 0] == pytest.approx(mubar * (lam - lam ** -2), rel=1e-9)
    res = fftmre.solve(rve, mats, _shear(g, 1), rigid_particles="auto")
    assert res.info["rigid_particles"] is False
    assert res.P[-1][0, 2] == pytest.approx(g / ((1 - c) / mats[0].mu + c / mats[1].mu), rel=1e-8)
    with pytest.raises(ValueError, match="percolate"):
        fftmre.solve(rve, mats, stretch, rigid_particles=True)
    rod = np.zeros((8, 8, 8), np.int8)
    rod[3:5, 3:5, :] = 1
    with pytest.raises(ValueError, match="percolate"):
        fftmre.solve(rod, mats, _uniaxial(0.98, 1), rigid_particles=True)
    assert fftmre.solve(rod, _materials(1e3), _uniaxial(0.98, 1), rigid_particles="auto").info["rigid_particles"] is False


def test_auto_engages_only_where_it_applies():
    rve, step = _sc(8), _uniaxial(0.98, 1)
    on = fftmre.solve(rve, _materials(), step)  # the default
    assert on.info["rigid_particles"] is True
    with pytest.raises(ConvergenceError) as err:  # stopped at once: only the set-up is asked for
        fftmre.solve(rve, _materials(), step, discretization="fourier", max_wall_time=1e-9)
    assert err.value.result.info["rigid_particles"] is False
    soft = fftmre.solve(rve, _materials(1e3), step, rigid_particles="auto")  # below RIGID_MIN_RATIO
    assert soft.info["rigid_particles"] is False
    # with the particle split asked for, auto leaves the particles to it
    with pytest.raises(ConvergenceError) as err:
        fftmre.solve(rve, _materials(), step, particle_split=True, max_wall_time=1e-9)
    assert err.value.result.info["rigid_particles"] is False


def test_clear_errors():
    rve, mats, step = _sc(8), _materials(), _uniaxial(0.98, 1)
    with pytest.raises(ValueError, match="rigid_particles must be one of 'auto', True, False, got 'yes'"):
        fftmre.solve(rve, mats, step, rigid_particles="yes")
    with pytest.raises(ValueError, match="'fourier' discretization has no rigid-body space"):
        fftmre.solve(rve, mats, step, rigid_particles=True, discretization="fourier")
    with pytest.raises(ValueError, match="particle split"):
        fftmre.solve(rve, mats, step, rigid_particles=True, particle_split=True)
    touching = np.zeros((8, 8, 8), np.int8)
    touching[1:3, 1:3, 1:5] = 1
    touching[3:5, 3:5, 1:5] = 1  # face-separate, sharing the nodes of an edge: joined into one body
    res = fftmre.solve(touching, mats, step, rigid_particles=True)
    assert res.info["rigid_bodies"]["bodies"] == 1 and res.info["rigid_bodies"]["joined_nodes"] == 5


def test_scene_solver_table_takes_the_option(tmp_path):
    from fftmre.scene import SceneError, load_scene
    base = ('name = "tiny"\n[rve]\nkind = "lattice"\nlattice = "sc"\nvolume_fraction = 0.2\nn = 8\n'
            "[materials.matrix]\nmu_v = 0.0\n[materials.particle]\ncontrast = 10\n"
            '[[steps]]\nF = [["x", "x", "x"], [0, "x", "x"], [0, 0, 0.9]]\n'
            'P = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]\nduration = 1.0\nincrements = 1\n[solver]\n')
    f = tmp_path / "scene.toml"
    for value, expected in (("true", True), ('"auto"', "auto"), ("false", False)):
        f.write_text(base + f"rigid_particles = {value}\n")
        assert load_scene(f).solver["rigid_particles"] == expected
    f.write_text(base + "rigid_particles = 1\n")
    with pytest.raises(SceneError, match="rigid_particles: must be one of"):
        load_scene(f)


def test_reference_medium_follows_the_accepted_state_without_a_new_evaluation(monkeypatch):
    """With rigid bodies the reference medium is the deformed matrix's tangent ('auto' -> 'tangent'),
    updated after every accepted increment from Newton's last evaluation of that state: the solve
    evaluates the stress once at the start, once for the first reference medium, at the start of every
    attempt and at every line-search trial (a Newton iteration starts from the trial it took), nothing
    more; and the reference it builds equals the one of a fresh evaluation of the accepted state
    (elastic matrix: the same state)."""
    from fftmre import preconditioner as pc
    from fftmre.solver import increment as inc

    counts = {"evaluate": 0}
    refs = []
    orig_eval, orig_ref = inc.CellProblem.evaluate, pc.MechanicalPreconditioner.update_reference

    def evaluate(self, *a, **k):
        counts["evaluate"] += 1
        return orig_eval(self, *a, **k)

    def update_reference(self, problem):
        orig_ref(self, problem)
        refs.append((self.C0.copy(), problem))

    monkeypatch.setattr(inc.CellProblem, "evaluate", evaluate)
    monkeypatch.setattr(pc.MechanicalPreconditioner, "update_reference", update_reference)
    res = fftmre.solve(_sc(8), _materials(), _uniaxial(0.94, 3))
    assert res.info["rigid_particles"] and res.info["reference_medium"] == "tangent"
    assert int(np.sum(res.cutbacks)) == 0
    newton = int(np.sum(res.newton_iterations))
    assert counts["evaluate"] == 2 + newton + (len(res.newton_iterations) - 1)
    assert len(refs) == 1 + (len(res.newton_iterations) - 1)  # the start, then every accepted increment
    C_last, problem = refs[-1]
    problem.evaluate(problem.u, problem.p, problem.Fbar)  # the accepted (final) state, evaluated afresh
    orig_ref(problem.precond, problem)
    assert np.array_equal(problem.precond.C0, C_last)
