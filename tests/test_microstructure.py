"""Tests of fftmre.microstructure: RVE container, voxelisation, lattices, chains."""

import itertools
import math
import warnings

import numpy as np
import pytest

from fftmre.microstructure import (
    RVE,
    VoxelFractionWarning,
    bcc_offset,
    laminate,
    lattice,
    particle_chain,
    rotation90_matrix,
    single_sphere,
    sphere_volume_fractions,
    voxelize_spheres,
)

# ---------------------------------------------------------------------------
# independent reference implementations (plain numpy, minimum image)
# ---------------------------------------------------------------------------


def brute_voxelize(shape, size, centres, radii):
    """Centre-sampled phase map by testing every voxel against every sphere."""
    shape = np.asarray(shape)
    size = np.asarray(size, dtype=float)
    h = size / shape
    grids = np.meshgrid(*[(np.arange(m) + 0.5) * hh for m, hh in zip(shape, h)], indexing="ij")
    x = np.stack(grids, axis=-1).reshape(-1, 1, 3)
    d = x - np.asarray(centres)[None, :, :]
    d -= size * np.round(d / size)
    inside = np.einsum("vsk,vsk->vs", d, d) <= np.asarray(radii)[None, :] ** 2
    return inside.any(axis=1).reshape(tuple(shape)).astype(np.int8)


def brute_fractions(shape, size, centres, radii, s):
    """Sub-sampled voxel fractions by brute force over all sub-samples."""
    shape = np.asarray(shape)
    size = np.asarray(size, dtype=float)
    fine = brute_voxelize(shape * s, size, centres, radii).astype(float)
    n0, n1, n2 = shape
    return fine.reshape(n0, s, n1, s, n2, s).mean(axis=(1, 3, 5))


def surface_tolerance(rve):
    """One voxel layer over the particle surface, relative to the cell volume.

    Voxels whose centre-test classification differs from the continuum lie
    in a shell of thickness ~h around the particle surface, so the
    voxelised fraction is within ~ S h / V of the continuum fraction.
    """
    h = max(rve.voxel_size)
    area = np.sum(4.0 * np.pi * rve.radii**2)
    return area * h / rve.volume


def min_image_pair_distances(centres, L):
    d = centres[:, None, :] - centres[None, :, :]
    d -= L * np.round(d / L)
    dist = np.sqrt(np.einsum("ijk,ijk->ij", d, d))
    np.fill_diagonal(dist, np.inf)
    return dist


# ---------------------------------------------------------------------------
# RVE container
# ---------------------------------------------------------------------------


def test_rve_properties():
    phase = np.zeros((4, 5, 6), dtype=np.int8)
    phase[0] = 1
    phase[1, 0, 0] = 3
    rve = RVE(phase=phase, size=(2.0, 1.0, 3.0))
    assert rve.shape == (4, 5, 6)
    assert rve.n_voxels == 120
    assert rve.voxel_size == pytest.approx((0.5, 0.2, 0.5))
    assert rve.volume_fraction == pytest.approx(31 / 120)
    fr = rve.phase_fractions
    assert set(fr) == {0, 1, 3}
    assert fr[3] == pytest.approx(1 / 120)
    assert sum(fr.values()) == pytest.approx(1.0)
    assert rve.centres.shape == (0, 3) and rve.radii.shape == (0,)
    assert rve.phase.dtype == np.int8


def test_from_phase_map_valid_and_copies():
    a = np.zeros((3, 3, 3), dtype=np.int64)
    a[1, 1, 1] = 2
    rve = RVE.from_phase_map(a)
    assert rve.size == (1.0, 1.0, 1.0)
    assert rve.phase.dtype == np.int8
    a[0, 0, 0] = 1
    assert rve.phase[0, 0, 0] == 0
    assert RVE.from_phase_map(a > 0, size=2.0).size == (2.0, 2.0, 2.0)


@pytest.mark.parametrize(
    "array, match",
    [
        (np.zeros((3, 3)), "3-D"),
        (np.zeros((3, 0, 3), dtype=int), "non-empty"),
        (np.zeros((3, 3, 3)), "integer dtype"),
        (-np.ones((2, 2, 2), dtype=int), ">= 0"),
        (np.full((2, 2, 2), 200, dtype=np.int32), "<= 127"),
    ],
)
def test_from_phase_map_errors(array, match):
    with pytest.raises(ValueError, match=match):
        RVE.from_phase_map(array)


def test_rve_rejects_bad_size_and_particles():
    ph = np.zeros((2, 2, 2), dtype=np.int8)
    with pytest.raises(ValueError, match="size"):
        RVE.from_phase_map(ph, size=(1.0, -1.0, 1.0))
    with pytest.raises(ValueError, match="one entry per centre"):
        RVE(phase=ph, centres=np.zeros((2, 3)), radii=np.ones(3))


# ---------------------------------------------------------------------------
# rotations
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_rotation_matrix_properties(axis):
    R = rotation90_matrix(axis, 1)
    assert np.allclose(R @ R.T, np.eye(3))
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(R @ np.eye(3)[axis], np.eye(3)[axis])
    # Right-handed: e_{a+1} -> e_{a+2}.
    assert np.allclose(R @ np.eye(3)[(axis + 1) % 3], np.eye(3)[(axis + 2) % 3])
    for k in range(-3, 6):
        assert np.allclose(rotation90_matrix(axis, k), np.linalg.matrix_power(R, k % 4))
    assert np.allclose(rotation90_matrix(axis, 4), np.eye(3))


def _random_sphere_rve(shape, size, k, seed):
    rng = np.random.default_rng(seed)
    centres = rng.random((k, 3)) * np.asarray(size)
    radii = rng.uniform(0.1, 0.3, k)
    phase = voxelize_spheres(shape, size, centres, radii)
    return RVE(phase=phase, size=size, centres=centres, radii=radii)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("k", [-1, 1, 2, 3])
def test_rotated90_phase_map_agrees_with_rotated_centres(axis, k):
    shape, size = (10, 12, 14), (1.0, 1.2, 1.4)
    rve = _random_sphere_rve(shape, size, 6, seed=11)
    rot = rve.rotated90(axis, k)
    R = rotation90_matrix(axis, k)
    assert rot.size == pytest.approx(tuple(np.abs(R) @ np.asarray(size)))
    assert rot.shape == tuple(int(v) for v in np.abs(R) @ np.asarray(shape))
    assert np.all(rot.centres >= 0) and np.all(rot.centres < np.asarray(rot.size))
    revox = voxelize_spheres(rot.shape, rot.size, rot.centres, rot.radii)
    assert np.array_equal(revox, rot.phase)
    assert rot.volume_fraction == pytest.approx(rve.volume_fraction)


def test_rotated90_marker_voxel_follows_matrix():
    shape, size = (6, 8, 10), (0.6, 0.8, 1.0)
    phase = np.zeros(shape, dtype=np.int8)
    idx = (1, 2, 3)
    phase[idx] = 1
    rve = RVE(phase=phase, size=size)
    x = (np.asarray(idx) + 0.5) * np.asarray(rve.voxel_size)
    for axis, k in itertools.product(range(3), range(4)):
        rot = rve.rotated90(axis, k)
        new_idx = np.argwhere(rot.phase == 1)[0]
        y = (new_idx + 0.5) * np.asarray(rot.voxel_size)
        expected = np.mod(rotation90_matrix(axis, k) @ x, np.asarray(rot.size))
        assert np.allclose(y, expected)


def test_rotated90_four_times_is_identity():
    rve = _random_sphere_rve((8, 9, 10), (1.0, 1.1, 1.2), 4, seed=3)
    for axis in range(3):
        r = rve
        for _ in range(4):
            r = r.rotated90(axis)
        assert np.array_equal(r.phase, rve.phase)
        assert np.allclose(r.centres, rve.centres)
        assert r.size == pytest.approx(rve.size)


# ---------------------------------------------------------------------------
# voxelisation
# ---------------------------------------------------------------------------


def test_voxelize_matches_brute_force_with_wrapping():
    shape, size = (12, 14, 16), (1.0, 1.1, 1.3)
    rng = np.random.default_rng(5)
    centres = rng.uniform(-0.5, 1.5, (7, 3))  # also outside the cell
    radii = rng.uniform(0.05, 0.35, 7)
    centres = np.vstack([centres, [[0.01, 0.02, 1.29]], [[0.5, 0.5, 0.5]]])  # corner-crossing
    radii = np.concatenate([radii, [0.2, 0.7]])  # last one larger than half the cell
    got = voxelize_spheres(shape, size, centres, radii)
    assert got.dtype == np.int8
    assert np.array_equal(got, brute_voxelize(shape, size, centres, radii))


def test_voxelize_boundary_sphere_wraps():
    # A sphere centred on a cell corner must appear in all 8 corners.
    ph = voxelize_spheres(16, 1.0, [[0.0, 0.0, 0.0]], [0.2])
    for corner in itertools.product((0, -1), repeat=3):
        assert ph[corner] == 1
    assert ph[8, 8, 8] == 0
    assert np.array_equal(ph, ph[::-1, ::-1, ::-1])


def test_sphere_volume_fractions_match_brute_force():
    shape, size = (8, 9, 10), (1.0, 1.0, 1.2)
    rng = np.random.default_rng(8)
    centres = rng.random((5, 3)) * np.asarray(size)
    radii = rng.uniform(0.1, 0.3, 5)
    frac = sphere_volume_fractions(shape, size, centres, radii, subvoxel=3)
    assert frac.dtype == np.float64 and frac.shape == shape
    assert frac.min() >= 0.0 and frac.max() <= 1.0
    assert np.allclose(frac, brute_fractions(shape, size, centres, radii, 3))


def test_sphere_volume_fractions_union_and_accuracy():
    c, r = [[0.31, 0.52, 0.47]], [0.3]
    one = sphere_volume_fractions(20, 1.0, c, r, subvoxel=4)
    two = sphere_volume_fractions(20, 1.0, c * 2, r * 2, subvoxel=4)
    assert np.array_equal(one, two)  # union, not sum
    exact = 4 / 3 * math.pi * 0.3**3
    centre_err = abs(voxelize_spheres(20, 1.0, c, r).mean() - exact)
    sub_err = abs(one.mean() - exact)
    assert sub_err < 2e-3 * exact
    assert sub_err < centre_err


def test_voxelize_subvoxel_returns_fractions():
    out = voxelize_spheres(16, 1.0, [[0.5, 0.5, 0.5]], [0.3], subvoxel=3)
    assert isinstance(out, tuple) and len(out) == 2
    phase, frac = out
    assert np.array_equal(phase, (frac >= 0.5).astype(np.int8))
    with pytest.raises(ValueError, match="subvoxel"):
        voxelize_spheres(16, 1.0, [[0.5, 0.5, 0.5]], [0.3], subvoxel=0)


def test_voxelize_empty_and_bad_input():
    assert not voxelize_spheres(4, 1.0, np.zeros((0, 3)), np.zeros(0)).any()
    with pytest.raises(ValueError, match="centres"):
        voxelize_spheres(4, 1.0, np.zeros((2, 2)), [0.1, 0.1])
    with pytest.raises(ValueError, match="radii"):
        voxelize_spheres(4, 1.0, np.zeros((2, 3)), [0.1, -0.1])


# ---------------------------------------------------------------------------
# lattices
# ---------------------------------------------------------------------------

SITES = {"sc": 1, "bcc": 2, "fcc": 4}


@pytest.mark.parametrize("kind", ["sc", "bcc", "fcc"])
@pytest.mark.parametrize("n", [24, 40])
def test_lattice_fraction_within_one_voxel_layer(kind, n):
    c = 0.25
    rve = lattice(kind, c, n)
    assert len(rve.radii) == SITES[kind]
    assert rve.particle_volume_fraction == pytest.approx(c, rel=1e-12)
    assert abs(rve.volume_fraction - c) <= surface_tolerance(rve)


@pytest.mark.parametrize("kind", ["sc", "bcc", "fcc"])
def test_lattice_fraction_converges(kind):
    c = 0.3
    errors = [abs(lattice(kind, c, n).volume_fraction - c) for n in (16, 32, 64, 128)]
    assert errors[-1] < 5e-4
    assert errors[-1] < errors[0]
    assert max(errors[2:]) < errors[0]


@pytest.mark.parametrize("kind", ["sc", "bcc", "fcc"])
def test_lattice_nearest_neighbours_do_not_touch(kind):
    c = 0.95 * {"sc": math.pi / 6, "bcc": math.pi * math.sqrt(3) / 8, "fcc": math.pi * math.sqrt(2) / 6}[kind]
    rve = lattice(kind, c, 32)
    r = rve.radii[0]
    if len(rve.radii) > 1:
        assert min_image_pair_distances(rve.centres, 1.0).min() > 2 * r
    assert 2 * r < 1.0  # own images


@pytest.mark.parametrize("kind", ["sc", "bcc", "fcc"])
@pytest.mark.parametrize("n", [20, 21])
def test_lattice_phase_map_has_cubic_symmetry(kind, n):
    ph = lattice(kind, 0.3, n).phase
    for axis in range(3):
        plane = [a for a in range(3) if a != axis]
        assert np.array_equal(np.rot90(ph, 1, axes=plane), ph)
        assert np.array_equal(np.flip(ph, axis), ph)


def test_sc_sphere_is_centred_and_single_sphere_equivalent():
    rve = lattice("SC", 0.2, 16)
    assert np.allclose(rve.centres, [[0.5, 0.5, 0.5]])
    assert not rve.phase[0].any() and not rve.phase[:, 0].any()  # no boundary straddle
    assert np.array_equal(single_sphere(0.2, 16).phase, rve.phase)


def test_lattice_sites_and_size():
    rve = lattice("Fcc", 0.3, 16, size=2e-6)
    assert rve.size == (2e-6, 2e-6, 2e-6)
    assert np.any(np.all(np.isclose(rve.centres, 1e-6), axis=1))
    assert rve.radii[0] == pytest.approx(2e-6 * (3 * 0.3 / (16 * math.pi)) ** (1 / 3))
    bcc = lattice("bcc", 0.3, 16)
    assert np.allclose(sorted(map(tuple, bcc.centres)), [(0, 0, 0), (0.5, 0.5, 0.5)])


@pytest.mark.parametrize(
    "kind, limit, text",
    [
        ("sc", math.pi / 6, "pi/6"),
        ("bcc", math.pi * math.sqrt(3) / 8, "pi\\*sqrt\\(3\\)/8"),
        ("fcc", math.pi * math.sqrt(2) / 6, "pi\\*sqrt\\(2\\)/6"),
    ],
)
def test_lattice_touching_limit_error(kind, limit, text):
    with pytest.raises(ValueError, match=f"touching limit.*{text}"):
        lattice(kind, limit, 32)
    with pytest.raises(ValueError, match="touching limit"):
        lattice(kind, limit + 1e-3, 32)
    lattice(kind, limit - 1e-3, 32)  # just below is fine


def test_lattice_errors():
    with pytest.raises(ValueError, match=r"\(0, 1\)"):
        lattice("sc", 0.0, 16)
    with pytest.raises(ValueError, match=r"\(0, 1\)"):
        lattice("sc", 1.2, 16)
    with pytest.raises(ValueError, match="'sc', 'bcc', 'fcc'"):
        lattice("hcp", 0.2, 16)
    with pytest.raises(ValueError, match=r"grid too coarse.*need >= 2; use n >= (\d+)") as exc:
        lattice("fcc", 0.01, 8)
    need = int(exc.value.args[0].rsplit(">= ", 1)[1])
    # The suggested grid is accepted (if only with a warning: 2 voxels per
    # diameter is a hard floor, not an accurate discretisation).
    with pytest.warns(VoxelFractionWarning):
        lattice("fcc", 0.01, need)


def test_lattice_warns_when_voxel_fraction_is_off():
    with pytest.warns(VoxelFractionWarning, match="voxelised volume fraction"):
        lattice("fcc", 0.01, 12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lattice("fcc", 0.3, 32)


def test_lattice_anisotropic_grid():
    rve = lattice("bcc", 0.3, (20, 24, 28))
    assert rve.shape == (20, 24, 28)
    assert abs(rve.volume_fraction - 0.3) <= surface_tolerance(rve)


# ---------------------------------------------------------------------------
# laminate
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("normal", [0, 1, 2])
def test_laminate_layers(normal):
    rve = laminate(0.3, (10, 12, 20) if normal == 2 else 20, normal=normal)
    assert rve.volume_fraction == pytest.approx(0.3)
    prof = rve.phase.mean(axis=tuple(a for a in range(3) if a != normal))
    assert set(np.unique(prof)) == {0.0, 1.0}  # uniform planes
    planes = np.flatnonzero(prof)
    assert np.all(np.diff(planes) == 1)  # one contiguous layer
    nn = rve.shape[normal]
    assert abs(planes[0] - (nn - 1 - planes[-1])) <= 1  # centred
    assert rve.centres.shape == (0, 3)


def test_laminate_reports_exact_voxel_fraction_and_errors():
    rve = laminate(0.33, 10)
    assert rve.volume_fraction == pytest.approx(0.3)
    assert rve.info["volume_fraction"] == pytest.approx(0.3)
    with pytest.raises(ValueError, match="rounds to 0"):
        laminate(0.04, 10)
    with pytest.raises(ValueError, match="all 10 planes"):
        laminate(0.96, 10)
    with pytest.raises(ValueError, match="axis"):
        laminate(0.3, 10, normal=3)
    with pytest.raises(ValueError, match=r"\(0, 1\)"):
        laminate(1.0, 10)
    with pytest.warns(VoxelFractionWarning):
        laminate(0.14, 4)


# ---------------------------------------------------------------------------
# chains and perturbed BCC
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("tilt", [0.0, 25.0])
def test_particle_chain_geometry(axis, tilt):
    k, c, gap = 3, 0.04, 0.2
    rve = particle_chain(32, k, volume_fraction=c, tilt_deg=tilt, axis=axis, gap=gap)
    r = rve.radii[0]
    assert len(rve.radii) == k
    assert rve.particle_volume_fraction == pytest.approx(c)
    # Unwrap around the cell centre (the chain is centred there).
    x = rve.centres - 0.5
    x -= np.round(x)
    assert np.allclose(x.mean(axis=0), 0.0)
    steps = np.diff(x, axis=0)
    assert np.allclose(np.linalg.norm(steps, axis=1), (2 + gap) * r)
    other = min(a for a in range(3) if a != axis)
    direction = np.zeros(3)
    direction[axis], direction[other] = math.cos(math.radians(tilt)), math.sin(math.radians(tilt))
    assert np.allclose(steps / np.linalg.norm(steps, axis=1)[:, None], direction)
    # Independent check: no sphere touches any periodic image of another.
    assert min_image_pair_distances(rve.centres, 1.0).min() > 2 * r
    assert abs(rve.volume_fraction - c) <= surface_tolerance(rve)


def test_particle_chain_errors():
    with pytest.raises(ValueError, match="does not fit"):
        particle_chain(32, 3, volume_fraction=0.3)
    with pytest.raises(ValueError, match="does not fit"):
        particle_chain(32, 1, volume_fraction=0.53)  # touches its own image
    with pytest.raises(ValueError, match="k"):
        particle_chain(32, 0, volume_fraction=0.1)
    with pytest.raises(ValueError, match="gap"):
        particle_chain(32, 2, volume_fraction=0.1, gap=0.0)
    with pytest.raises(ValueError, match="grid too coarse"):
        particle_chain(6, 3, volume_fraction=0.01)
    with pytest.raises(TypeError):
        particle_chain(32, 3, 0.1)  # volume_fraction is keyword-only


def test_particle_chain_tilt_can_make_fit():
    # Straight, the 3 spheres wrap onto their images; tilted 45 deg the chain
    # spans the longer diagonal path and fits.
    c = 0.07
    with pytest.raises(ValueError, match="does not fit"):
        particle_chain(32, 3, volume_fraction=c, gap=0.5)
    rve = particle_chain(32, 3, volume_fraction=c, gap=0.5, tilt_deg=45.0)
    assert min_image_pair_distances(rve.centres, 1.0).min() > 2 * rve.radii[0]


def test_bcc_offset():
    base = bcc_offset(0.3, 24)
    assert np.array_equal(base.phase, lattice("bcc", 0.3, 24).phase)
    rve = bcc_offset(0.3, 24, offset=(0.1, -0.05, 0.0))
    assert np.allclose(rve.centres[0], [0.6, 0.45, 0.5])
    assert rve.particle_volume_fraction == pytest.approx(0.3)
    assert min_image_pair_distances(rve.centres, 1.0).min() > 2 * rve.radii[0]
    assert abs(rve.volume_fraction - 0.3) <= surface_tolerance(rve)
    with pytest.raises(ValueError, match="overlap"):
        bcc_offset(0.3, 24, offset=(0.3, 0.3, 0.3))
    with pytest.raises(ValueError, match="offset"):
        bcc_offset(0.3, 24, offset=(0.1, 0.1))


# ---------------------------------------------------------------------------
# partial-volume voxelisation (interface voxels as extra mixed phases)
# ---------------------------------------------------------------------------


def test_partial_volume_weighted_volume_beats_voxel_count():
    # one random packing re-voxelised on a sweep of grids: a single grid can make the plain count
    # lucky, so compare the worst and the mean error over the sweep
    from fftmre.microstructure import random_spheres

    base = random_spheres(16, 6, 0.15, seed=3)
    exact = float(np.sum(4.0 / 3.0 * np.pi * base.radii**3))
    e_pv, e_plain = [], []
    for n in range(16, 34, 3):
        phase = voxelize_spheres(n, base.size, base.centres, base.radii)
        rve = RVE(phase=phase, size=base.size, centres=base.centres, radii=base.radii)
        pv = rve.with_partial_volume(bins=4, rule="geometric", subvoxel=4)
        e_pv.append(abs(pv.particle_volume - exact) / exact)
        e_plain.append(abs(rve.volume_fraction * rve.volume - exact) / exact)
        # "mean" bins reproduce the sub-sampled volume to round-off
        assert pv.particle_volume == pytest.approx(float(pv.fractions.sum()) * np.prod(rve.voxel_size),
                                                   rel=1e-12)
    assert max(e_pv) < max(e_plain)
    assert np.mean(e_pv) < 0.5 * np.mean(e_plain)
    assert max(e_pv) < 0.01


def test_partial_volume_lattice_volume_and_phase_ids():
    rve = lattice("sc", 0.2, 12)
    for fraction in ("mean", "midpoint"):
        pv = rve.with_partial_volume(bins=5, rule="reuss", fraction=fraction)
        assert pv.n_phases == 7
        assert set(np.unique(pv.rve.phase)) <= set(range(7))
        assert abs(pv.volume_fraction - 0.2) < abs(rve.volume_fraction - 0.2)
        # pure phases untouched: ids 0/1 exactly where the fractions are 0/1
        assert np.array_equal(pv.rve.phase == 0, pv.fractions == 0.0)
        assert np.array_equal(pv.rve.phase == 1, pv.fractions == 1.0)
        assert pv.rve.centres.shape == rve.centres.shape


@pytest.mark.parametrize("bins", [1, 3, 8])
def test_partial_volume_bins_cover_unit_interval(bins):
    rve = lattice("bcc", 0.3, 10)
    pv = rve.with_partial_volume(bins=bins, fraction="mean")
    assert pv.bin_edges[0] == 0.0 and pv.bin_edges[-1] == 1.0
    assert np.all(np.diff(pv.bin_edges) > 0) and len(pv.bin_edges) == bins + 1
    # every voxel is in exactly one id, and its fraction lies in the interval of that id
    assert pv.counts.sum() == rve.n_voxels
    f, ph = pv.fractions, pv.rve.phase
    for k in range(bins):
        sel = ph == 2 + k
        lo, hi = pv.bin_edges[k], pv.bin_edges[k + 1]
        assert np.all((f[sel] > 0) & (f[sel] < 1) & (f[sel] >= lo) & ((f[sel] < hi) | (k == bins - 1)))
        if sel.any():
            assert lo <= pv.phase_fraction[2 + k] <= hi
    assert np.all(pv.phase_fraction[2:] > 0) and np.all(pv.phase_fraction[2:] < 1)


def test_partial_volume_materials_follow_the_rule():
    from fftmre import Material

    pv = lattice("sc", 0.2, 10).with_partial_volume(bins=3, rule="voigt", fraction="midpoint")
    m, p = Material(mu=1.0, mu_v=2.0, tau_v=4.0), Material(mu=1e3, chi=30.0, mu0_ms=2.5)
    mats = pv.materials(m, p)
    assert len(mats) == 5 and mats[0] is m and mats[1] is p
    f = np.array([1, 3, 5]) / 6.0
    assert [x.mu for x in mats[2:]] == pytest.approx((1 - f) * 1.0 + f * 1e3)
    assert [x.chi for x in mats[2:]] == pytest.approx(f * 30.0)
    assert [x.mu0_ms for x in mats[2:]] == pytest.approx(f * 2.5)
    # viscous branch in parallel: same relaxation time tau_v / mu_v as the matrix
    assert [x.tau_v / x.mu_v for x in mats[2:]] == pytest.approx([2.0] * 3)
    assert all(x.incompressible for x in mats)
    for rule, ref in (("reuss", 1.0 / ((1 - f) + f / 1e3)), ("geometric", 1e3 ** f)):
        pr = lattice("sc", 0.2, 10).with_partial_volume(bins=3, rule=rule, fraction="midpoint")
        assert [x.mu for x in pr.materials(m, p)[2:]] == pytest.approx(ref)
    with pytest.raises(ValueError, match="rule"):
        lattice("sc", 0.2, 10).with_partial_volume(rule="harmonic")
    with pytest.raises(ValueError, match="bins"):
        lattice("sc", 0.2, 10).with_partial_volume(bins=0)
    with pytest.raises(ValueError, match="spheres"):
        laminate(0.25, 8).with_partial_volume()
    with pytest.raises(ValueError, match="incompressible"):
        pv.materials(m, p.with_(kappa=1e4))


def test_partial_volume_solves_and_lies_between_reuss_and_voigt():
    import fftmre
    from fftmre import Material, Step

    with pytest.warns(VoxelFractionWarning):  # 8^3 misses 20 %: the coarse case partial volume is for
        rve = lattice("sc", 0.2, 8)
    m, p = Material(mu=1.0), Material(mu=100.0, chi=30.0, mu0_ms=2.5)
    free_p = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]
    steps = [Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.99]], P=free_p, duration=1.0, increments=1)]
    mu = {}
    for rule in ("reuss", "geometric", "voigt"):
        pv = rve.with_partial_volume(bins=4, rule=rule)
        res = fftmre.solve(pv.rve, pv.materials(m, p), steps, discretization="fourier", tol=1e-6, threads=1)
        lam = res.F[-1, 2, 2]
        mu[rule] = res.P[-1, 2, 2] / (lam - lam**-2)
        mag = fftmre.solve_magnetic(pv.rve, pv.materials(m, p), H=[0, 0, 1e3], linear=True,
                                    discretization="fourier", threads=1)
        assert mag.converged and 1.0 < mag.B[2] / (fftmre.MU0 * 1e3) < 31.0
    # the interface moduli are ordered reuss <= geometric <= voigt, so are the composites
    assert 1.0 < mu["reuss"] < mu["geometric"] < mu["voigt"] < 100.0
