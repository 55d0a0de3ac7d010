"""Maxwell-branch kernel: consistent tangent, convergence, accuracy in dt, det Fv, objectivity."""


import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from fftmre.materials.viscous import (BREAKDOWN, CONVERGED, EXPONENTIAL, viscous_step,
                                      viscous_update)

MU_V, TAU_V = 1.52e3, 0.22e3          # paper, Table 1
RELAX = TAU_V / (np.sqrt(2) * MU_V)   # small-strain relaxation time, ~0.1 s
METHODS = ["backward_euler", "exponential"]


def spec_rate(F, Fv):
    """dFv/dt = Fe^-1 D_v Fe Fv written as in docs/physics.md section 3 (no simplification)."""
    J = np.linalg.det(F)
    Fe = F @ np.linalg.inv(Fv)
    sig = MU_V / J * Fe @ Fe.T
    D = (sig - np.trace(sig) / 3 * np.eye(3)) / (np.sqrt(2) * TAU_V)
    return np.linalg.solve(Fe, D @ Fe) @ Fv, np.linalg.solve(Fe, D @ Fe)


def random_state(rng, m, amp=0.25):
    """General F (det != 1) and an already flowed, non-symmetric Fv_old."""
    F = np.eye(3) + amp * rng.standard_normal((m, 3, 3))
    Fv_old = np.eye(3) + 0.1 * rng.standard_normal((m, 3, 3))
    return F, Fv_old


def uniaxial(lam):
    return np.diag([lam ** -0.5, lam ** -0.5, lam])


def relaxation_stretch(t, t_ramp=0.1, lam_end=0.95):
    return np.where(t < t_ramp, 1.0 + (lam_end - 1.0) * t / t_ramp, lam_end)


def run_history(times, F_of_t, method):
    Fv = np.eye(3)
    P_hist, Fv_hist = [], []
    for n, t in enumerate(times):
        dt = t - times[n - 1] if n else 0.0
        Fv, P, _, flag = viscous_step(F_of_t(t), Fv, MU_V, TAU_V, dt, method)
        assert flag == CONVERGED
        P_hist.append(P)
        Fv_hist.append(Fv)
    return np.array(P_hist), np.array(Fv_hist)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("dt", [0.1 * RELAX, RELAX, 10 * RELAX])
def test_tangent_matches_finite_differences(method, dt):
    rng = np.random.default_rng(7)
    F, Fv_old = random_state(rng, 3)
    _, _, T, flags = viscous_step(F, Fv_old, MU_V, TAU_V, dt, method)
    assert np.all(flags == CONVERGED)
    eps = 1e-6
    T_fd = np.empty_like(T)
    for k in range(3):
        for l in range(3):
            dF = np.zeros((3, 3))
            dF[k, l] = eps
            Pp = viscous_step(F + dF, Fv_old, MU_V, TAU_V, dt, method)[1]
            Pm = viscous_step(F - dF, Fv_old, MU_V, TAU_V, dt, method)[1]
            T_fd[..., k, l] = (Pp - Pm) / (2 * eps)
    for m in range(F.shape[0]):
        err = np.abs(T_fd[m] - T[m]).max() / np.abs(T[m]).max()
        assert err < 1e-6, (method, dt, m, err)
    # the viscous flow must matter here, else the test would only check the elastic part
    T0 = viscous_step(F, Fv_old, MU_V, TAU_V, 0.0, method)[2]
    assert np.abs(T - T0).max() > 1e-2 * np.abs(T0).max()


@pytest.mark.parametrize("method", METHODS)
def test_residual_converged(method):
    rng = np.random.default_rng(3)
    F, Fv_old = random_state(rng, 20)
    for dt in (0.05 * RELAX, RELAX):
        Fv, _, _, flags = viscous_step(F, Fv_old, MU_V, TAU_V, dt, method)
        assert np.all(flags == CONVERGED)
        for m in range(F.shape[0]):
            rate, L = spec_rate(F[m], Fv[m])
            if method == "backward_euler":
                R = Fv[m] - Fv_old[m] - dt * rate
            else:
                R = Fv[m] - expm(dt * L) @ Fv_old[m]
            assert np.linalg.norm(R) < 1e-13 * np.linalg.norm(Fv[m]), (dt, m, np.linalg.norm(R))


def test_first_order_in_dt():
    """Uniaxial relaxation at a point against solve_ivp of the flow rule as written in the spec."""
    t_end = 0.6

    def F_of_t(t):
        return uniaxial(float(relaxation_stretch(t)))

    def rhs(t, y):
        return spec_rate(F_of_t(t), y.reshape(3, 3))[0].ravel()

    dts = [0.02, 0.01, 0.005, 0.0025]
    t_fine = np.arange(0.0, t_end + 1e-12, dts[-1])
    ref = {}
    # restart at the kink of the ramp so the reference is accurate to rtol
    y0 = np.eye(3).ravel()
    for a, b in ((0.0, 0.1), (0.1, t_end)):
        sel = (t_fine >= a - 1e-12) & (t_fine <= b + 1e-12)
        sol = solve_ivp(rhs, (a, b), y0, t_eval=t_fine[sel], rtol=1e-12, atol=1e-14, method="DOP853")
        for t, y in zip(sol.t, sol.y.T):
            ref[round(t, 9)] = y.reshape(3, 3)
        y0 = sol.y[:, -1]

    for method in METHODS:
        errors = []
        for dt in dts:
            times = np.arange(0.0, t_end + 1e-12, dt)
            P, _ = run_history(times, F_of_t, method)
            P_ref = np.array([MU_V * F_of_t(t) @ np.linalg.inv(ref[round(t, 9)].T @ ref[round(t, 9)])
                              for t in times])
            errors.append(np.abs(P[:, 2, 2] - P_ref[:, 2, 2]).max() / np.abs(P_ref[:, 2, 2]).max())
        orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
        print(f"\n{method}: max rel. error of P_v33 for dt = {dts}: "
              f"{', '.join(f'{e:.3e}' for e in errors)}; observed orders {np.round(orders, 3)}")
        assert np.all((orders > 0.8) & (orders < 1.2)), (method, orders)


@pytest.mark.parametrize("case", ["compression", "shear"])
def test_det_fv(case):
    """0.1 s ramp + 2 s hold at dt = 0.005 s (docs/physics.md section 3)."""
    dt = 0.005
    times = np.arange(0.0, 2.1 + 1e-12, dt)

    def F_of_t(t):
        s = min(t / 0.1, 1.0)
        if case == "compression":
            return uniaxial(1.0 - 0.05 * s)
        F = np.eye(3)
        F[0, 2] = 0.2 * s
        return F

    drift = {}
    for method in METHODS:
        _, Fv = run_history(times, F_of_t, method)
        drift[method] = np.abs(np.linalg.det(Fv) - 1.0).max()
    print(f"\n{case}: max |det Fv - 1| over the history: backward Euler {drift['backward_euler']:.3e}, "
          f"exponential {drift['exponential']:.3e}")
    assert drift["exponential"] < 1e-12
    assert drift["backward_euler"] > 1e-8     # the paper's update does drift


@pytest.mark.parametrize("method", METHODS)
def test_objectivity(method):
    rng = np.random.default_rng(11)
    F, Fv_old = random_state(rng, 5)
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    Q *= np.sign(np.linalg.det(Q))
    Fv, P, _, _ = viscous_step(F, Fv_old, MU_V, TAU_V, RELAX, method)
    FvQ, PQ, _, flags = viscous_step(Q @ F, Fv_old, MU_V, TAU_V, RELAX, method)
    assert np.all(flags == CONVERGED)
    assert np.allclose(FvQ, Fv, rtol=0, atol=1e-13)
    assert np.abs(PQ - Q @ P).max() < 1e-12 * np.abs(P).max()


@pytest.mark.parametrize("method", METHODS)
def test_limits_dt_zero_and_infinite(method):
    rng = np.random.default_rng(5)
    F, Fv_old = random_state(rng, 4)
    Fv, P, T, flags = viscous_step(F, Fv_old, MU_V, TAU_V, 0.0, method)
    assert np.all(flags == CONVERGED) and np.array_equal(Fv, Fv_old)
    Cvi = np.linalg.inv(np.swapaxes(Fv_old, 1, 2) @ Fv_old)
    assert np.allclose(P, MU_V * F @ Cvi, rtol=1e-14, atol=0)
    T_el = MU_V * np.einsum("ik,mlj->mijkl", np.eye(3), Cvi)
    assert np.allclose(T, T_el, rtol=1e-14, atol=0)

    # dt -> infinity: Fe relaxes to a scaled rotation, the deviatoric viscous stress vanishes like 1/dt
    prev = None
    for dt in (1e2 * RELAX, 1e4 * RELAX, 1e6 * RELAX):
        Fv, _, _, flags = viscous_step(F, Fv_old, MU_V, TAU_V, dt, method)
        assert np.all(flags == CONVERGED)
        Fe = F @ np.linalg.inv(Fv)
        b = Fe @ np.swapaxes(Fe, 1, 2)
        dev = b - np.trace(b, axis1=1, axis2=2)[:, None, None] / 3 * np.eye(3)
        ratio = (np.linalg.norm(dev, axis=(1, 2)) / np.linalg.norm(b, axis=(1, 2))).max()
        if prev is not None:
            assert ratio < 2e-2 * prev
        prev = ratio
    assert prev < 1e-6


@pytest.mark.parametrize("method", METHODS)
def test_large_strains_and_long_steps_converge(method):
    """Strong distortions with k up to ~1e7: backward Euler then needs its continuation in k."""
    rng = np.random.default_rng(3)
    F, Fv_old = random_state(rng, 200, amp=1.0)
    keep = np.linalg.det(F) > 0.05
    for dt in (RELAX, 1e5 * RELAX, 1e8 * RELAX):
        flags = viscous_step(F[keep], Fv_old[keep], MU_V, TAU_V, dt, method)[3]
        assert np.all(flags == CONVERGED), (dt, np.bincount(flags))


def test_failures_are_flagged_not_looped():
    F = np.stack([np.eye(3), np.diag([1.0, 1.0, -1.0]), np.full((3, 3), np.nan)])
    Fv_old = np.broadcast_to(np.eye(3), F.shape).copy()
    for method in (0, EXPONENTIAL):
        Fv, P, T, flags = (np.empty_like(F), np.empty_like(F), np.empty(F.shape + (3, 3)),
                           np.empty(3, dtype=np.int32))
        viscous_update(F, Fv_old, MU_V, TAU_V, RELAX, method, Fv, P, T, flags)
        assert list(flags) == [CONVERGED, BREAKDOWN, BREAKDOWN]
        # the frozen-branch fallback keeps a det F < 0 point finite
        assert np.array_equal(Fv[1], np.eye(3)) and np.all(np.isfinite(P[1])) and np.all(np.isfinite(T[1]))


def test_update_converges_on_many_random_points():
    """Every point of a large random batch converges, for both updates (throughput: bench/)."""
    M = 16 ** 3
    rng = np.random.default_rng(0)
    F = np.eye(3) + 0.05 * rng.standard_normal((M, 3, 3))
    Fv_old = np.broadcast_to(np.eye(3), (M, 3, 3)).copy()
    Fv, P = np.empty_like(F), np.empty_like(F)
    T = np.empty((M, 3, 3, 3, 3))
    flags = np.empty(M, dtype=np.int32)
    for code in (0, EXPONENTIAL):
        viscous_update(F, Fv_old, MU_V, TAU_V, 0.05 * RELAX, code, Fv, P, T, flags)
        assert np.all(flags == CONVERGED)
        assert np.all(np.isfinite(P)) and np.all(np.isfinite(T))