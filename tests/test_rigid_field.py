"""Near-rigid particles as exact rigid bodies under a magnetic field: the full coupled system's answer
to the O(1/contrast) the rigid limit allows, the exact Newton operator of the coupled rigid space, the
particles' exact rigidity and magnetization, laminates (which percolate) left to the full system, and
Krylov counts per Newton step the full system cannot meet at the paper's contrast."""
import warnings

import numpy as np
import pytest

import fftmre
from fftmre import MU0, Step
from fftmre.cell import build_cell_problem
from fftmre.scenes import stress_free
from fftmre.solver.increment import NewtonOptions, newton_solve

MATRIX, PARTICLE = fftmre.paper_materials()
MATRIX = MATRIX.with_(mu_v=0.0)
CONTRAST = 7.94e7  # the paper's particle / matrix shear modulus ratio
#: Krylov (GMRES) iterations per Newton step, rigid particles, SC 20 % at 8e7, 12^3, stress free,
#: b3 to 30 mT in 2 increments: measured 96 and 201 (9 s CPU); the full system needs 589 and 1411
#: (154 s CPU)
KRYLOV_PER_NEWTON = 300


def _sc(n):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fftmre.lattice("sc", 0.2, n)


def _materials(contrast=CONTRAST):
    return [MATRIX, PARTICLE.with_(mu=contrast * MATRIX.mu)]


def _magnetostriction(b3, increments):
    F, P = stress_free()
    return Step(F=F, P=P, b=[0.0, 0.0, b3], increments=increments)


def _rel(a, b):
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(np.asarray(b)).max())


@pytest.mark.parametrize("contrast", [1e6, 1e7])
def test_magnetostriction_matches_full_system(contrast):
    """SC 20 %, 8^3, stress free, b3 = 20 mT: the full coupled system's magnetostrictive strain,
    <B>, <H>, <m> and stress to O(1/contrast) (measured: strain 3.4 / contrast, <B> 0.035-0.05 /
    contrast, <H> 0.06-0.08 / contrast, <m> 0.11-0.15 / contrast at 1e6 and 1e7; the stresses to the
    full system's round-off floor), the particles exactly rigid, their magnetization that of F = R."""
    rve, mats, step = _sc(8), _materials(contrast), _magnetostriction(0.02, 1)
    full = fftmre.solve(rve, mats, step, rigid_particles=False, fields=True)
    rigid = fftmre.solve(rve, mats, step, rigid_particles="auto", fields=True)
    assert rigid.info["rigid_particles"] and not full.info["rigid_particles"]
    strain = lambda r: r.F[-1] - np.eye(3)  # noqa: E731
    assert full.F[-1][2, 2] < 1.0 - 5e-3  # a real magnetostriction: contraction along the field
    assert _rel(strain(rigid), strain(full)) < 5.0 / contrast
    for q in ("B", "H", "m"):
        assert _rel(getattr(rigid, q)[-1], getattr(full, q)[-1]) < 0.25 / contrast, q
    # the total stress (the field's Maxwell stress; P_mech is controlled to zero) and the controlled
    # mechanical stress, to the full system's round-off floor at this contrast
    floor = full.info["equilibrium_floor"][-1] * MATRIX.mu
    assert np.abs(rigid.P[-1] - full.P[-1]).max() < 1e-6 * np.abs(full.P[-1]).max() + 2 * floor
    assert np.abs(rigid.P_mech[-1] - full.P_mech[-1]).max() < 2 * floor
    f = rigid.fields
    # the voxel stresses with the particles' reactions average to the macroscopic (total) stress
    assert np.allclose(f["P"].mean(axis=(0, 1, 2)), rigid.P[-1], rtol=0, atol=1e-12 * np.abs(rigid.P[-1]).max())
    ph = f["phase"] == 1
    # a rigid particle's pressure is its mean mechanical stress's -tr(sigma) / 3 (the field's stress,
    # evaluated at F = R, left out): the full system's mean p - mu (its paper-form pressure p
    # carries mu b = mu I; measured 2.8e-6 relative at 1e6). At 1e7 the full system resolves the
    # pressure of its particle, 1e7 x the matrix, only to a few 1e-5: three GMRES variants that
    # converge to the same tolerance gave -230.9593, -230.9613 and -230.9648 Pa, the rigid system
    # -230.96048 Pa with each (bench/studies/GMRES_COST.md)
    p_full = float(np.mean(full.fields["pressure"][ph])) - mats[1].mu
    assert np.ptp(f["pressure"][ph]) < 1e-12 * abs(p_full)  # one mean per particle (one particle)
    assert float(np.mean(f["pressure"][ph])) == pytest.approx(p_full, rel=max(1e-5, 5e-12 * contrast))
    F = f["F"][ph]
    assert np.abs(np.einsum("nki,nkj->nij", F, F) - np.eye(3)).max() < 1e-10
    assert np.abs(f["J"][ph] - 1.0).max() < 1e-12
    # the magnetic energy sees F = R in the particle: h = R H, and m is along h with |m| = g(|h|) |h|
    h = np.einsum("nij,nj->ni", F, f["H"][ph])
    assert np.allclose(f["h"][ph], h, rtol=0, atol=1e-12 * np.abs(h).max())
    ms = PARTICLE.mu0_ms / MU0
    s = np.linalg.norm(h, axis=1)
    # voxel averages of a nonlinear m(h): the particle's field is nearly uniform, so to ~1e-3
    assert np.allclose(np.linalg.norm(f["m"][ph], axis=1), ms * np.tanh(PARTICLE.chi * s / ms), rtol=2e-3)


def test_coupled_newton_operator_is_the_derivative_of_the_reduced_residual():
    """At a sheared equilibrium under an oblique b-controlled field (reactions on the particles'
    nodes, a rotated particle, every free Hbar row in play, stress-control rows nonsymmetric) the
    coupled rigid-space operator Z^T A Z + G is the central difference of Z^T R along the finite
    update Newton takes, in every block (u, bodies, p, Fbar, phi, Hbar; measured 5e-9 to 4e-8 of
    each block's size at eps = 1e-5, falling as eps^2); without the geometric stiffness the torque
    rows are off by 9e-4."""
    mats = _materials(1e4)
    rve = _sc(8)
    pb = build_cell_problem(np.asarray(rve.phase), rve.size, mats, {"rigid_particles": True}, magnetic=True)
    assert pb.bodies is not None
    given = np.array([[0, 0, 1], [1, 0, 0], [1, 1, 0]], bool)
    pb.set_control(~given, np.zeros((3, 3)), H_free=np.ones(3, bool),
                   B_target=np.array([0.0, 0.01, 0.05]) / pb.magnetic.B0)
    F = np.eye(3)
    F[0, 2] = 0.15
    newton_solve(pb, F, NewtonOptions(tol=1e-8))
    bodies, s = pb.bodies, pb.slices
    assert pb.nonsymmetric and bodies.sl[5].stop - bodies.sl[5].start == 3
    u0, p0, F0, phi0, H0 = pb.u.copy(), pb.p.copy(), pb.Fbar.copy(), pb.phi.copy(), pb.Hbar.copy()
    xi = np.random.default_rng(3).standard_normal(bodies.size)
    dx = bodies.Z(xi)
    du = dx[s[0]].reshape(u0.shape)
    dF = np.zeros(9)
    dF[pb.free_idx] = dx[s[2]]
    dF = dF.reshape(3, 3)
    dH = np.zeros(3)
    dH[pb.h_idx] = dx[s[4]]
    fits = pb.rigid.rotations(u0, F0, du, dF)

    def residual(e):
        u = u0 + e * du + pb.rigid.correction(fits, e, pb.zu)
        return pb.newton_residual(u, p0 + e * dx[s[1]], F0 + e * dF, phi0 + e * dx[s[3]].reshape(phi0.shape),
                                  H0 + e * dH)[0]

    eps = 1e-5
    fd = (residual(eps) - residual(-eps)) / (2 * eps)
    pb.newton_residual(u0, p0, F0, phi0, H0)
    Ax = bodies.apply(xi)
    scale = np.abs(Ax).max()
    for k, sl in enumerate(bodies.sl):  # every block, to its own size
        assert sl.stop > sl.start, k
        assert np.abs(fd - Ax)[sl].max() < 1e-6 * np.abs(Ax[sl]).max(), k
    plain = bodies.ZT(pb.apply(bodies.Z(xi)))
    q = bodies.sl[1]
    assert np.abs(fd - plain)[q].max() > 1e-4 * scale
    # the particles stayed rigid at that state: F a rotation in the voxels inside them
    Fq = pb.F[bodies.inside].reshape(-1, 3, 3)
    assert np.abs(np.einsum("nki,nkj->nij", Fq, Fq) - np.eye(3)).max() < 1e-10
    assert np.abs(Fq - np.eye(3)).max() > 1e-3  # and rotated


def test_laminate_under_a_field_keeps_the_full_system():
    """A stiff layer at 8e7 percolates: under a field across the layers 'auto' keeps the full system,
    whose answer stays exact (stress free with the paper's measure: F = I; B3 continuous, each
    layer's H3 from its own B(H)), and True says why not."""
    from scipy.optimize import brentq
    rve = fftmre.laminate(0.25, 8, normal=2)
    mats = _materials()
    c = rve.volume_fraction
    b3 = 0.05
    step = _magnetostriction(b3, 2)
    res = fftmre.solve(rve, mats, step, rigid_particles="auto")
    assert res.info["rigid_particles"] is False
    ms = PARTICLE.mu0_ms / MU0
    H_m = b3 / MU0
    H_p = brentq(lambda H: MU0 * (H + ms * np.tanh(PARTICLE.chi * H / ms)) - b3, 0.0, H_m)
    assert res.H[-1, 2] == pytest.approx((1 - c) * H_m + c * H_p, rel=1e-7)
    # at 8e7 the stress control meets its zeros only to the round-off floor (~9e-7 of the matrix's
    # modulus), which the matrix's shear compliance turns into F13 ~ 1e-6 (measured 4e-8)
    assert np.allclose(res.F[-1], np.eye(3), atol=1e-6)
    with pytest.raises(ValueError, match="percolate"):
        fftmre.solve(rve, mats, step, rigid_particles=True)


def test_krylov_per_newton_stays_bounded_at_the_paper_contrast():
    """SC 20 % at 8e7, 12^3, stress-free magnetostriction to 30 mT in 2 increments: 'auto' makes the
    particles rigid under the field, and the Krylov iterations per Newton step stay below a bound
    the full system exceeds (measured: rigid 96 and 201 per Newton step, the full system 589 and
    1411)."""
    res = fftmre.solve(_sc(12), _materials(), _magnetostriction(0.03, 2))
    assert res.converged and res.info["rigid_particles"] is True
    per_newton = res.krylov_iterations[1:] / np.maximum(res.newton_iterations[1:], 1)
    assert per_newton.max() <= KRYLOV_PER_NEWTON
    assert res.F[-1][2, 2] < 1.0 - 1e-2  # the field contracts the cell along it


def test_staggered_coupling_and_fixed_cell_with_rigid_particles():
    """The staggered coupling (its blocks masked on the rigid space) reaches the monolithic answer,
    and a fully prescribed Fbar under a field (the mean-pressure gauge, magnetic relaxation) gives
    the full system's stress to O(1/contrast) at 1e6."""
    rve, mats = _sc(8), _materials(1e6)
    step = _magnetostriction(0.02, 1)
    mono = fftmre.solve(rve, mats, step, rigid_particles=True)
    stag = fftmre.solve(rve, mats, step, rigid_particles=True, coupling="staggered")
    assert stag.info["rigid_particles"]
    # measured 8.3e-9 and 1.1e-10 (30 staggered Newton steps against 4 monolithic)
    assert _rel(stag.F[-1] - np.eye(3), mono.F[-1] - np.eye(3)) < 1e-7
    assert _rel(stag.B[-1], mono.B[-1]) < 1e-9
    fixed = Step(F=np.eye(3).tolist(), b=[0.0, 0.0, 0.02], increments=1)
    full = fftmre.solve(rve, mats, fixed, rigid_particles=False)
    rigid = fftmre.solve(rve, mats, fixed, rigid_particles=True)
    assert rigid.info["rigid_particles"]
    # measured 1.04e-5 (10 / contrast: the particles' own strain under the magnetic load) and 1.3e-10
    assert _rel(rigid.P_mech[-1], full.P_mech[-1]) < 1.5e-5
    assert _rel(rigid.B[-1], full.B[-1]) < 1e-8


def test_danas_measure_matches_full_system():
    """With the vacuum-Maxwell stress measure the control acts on <P> - the vacuum Maxwell stress, to
    which the particles' reactions add as to <P>: the full system's stress-free magnetostriction at
    1e6 to O(1/contrast) (measured: the strain, an elongation here, to 17 / contrast, <B> to 0.18 /
    contrast, at 1e6 and 1e7)."""
    rve, mats, step = _sc(8), _materials(1e6), _magnetostriction(0.02, 1)
    full = fftmre.solve(rve, mats, step, rigid_particles=False, stress_measure="danas")
    rigid = fftmre.solve(rve, mats, step, rigid_particles=True, stress_measure="danas")
    assert rigid.info["rigid_particles"]
    assert rigid.F[-1][2, 2] > 1.0 + 5e-3  # the measure's Maxwell load stretches the cell along b
    assert _rel(rigid.F[-1] - np.eye(3), full.F[-1] - np.eye(3)) < 25.0 / 1e6
    assert _rel(rigid.P[-1], full.P[-1]) < 1e-6
    assert _rel(rigid.B[-1], full.B[-1]) < 0.3 / 1e6
