"""Magnetic-only cell problem (fftmre.magnetostatics): exact solutions, limits, consistency.

Reference results used below
----------------------------
- Laminate, linear phases: mu_eff = harmonic mean across the layers, arithmetic mean along them.
  Both discretizations represent the exact piecewise-linear potential (FE nodes sit on the layer
  interfaces; for Fourier collocation the even number of particle planes keeps the field free of
  the removed Nyquist mode), so agreement is to solver tolerance.
- Laminate, tanh phases: H_t (tangential) is uniform, B_n is uniform; per phase H_n follows from
  B_n(H_t, H_n) = B_n (monotone, scipy brentq), and sum_p c_p H_n,p = Hbar_n fixes B_n.
- Maxwell-Garnett (Clausius-Mossotti) for spheres of relative permeability mu in a unit matrix,
  (mu_eff - 1) / (mu_eff + 2) = c (mu - 1) / (mu + 2): exact to O(c^(10/3)) for the SC lattice.
- Rayleigh's SC-lattice formula, dipole + octupole terms (Rayleigh 1892, coefficients as
  corrected by McPhedran & McKenzie 1978, Proc. R. Soc. A 359, 45)::

      mu_eff = 1 + 3 c / ( (mu + 2)/(mu - 1) - c - b1 T3 c^(10/3) / (1 - b2 T3 c^(7/3)) ),
      T3 = (mu - 1)/(mu + 4/3),  b1 = 16 S4^2 (3/(4 pi))^(10/3) = 1.3047,
                                 b2 = 20 S6 (3/(4 pi))^(7/3)  = 0.4054,

  with the SC lattice sums S4 = sum' P4(cos t)/r^5 = 3.10822 and S6 = sum' P6(cos t)/r^7 =
  0.57333 (re-derived and summed numerically for this test: the dipole field of the lattice
  has an l = 3 component -4 S4 B1 at a sphere, whose octupole response feeds back -4 S4 B3 into
  the dipole equation; b2 is the octupole self-interaction). The next term, O(c^(14/3)), moves
  mu_eff by < 1e-4 relative at c = 0.2. Rayleigh's original octupole coefficient was 1.65.
"""
import math
import warnings

import numpy as np
import pytest
from scipy.optimize import brentq

import fftmre
from fftmre import MU0, Material
from fftmre.discretization import make_discretization
from fftmre.grid import Grid
from fftmre.magnetostatics import MagneticProblem, induction_and_tangent, magnetic_units, solve_magnetic
from fftmre.materials import magnetic as mg

DISCS = ["fe", "fourier"]
MATRIX = Material(mu=1.03e3, name="matrix")
H_UNIT = magnetic_units(MATRIX.mu)[0]  # 28.6 kA/m


def particle(chi, mu0_ms=2.5):
    return Material(mu=1.03e3, chi=chi, mu0_ms=mu0_ms, name="particle")


def solve(rve, mats, **kw):
    kw.setdefault("threads", 1)
    kw.setdefault("tol", 1e-10)
    res = solve_magnetic(rve, mats, **kw)
    assert res.converged, res.message
    return res


def rayleigh_sc(mu, c):
    T3 = (mu - 1.0) / (mu + 4.0 / 3.0)
    octupole = 1.3047 * T3 * c ** (10.0 / 3.0) / (1.0 - 0.4054 * T3 * c ** (7.0 / 3.0))
    return 1.0 + 3.0 * c / ((mu + 2.0) / (mu - 1.0) - c - octupole)


def maxwell_garnett(mu, c):
    b = (mu - 1.0) / (mu + 2.0)
    return (1.0 + 2.0 * c * b) / (1.0 - c * b)


# ---------------------------------------------------------------------------------------------
# kernels and operators
# ---------------------------------------------------------------------------------------------

def test_rayleigh_coefficients_from_lattice_sums():
    """b1, b2 of the formula above follow from the SC lattice sums (cube truncation ~ R^-2)."""
    from numpy.polynomial import legendre

    sums = []
    for R in (16, 24):
        i = np.arange(-R, R + 1, dtype=float)
        x, y, z = np.meshgrid(i, i, i, indexing="ij")
        r = np.sqrt(x * x + y * y + z * z)
        m = r > 0
        mu = z[m] / r[m]
        sums.append(((legendre.legval(mu, [0] * 4 + [1]) / r[m] ** 5).sum(),
                     (legendre.legval(mu, [0] * 6 + [1]) / r[m] ** 7).sum()))
    # Richardson extrapolation of the R^-2 truncation error
    S4 = (24 ** 2 * sums[1][0] - 16 ** 2 * sums[0][0]) / (24 ** 2 - 16 ** 2)
    S6 = sums[1][1]
    assert S4 == pytest.approx(3.10822, abs=2e-4)
    assert S6 == pytest.approx(0.57333, abs=1e-4)
    a = 3.0 / (4.0 * math.pi)
    assert 16 * S4 ** 2 * a ** (10 / 3) == pytest.approx(1.3047, abs=3e-4)
    assert 20 * S6 * a ** (7 / 3) == pytest.approx(0.4054, abs=3e-4)


@pytest.mark.parametrize("chi, ms", [(0.0, 0.0), (30.0, 2.0), (5.0, math.inf)])
def test_induction_kernel_matches_magnetic_tangents(chi, ms):
    rng = np.random.default_rng(1)
    M = 40
    F = np.eye(3) + 0.2 * rng.standard_normal((M, 3, 3))
    H = rng.standard_normal((M, 3)) * np.logspace(-6, 1, M)[:, None] * ms if ms and np.isfinite(ms) else \
        rng.standard_normal((M, 3))
    H[0] = 0.0
    B, dBdH = induction_and_tangent(F, H, chi, ms, 1.0)
    P, B2, dPdF, dPdH, dBdH2 = (np.empty((M, 3, 3)), np.empty((M, 3)), np.empty((M, 3, 3, 3, 3)),
                                np.empty((M, 3, 3, 3)), np.empty((M, 3, 3)))
    mg.magnetic_tangents(F, H, chi, ms, 1.0, P, B2, dPdF, dPdH, dBdH2)
    np.testing.assert_allclose(B, B2, rtol=1e-14, atol=1e-300)
    np.testing.assert_allclose(dBdH, dBdH2, rtol=1e-14, atol=1e-300)
    # homogeneous-F path
    Bh, dBh = induction_and_tangent(F[3], H, chi, ms, 1.0)
    Bref, dref = induction_and_tangent(np.broadcast_to(F[3], (M, 3, 3)), H, chi, ms, 1.0)
    np.testing.assert_array_equal(Bh, Bref)
    np.testing.assert_array_equal(dBh, dref)


def _random_problem(disc_name, coupling=False, n=(6, 5, 4), free=None):
    grid = Grid(n, size=(1.0, 0.8, 0.7), planner="estimate", threads=1)
    disc = make_discretization(disc_name, grid)
    rng = np.random.default_rng(7)
    ph = rng.integers(0, 3, grid.n_voxels)
    chi = np.array([0.0, 30.0, 4.0])[ph]
    ms = np.array([0.0, 1.5, math.inf])[ph]
    F = np.eye(3) + 0.15 * rng.standard_normal((grid.n_voxels, disc.nq, 3, 3))
    pb = MagneticProblem(disc, chi, ms, 1.0, F=F, coupling=coupling)
    if free is not None:
        pb.set_control(free, np.array([0.3, -0.2, 0.9]))
    pb.phi[...] = 0.05 * rng.standard_normal(pb.phi.shape)
    pb.Hbar = np.array([0.2, -0.1, 0.6])
    return pb, rng


@pytest.mark.parametrize("disc_name", DISCS)
def test_apply_is_the_linearization_and_symmetric(disc_name):
    pb, rng = _random_problem(disc_name, free=np.array([True, False, True]))
    phi0, H0 = pb.phi.copy(), pb.Hbar.copy()
    R0 = pb.system_residual().copy()
    x = rng.standard_normal(pb.size)
    x[:pb.N] -= x[:pb.N].mean()
    Sx = pb.system_apply(x).copy()
    eps = 1e-6
    dH = np.zeros(3)
    dH[pb.free_idx] = x[pb.N:]

    def R_at(t):
        pb.phi[...] = phi0 + t * x[:pb.N].reshape(pb.phi.shape)
        pb.Hbar = H0 + t * dH
        return pb.system_residual().copy()

    fd = (R_at(eps) - R_at(-eps)) / (2 * eps)  # = A x = -S x
    pb.phi[...], pb.Hbar = phi0, H0
    assert np.allclose(pb.system_residual(), R0)
    scale = np.abs(Sx).max()
    np.testing.assert_allclose(-fd, Sx, atol=1e-7 * scale)
    # S symmetric positive definite
    y = rng.standard_normal(pb.size)
    y[:pb.N] -= y[:pb.N].mean()
    Sy = pb.system_apply(y).copy()
    assert x @ Sy == pytest.approx(y @ Sx, rel=1e-12)
    assert x @ Sx > 0 and y @ Sy > 0


def test_coupling_hooks_match_finite_differences():
    pb, rng = _random_problem("fe", coupling=True)
    pb.evaluate()
    F0 = pb.F.copy()
    H0 = pb.H.reshape(pb.M, 3).copy()
    P0 = pb.P.copy()
    dF = rng.standard_normal((pb.M, 3, 3))
    dH = rng.standard_normal((pb.M, 3))
    dB_F = pb.coupling_apply_F(dF)
    dP_H = pb.coupling_apply_H(dH)
    dP_F = pb.stress_apply_F(dF)
    # the kernel itself is FD-tested; here: the hooks assemble the blocks at the right points,
    # and dB/dF = -(dP/dH)^T is consistent with B(F) at fixed H
    eps = 1e-6
    Bp = [None, None]
    Pp = [None, None]
    for s, sgn in enumerate((1, -1)):
        Bp[s] = np.empty((pb.M, 3))
        Pp[s] = np.empty((pb.M, 3, 3))
        for c, ms, pts in pb.phases:
            Fm = F0[pts] + sgn * eps * dF[pts]
            P, B, dPdF, dPdH, dBdH = (np.empty((pts.size, 3, 3)), np.empty((pts.size, 3)),
                                      np.empty((pts.size, 3, 3, 3, 3)), np.empty((pts.size, 3, 3, 3)),
                                      np.empty((pts.size, 3, 3)))
            mg.magnetic_tangents(np.ascontiguousarray(Fm), np.ascontiguousarray(H0[pts]), c, ms, 1.0,
                                 P, B, dPdF, dPdH, dBdH)
            Bp[s][pts] = B
            Pp[s][pts] = P
    fdB = (Bp[0] - Bp[1]) / (2 * eps)
    fdP = (Pp[0] - Pp[1]) / (2 * eps)
    np.testing.assert_allclose(dB_F, fdB, atol=1e-6 * np.abs(fdB).max())
    np.testing.assert_allclose(dP_F, fdP, atol=1e-6 * np.abs(fdP).max())
    # dP/dH by FD in H
    Pq = []
    for sgn in (1, -1):
        Pq.append(np.empty((pb.M, 3, 3)))
        for c, ms, pts in pb.phases:
            Hm = np.ascontiguousarray(H0[pts] + sgn * eps * dH[pts])
            P = np.empty((pts.size, 3, 3))
            mg.magnetic_stress_induction(np.ascontiguousarray(F0[pts]), Hm, c, ms, 1.0, P, np.empty((pts.size, 3)))
            Pq[-1][pts] = P
    fdPH = (Pq[0] - Pq[1]) / (2 * eps)
    np.testing.assert_allclose(dP_H, fdPH, atol=1e-6 * np.abs(fdPH).max())
    np.testing.assert_array_equal(pb.P, P0)
    # the magnetic-only evaluate gives the same B and dB/dH as the coupled one
    pb2 = MagneticProblem(pb.disc, pb.chi_vox, pb.ms_vox, 1.0, F=F0)
    pb2.phi[...] = pb.phi
    pb2.Hbar = pb.Hbar
    pb2.evaluate()
    np.testing.assert_allclose(pb2.B, pb.B, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(pb2.dBdH, pb.dBdH, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("disc_name", DISCS)
def test_preconditioner_inverts_the_reference_medium(disc_name):
    """Homogeneous medium of the reference permeability: M S = identity on the fluctuations."""
    grid = Grid((8, 6, 10), size=(1.0, 2.0, 0.5), planner="estimate", threads=1)
    disc = make_discretization(disc_name, grid)
    pb = MagneticProblem(disc, 2.0, math.inf, 1.0, mu_ref="arithmetic")
    assert pb.mu_ref == 3.0
    pb.set_control(np.ones(3, bool), np.zeros(3))
    pb.evaluate()
    rng = np.random.default_rng(3)
    x = rng.standard_normal(pb.size)
    if disc_name == "fourier":  # remove the null modes of the spectral gradient (Nyquist-only)
        xh = np.fft.rfftn(x[:pb.N].reshape(grid.shape))
        xh[np.abs(pb.precond.kinv) == 0] = 0.0
        x[:pb.N] = np.fft.irfftn(xh, grid.shape, axes=(0, 1, 2)).ravel()
    x[:pb.N] -= x[:pb.N].mean()
    z = pb.system_preconditioner(pb.system_apply(x).copy())
    np.testing.assert_allclose(z, x, atol=1e-12 * np.abs(x).max())


# ---------------------------------------------------------------------------------------------
# laminates
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("disc_name", DISCS)
@pytest.mark.parametrize("normal", [0, 2])
def test_linear_laminate_harmonic_and_arithmetic_means(disc_name, normal):
    shape = [4, 4, 4]
    shape[normal] = 16
    rve = fftmre.laminate(0.25, shape, normal=normal)
    c = rve.volume_fraction
    mats = [MATRIX, particle(chi=9.0)]
    mu_h = 1.0 / (c / 10.0 + (1.0 - c))
    mu_a = c * 10.0 + (1.0 - c)
    for d in range(3):
        H = np.zeros(3)
        H[d] = 0.3 * H_UNIT
        res = solve(rve, mats, H=H, linear=True, discretization=disc_name)
        expect = np.zeros(3)
        expect[d] = (mu_h if d == normal else mu_a) * MU0 * H[d]
        np.testing.assert_allclose(res.B, expect, rtol=1e-9, atol=1e-12 * abs(expect[d]))
    # B control across the layers returns the harmonic-mean field
    Bt = np.zeros(3)
    Bt[normal] = 0.02
    res = solve(rve, mats, B=Bt, linear=True, discretization=disc_name)
    np.testing.assert_allclose(res.B, Bt, rtol=1e-9, atol=1e-14)
    assert res.H[normal] == pytest.approx(Bt[normal] / (MU0 * mu_h), rel=1e-9)


def _tanh_laminate_exact(c, chis, mss, Hbar, normal=2):
    """Average B of the exact laminate solution (SI): layers normal to ``normal``."""
    t = [i for i in range(3) if i != normal]
    Ht = Hbar[t]

    def b_normal(Hn, chi, ms):
        h = np.zeros(3)
        h[t] = Ht
        h[normal] = Hn
        s = np.linalg.norm(h)
        g = chi if (chi == 0 or s == 0) else ms * math.tanh(chi * s / ms) / s
        return MU0 * (1.0 + g) * Hn, MU0 * (1.0 + g)

    def Hn_of(Bn, chi, ms):
        lim = abs(Bn) / MU0 + 1.0
        return brentq(lambda x: b_normal(x, chi, ms)[0] - Bn, -lim, lim, xtol=1e-14 * lim, rtol=1e-15)

    def mismatch(Bn):
        return sum(cp * Hn_of(Bn, ch, m) for cp, ch, m in zip(c, chis, mss)) - Hbar[normal]

    Bmax = MU0 * (1.0 + max(chis)) * abs(Hbar[normal]) + 1e-30
    Bn = brentq(mismatch, -Bmax - 1e-12, Bmax + 1e-12, xtol=1e-15 * Bmax, rtol=1e-15) if Hbar[normal] else 0.0
    Bavg = np.zeros(3)
    Bavg[normal] = Bn
    for cp, ch, m in zip(c, chis, mss):
        Hn = Hn_of(Bn, ch, m) if Bn else 0.0
        Bavg[t] += cp * b_normal(Hn, ch, m)[1] * Ht
    return Bavg


@pytest.mark.parametrize("disc_name", DISCS)
def test_tanh_laminate_matches_exact_1d_solution_up_to_saturation(disc_name):
    rve = fftmre.laminate(0.5, (4, 4, 16), normal=2)
    c = [1.0 - rve.volume_fraction, rve.volume_fraction]
    p = particle(chi=30.0, mu0_ms=2.5)
    mats = [MATRIX, p]
    ms = p.ms
    direction = np.array([0.6, 0.0, 0.8])
    # from the linear range to beyond saturation of the particles (ms / chi = 66 kA/m, ms = 2 MA/m)
    for H in (0.2e4, 1e5, 1e6, 5e6):
        Hbar = H * direction
        res = solve(rve, mats, H=Hbar, discretization=disc_name)
        exact = _tanh_laminate_exact(c, [0.0, 30.0], [0.0, ms], Hbar)
        np.testing.assert_allclose(res.B, exact, rtol=1e-8, atol=1e-9 * np.abs(exact).max())
        assert res.newton <= 12


# ---------------------------------------------------------------------------------------------
# spheres
# ---------------------------------------------------------------------------------------------

def _mu_eff(rve, disc_name, chi=30.0):
    res = solve(rve, [MATRIX, particle(chi)], H=[0.0, 0.0, 0.1 * H_UNIT], linear=True,
                discretization=disc_name, tol=1e-9)
    return res.B[2] / (MU0 * 0.1 * H_UNIT), res


@pytest.mark.parametrize("disc_name", DISCS)
def test_single_sphere_approaches_the_dilute_maxwell_garnett_limit(disc_name):
    """Growing cell at a fixed sphere (radius 3.5 voxels), then a finer sphere at c ~ 0.03.

    MG/Clausius-Mossotti is exact in the dilute limit, so the polarizability of the sphere
    recovered from MG, (mu_eff - 1)/(c (mu_eff + 2)), must become independent of the cell as c -> 0
    while the plain dilute slope (mu_eff - 1)/(3 c) keeps its O(c) interaction error; what remains
    is the voxel sphere's polarizability error, which must shrink with the sphere's resolution.
    """
    beta = 30.0 / 33.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fftmre.microstructure.VoxelFractionWarning)
        cm, dil = [], []
        for n in (12, 16, 24):
            rve = fftmre.single_sphere(4.0 / 3.0 * math.pi * (3.5 / n) ** 3, n)
            mu, _ = _mu_eff(rve, disc_name)
            cv = rve.volume_fraction
            cm.append((mu - 1.0) / ((mu + 2.0) * cv * beta) - 1.0)
            dil.append((mu - 1.0) / (3.0 * beta * cv) - 1.0)
        # the MG-normalized polarizability settles (changes < 1 % of itself between the last two cells)
        assert abs(cm[2] - cm[1]) < 0.01 * (1.0 + cm[2])
        # the dilute formula's error falls with c, to the polarizability error
        assert dil[0] > dil[1] > dil[2] > cm[2] - 0.005
        err = []
        for R, n in ((3.0, 16), (6.0, 32)):
            rve = fftmre.single_sphere(4.0 / 3.0 * math.pi * (R / n) ** 3, n)
            mu, _ = _mu_eff(rve, disc_name)
            cv = rve.volume_fraction
            err.append(abs(mu - maxwell_garnett(31.0, cv)) / (maxwell_garnett(31.0, cv) - 1.0))
        # measured: fe 0.219 -> 0.122, fourier 0.090 -> 0.070 (radius 3 -> 6 voxels)
        assert err[1] < 0.85 * err[0]
        assert err[1] < {"fe": 0.13, "fourier": 0.08}[disc_name]


@pytest.mark.parametrize("disc_name", DISCS)
def test_sc_lattice_converges_toward_rayleigh(disc_name):
    errs, iters = [], []
    for n in (16, 24, 32):
        rve = fftmre.lattice("sc", 0.2, n)
        mu, res = _mu_eff(rve, disc_name)
        ref = rayleigh_sc(31.0, rve.volume_fraction)
        errs.append((mu - ref) / (ref - 1.0))
        iters.append(res.cg)
    assert errs[0] > errs[1] > errs[2] > 0.0  # from above (staircase spheres), monotonically
    order = math.log(errs[0] / errs[2]) / math.log(2.0)
    assert order > 0.7
    assert errs[2] < {"fe": 0.09, "fourier": 0.06}[disc_name]
    assert max(iters) - min(iters) <= 3  # grid-independent CG iterations


def test_fe_refinement_of_a_fixed_geometry_decreases_mu_eff():
    """Conforming Q1: refining the mesh of the same voxel geometry can only lower the field energy's
    maximum, i.e. mu_eff (H control) decreases monotonically toward the voxel geometry's value."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fftmre.microstructure.VoxelFractionWarning)
        base = fftmre.lattice("sc", 0.2, 8).phase
    mus = []
    for k in (1, 2, 3):
        phase = np.repeat(np.repeat(np.repeat(base, k, 0), k, 1), k, 2)
        mu, _ = _mu_eff(phase, "fe")
        mus.append(mu)
    assert mus[0] > mus[1] > mus[2]


# ---------------------------------------------------------------------------------------------
# consistency of the macroscopic quantities
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("disc_name", DISCS)
def test_average_induction_is_minus_the_energy_derivative(disc_name):
    rve = fftmre.lattice("sc", 0.2, 10)
    mats = [MATRIX, particle(chi=30.0, mu0_ms=1.0)]
    F = np.array([[1.1, 0.05, 0.0], [0.0, 0.95, 0.02], [0.03, 0.0, 0.96]])
    H = np.array([0.3, -0.2, 1.0]) * 4e4  # knee of the particles' curve: ms / chi = 26.5 kA/m
    res = solve(rve, mats, H=H, F=F, discretization=disc_name, tol=1e-12)
    dW = np.zeros(3)
    for i in range(3):
        d = np.zeros(3)
        d[i] = 1e-4 * np.linalg.norm(H)
        Wp = solve(rve, mats, H=H + d, F=F, discretization=disc_name, tol=1e-12).energy
        Wm = solve(rve, mats, H=H - d, F=F, discretization=disc_name, tol=1e-12).energy
        dW[i] = (Wp - Wm) / (2 * d[i])
    np.testing.assert_allclose(res.B, -dW, rtol=1e-6, atol=1e-6 * np.linalg.norm(res.B))


@pytest.mark.parametrize("disc_name", DISCS)
def test_B_control_returns_the_prescribed_induction(disc_name):
    rve = fftmre.lattice("sc", 0.2, 10)
    mats = [MATRIX, particle(chi=30.0, mu0_ms=1.0)]
    Bt = np.array([0.1, 0.0, 0.6])  # T: well into saturation of the particles
    tol = 1e-9
    res = solve(rve, mats, B=Bt, discretization=disc_name, tol=tol)
    assert np.linalg.norm(res.B - Bt) <= 2 * tol * np.linalg.norm(Bt)
    back = solve(rve, mats, H=res.H, discretization=disc_name, tol=tol)
    np.testing.assert_allclose(back.B, Bt, rtol=1e-7, atol=1e-7 * np.linalg.norm(Bt))


@pytest.mark.parametrize("disc_name", DISCS)
def test_deformed_laminate_is_the_eulerian_laminate(disc_name):
    """Uniform F: <b> = mu_eul <h> with the deformed laminate's means, i.e.
    <B> = J F^-1 mu_eul F^-T Hbar, mu_eul = mu_h n n + mu_a (I - n n), n ~ F^-T e_normal."""
    rve = fftmre.laminate(0.5, (4, 4, 16), normal=2)
    c = rve.volume_fraction
    mats = [MATRIX, particle(chi=5.0)]
    F = np.array([[1.2, 0.3, 0.1], [0.0, 0.9, -0.2], [0.15, 0.0, 0.95]])
    J = np.linalg.det(F)
    Fi = np.linalg.inv(F)
    n = Fi.T @ np.array([0.0, 0.0, 1.0])
    n /= np.linalg.norm(n)
    mu_h = 1.0 / (c / 6.0 + (1.0 - c))
    mu_a = c * 6.0 + (1.0 - c)
    mu_eul = MU0 * (mu_h * np.outer(n, n) + mu_a * (np.eye(3) - np.outer(n, n)))
    H = np.array([0.2, -0.5, 0.7]) * H_UNIT
    res = solve(rve, mats, H=H, F=F, linear=True, discretization=disc_name)
    expect = J * Fi @ mu_eul @ Fi.T @ H
    np.testing.assert_allclose(res.B, expect, rtol=1e-9, atol=1e-10 * np.linalg.norm(expect))
    np.testing.assert_allclose(res.b, mu_eul @ res.h, rtol=1e-9, atol=1e-10 * np.linalg.norm(expect))
    # a homogeneous saturating phase: B = mu0 J (1 + g(|h|)) C^-1 H exactly, no iteration
    p = particle(chi=30.0)
    res = solve(np.zeros((4, 4, 4), np.int8), [p], H=H * 20, F=F, discretization=disc_name)
    h = Fi.T @ (H * 20)
    s = np.linalg.norm(h)
    g = p.ms * math.tanh(30.0 * s / p.ms) / s
    np.testing.assert_allclose(res.B, MU0 * J * (1 + g) * Fi @ Fi.T @ (H * 20), rtol=1e-13)
    assert res.cg == 0


def test_zero_field_and_reference_invariance():
    rve = fftmre.lattice("sc", 0.2, 12)
    mats = [MATRIX, particle(chi=30.0)]
    res = solve(rve, mats)
    assert res.cg == 0 and np.all(res.B == 0.0) and res.energy == 0.0
    its = {}
    for ref in ("vacuum", "geometric", "arithmetic", 7.0):
        r = solve(rve, mats, H=[0.0, 0.0, 1e4], mu_ref=ref, tol=1e-8)
        its[ref] = (r.cg, r.B[2])
    # CG is invariant under scaling of the (single reference medium) preconditioner
    assert len({v[0] for v in its.values()}) == 1
    assert np.ptp([v[1] for v in its.values()]) <= 1e-7 * its["vacuum"][1]
