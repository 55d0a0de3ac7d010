"""The fused Newton operator (one pass, no per-point dF/dP fields) equals the unfused reference path."""
import numpy as np
import pytest

from fftmre import Material
from fftmre.discretization import make_discretization
from fftmre.grid import Grid
from fftmre.materials.magnetic_model import MagneticModel
from fftmre.materials.model import MechanicsModel
from fftmre.preconditioner import MagneticPreconditioner, MechanicalPreconditioner
from fftmre.solver.increment import CellProblem

CASES = {
    "incompressible": [Material(mu=1.0), Material(mu=300.0)],
    "compressible": [Material(mu=1.0, kappa=3.0), Material(law="svk", mu=2.0, K=5.0)],
    "mixed_laws": [Material(mu=1.0), Material(mu=2.0, kappa=40.0)],
    "viscous": [Material(mu=1.0, mu_v=1.5, tau_v=0.2), Material(mu=50.0)],
}


def _problem(disc, mats, mixed, shape, magnetic=False, viscous_update="backward_euler"):
    rng = np.random.default_rng(11)
    phase = (rng.random(shape) < 0.3).astype(np.int8)
    g = Grid(shape, planner="estimate")
    d = make_discretization(disc, g)
    model = MechanicsModel(mats, phase, d.nq, d.weights, 1.0, penalty=7.0, viscous_update=viscous_update)
    inc = model.inc_vox.size > 0
    pre = MechanicalPreconditioner(d, 1.0, model.ref_modulus, lam0=-2 / 3 if inc else 0.5, gamma0=7.0 if inc else 0)
    mag = mpre = None
    if magnetic:
        mag = MagneticModel(model.phases, g.n_voxels * d.nq, 1.0)
        mpre = MagneticPreconditioner(d, 1.0)
    pb = CellProblem(d, model, pre, mixed=mixed, magnetic=mag, magnetic_precond=mpre)
    pb.set_control(np.array([[1, 1, 0], [0, 1, 0], [0, 0, 1]], bool), np.zeros((3, 3)))
    if model.has_state:
        model.begin_increment(0.05)
    pb.u[...] = 0.02 * rng.standard_normal(pb.u.shape)
    pb.p[pb.inc] = 0.3 * rng.standard_normal(pb.inc.size)
    pb.Fbar = np.eye(3) + 0.1 * rng.standard_normal((3, 3))
    pb.evaluate(pb.u, pb.p, pb.Fbar)
    return pb


def _compare(pb, geometry=False):
    pb.model.multiplier_geometry = geometry
    x = np.random.default_rng(5).standard_normal(pb.size)
    jump = 0.01 * np.random.default_rng(6).standard_normal((3, 3))
    pb.fused = False
    y0 = pb.apply(x, dFbar_given=jump)
    pb.fused = True
    y1 = pb.apply(x, dFbar_given=jump)
    out = np.full(pb.size, np.nan)
    y2 = pb.apply(x, dFbar_given=jump, out=out)
    assert y2 is out and np.array_equal(y1, y2)
    scale = np.abs(y0).max()
    for k, s in enumerate(pb.slices[:3]):
        err = np.abs(y1[s] - y0[s]).max(initial=0.0)
        assert err <= 1e-12 * scale, f"block {k}: {err / scale:.2e}"


@pytest.mark.parametrize("disc", ["fe", "fourier"])
@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("mixed", [True, False])
@pytest.mark.parametrize("shape", [(6, 4, 8), (5, 7, 3)])  # even and odd axes (the parity sweeps)
def test_fused_operator_equals_reference(disc, case, mixed, shape):
    pb = _problem(disc, CASES[case], mixed, shape)
    assert pb.fused
    _compare(pb)
    if pb.has_constraint:
        _compare(pb, geometry=True)


@pytest.mark.parametrize("disc", ["fe", "fourier"])
def test_fused_operator_exponential_viscous_update(disc):
    pb = _problem(disc, CASES["viscous"], True, (4, 6, 5), viscous_update="exponential")
    _compare(pb)


@pytest.mark.parametrize("disc", ["fe", "fourier"])
def test_fused_operator_exact_nonsymmetric_viscous_tangent(disc):
    """Backward Euler with the exact (nonsymmetric, full) tangent as well as its packed symmetric part."""
    pb = _problem(disc, CASES["viscous"], True, (4, 6, 5))
    assert pb.model.voxel_laws(pb.Jbar, pb.p)[7].shape[1] == 45  # packed symmetric part
    pb.model.symmetric_tangent = False
    pb.evaluate(pb.u, pb.p, pb.Fbar)
    A = pb.model.voxel_laws(pb.Jbar, pb.p)[7]
    assert A.shape[1] == 81 and not np.allclose(A.reshape(-1, 9, 9), A.reshape(-1, 9, 9).transpose(0, 2, 1))
    _compare(pb)


def test_packed_viscous_tangent_is_the_symmetric_part():
    """The packed backward-Euler tangent acts as (A + A^T)/2 of the exact one."""
    pb = _problem("fourier", CASES["viscous"], True, (4, 4, 4))
    model = pb.model
    model.viscous_tangent_dtype = np.float64  # the symmetrisation itself, free of float32's rounding
    pb.evaluate(pb.u, pb.p, pb.Fbar)
    x = np.random.default_rng(3).standard_normal(pb.size)
    y_sym = pb.apply(x)
    model.symmetric_tangent = False
    pb.evaluate(pb.u, pb.p, pb.Fbar)
    A = model.voxel_laws(pb.Jbar, pb.p)[7].reshape(-1, 9, 9).copy()
    model._A_v[...] = (0.5 * (A + A.transpose(0, 2, 1))).reshape(-1, 81)
    y_ref = pb.apply(x)
    assert np.abs(y_sym - y_ref).max() <= 1e-12 * np.abs(y_ref).max()


@pytest.mark.parametrize("disc", ["fe", "fourier"])
def test_magnetic_problems_fuse_where_the_scheme_has_a_coupled_operator(disc):
    """A field couples dF to the induction: fe fuses the coupled operator (tests/test_fused_coupled.py),
    fourier keeps the per-point path."""
    pb = _problem(disc, [Material(mu=1.0), Material(mu=30.0, chi=2.0, mu0_ms=1.0)], True, (4, 4, 4),
                  magnetic=True)
    assert pb.fused == (disc == "fe")
    x = np.random.default_rng(1).standard_normal(pb.size)
    y0 = pb.apply(x)
    out = np.empty(pb.size)
    y1 = pb.apply(x, out=out)
    assert y1 is out and np.array_equal(y0, y1)


@pytest.mark.parametrize("disc", ["fe", "fourier"])
def test_preconditioner_into_out(disc):
    pb = _problem(disc, CASES["incompressible"], True, (4, 6, 8))
    r = np.random.default_rng(2).standard_normal(pb.size)
    z0 = pb.apply_preconditioner(r)
    buf = np.empty(pb.size + 1)[1:]  # misaligned for the FFT plans: the copy path
    assert np.array_equal(pb.apply_preconditioner(r, out=buf), z0)


def test_matrix_free_magnetic_tangent_equals_stored_hessian():
    """MagneticModel.tangent_apply (matrix-free) equals the stored Hessian of magnetic_tangents."""
    from fftmre.materials.magnetic_model import coupled_tangent_apply
    rng = np.random.default_rng(0)
    F = np.eye(3) + 0.3 * rng.standard_normal((400, 3, 3))
    F = np.ascontiguousarray(F[np.linalg.det(F) > 0.3])
    M = F.shape[0]
    H = rng.standard_normal((M, 3))
    half = np.arange(M // 2, dtype=np.int64)
    phases = [(0, Material(mu=1.0), None, half),
              (1, Material(mu=30.0, chi=29.0, mu0_ms=2.5), None, np.arange(M // 2, M, dtype=np.int64))]
    mag = MagneticModel(phases, M, 1e3)
    mag.evaluate(F, H, np.zeros((M, 3, 3)))
    dF = rng.standard_normal((M, 3, 3))
    dH = rng.standard_normal((M, 3))
    dP0 = rng.standard_normal((M, 3, 3))
    dP1 = dP0.copy()
    dB0, dB1 = np.empty((M, 3)), np.empty((M, 3))
    coupled_tangent_apply(*mag.stored_tangents(), dF, dH, dP0, dB0)
    mag.tangent_apply(dF, dH, dP1, dB1)
    assert np.abs(dP1 - dP0).max() <= 1e-12 * np.abs(dP0).max()
    assert np.abs(dB1 - dB0).max() <= 1e-12 * np.abs(dB0).max()


@pytest.mark.parametrize("shape", [(6, 4, 8), (5, 7, 3), (4, 4, 19)])  # rows of one tile and of several
def test_fused_walk_over_a_voxel_subset_partitions_the_operator(shape):
    """The fused walk restricted to a voxel set (its ``tiles``) adds that set's voxels only: the
    walks over a random set and over its complement sum to the whole walk (nodal forces, cell mean
    of dP), and each leaves dc at 0 outside its set."""
    pb = _problem("fe", CASES["viscous"], True, shape)
    d = pb.disc
    rng = np.random.default_rng(2)
    active = rng.random(shape) < 0.6
    du = rng.standard_normal((3, *shape))
    dp = rng.standard_normal(pb.nv)
    dFbar = 0.1 * rng.standard_normal((3, 3))
    laws = pb.model.voxel_laws(pb.Jbar, pb.p)
    outs = []
    for tiles in (None, d.fused_tiles(active), d.fused_tiles(~active)):
        out, dc = np.full((3, *shape), np.nan), np.full(pb.nv, np.nan)
        dPbar = d.fused_apply(pb._u_lin, pb._Fbar_lin, pb._nhc, du, dFbar, laws, dp, out, dc, tiles=tiles)
        outs.append((out, dc, dPbar))
    (y, dc, dP), (ya, dca, dPa), (yb, dcb, dPb) = outs
    scale = np.abs(y).max()
    assert np.abs(ya + yb - y).max() < 1e-13 * scale
    assert np.abs(dPa + dPb - dP).max() < 1e-13 * np.abs(dP).max()
    assert np.array_equal(dca[~active.ravel()], np.zeros((~active).sum()))
    assert np.array_equal(dcb[active.ravel()], np.zeros(active.sum()))
    assert np.abs(dca + dcb - dc).max() < 1e-13 * np.abs(dc).max()
    assert not np.isnan(ya).any() and not np.isnan(yb).any()


def test_written_out_row_kernels_repeat_the_per_point_products_to_the_bit():
    """The tile kernels (written out per row) against the per-point loops: the same sums in the same order."""
    import numba

    from fftmre.materials import neohooke as nh

    T, block = nh.TILE, nh.TILE_ROWS * nh.TILE

    @numba.njit
    def tile_apply(A, dF, sym, stored):
        # point p sits at tile position k = p of block 0; its dF in rows 9-17, dP accumulates in rows 18-26
        out = np.zeros_like(dF)
        ws = np.zeros(block)
        for p in range(dF.shape[0]):
            for b in range(9):
                ws[(9 + b) * T + p] = dF[p, b // 3, b % 3]
            if stored:
                nh.tile_stored_add(A, p, ws, 0, p)
            else:
                nh.tile_flat_add(A, p, ws, 0, p, sym)
            for a in range(9):
                out[p, a // 3, a % 3] = ws[(18 + a) * T + p]
        return out

    rng = np.random.default_rng(5)
    n = T
    dF = rng.standard_normal((n, 3, 3))
    idx = np.arange(n)
    for sym, width in ((True, 45), (False, 81)):
        A = rng.standard_normal((n, width)).astype(np.float32)
        ref = np.zeros_like(dF)
        nh.flat_tangent_apply(A, idx, dF, ref, False, sym)
        assert np.array_equal(tile_apply(A, dF, sym, False), ref)
        full = np.zeros((n, 9, 9))
        for a in range(9):
            for b in range(9):
                full[:, a, b] = A[:, nh.SYM9[a, b]] if sym else A[:, 9 * a + b]
        expect = np.einsum("nab,nb->na", full, dF.reshape(n, 9)).reshape(n, 3, 3)
        assert np.allclose(tile_apply(A, dF, sym, False), expect, rtol=1e-13, atol=1e-13)
    A = rng.standard_normal((n, 3, 3, 3, 3))
    ref = np.zeros_like(dF)
    nh.stored_tangent_apply(A, idx, dF, ref, False)
    assert np.array_equal(tile_apply(A.reshape(n, 81), dF, False, True), ref)
