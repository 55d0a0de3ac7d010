"""Tests of the random sequential addition generator fftmre.microstructure.random_spheres."""

import math
import os
import sys
import warnings

import numpy as np
import pytest

from fftmre.microstructure import random_spheres, voxelize_spheres
from fftmre.microstructure.random import RSA_SATURATION_FRACTION, rsa_limit


def min_image_gap_ratio(centres, radii, L, min_gap):
    """Smallest (centre distance) / (required distance) over all pairs.

    Independent of the generator: plain numpy, all pairs, minimum-image
    convention in a cube of edge L; the required centre distance is
    (r_i + r_j) (1 + min_gap / 2), i.e. a surface gap of min_gap times the
    mean radius. A sphere's own images (distance L) are included.
    """
    d = centres[:, None, :] - centres[None, :, :]
    d -= L * np.round(d / L)
    dist = np.sqrt(np.einsum("ijk,ijk->ij", d, d))
    np.fill_diagonal(dist, L)
    need = (radii[:, None] + radii[None, :]) * (1.0 + 0.5 * min_gap)
    return float((dist / need).min())


def surface_tolerance(rve):
    # One voxel layer over all particle surfaces: |phi_vox - phi| <~ S h / V.
    return np.sum(4.0 * np.pi * rve.radii**2) * max(rve.voxel_size) / rve.volume


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_monodisperse_gap_and_fraction(seed):
    c, gap, L = 0.25, 0.1, 2.0
    rve = random_spheres(40, 20, c, min_gap=gap, seed=seed, size=L)
    assert rve.centres.shape == (20, 3)
    assert np.all(rve.centres >= 0) and np.all(rve.centres < L)
    assert np.allclose(rve.radii, (3 * c * L**3 / (4 * math.pi * 20)) ** (1 / 3))
    assert min_image_gap_ratio(rve.centres, rve.radii, L, gap) >= 1.0 - 1e-12
    assert rve.particle_volume_fraction == pytest.approx(c, rel=1e-12)
    assert abs(rve.volume_fraction - c) <= surface_tolerance(rve)
    assert rve.info["volume_fraction"] == rve.volume_fraction


def test_polydisperse_gap_order_and_fraction():
    c, gap, cv = 0.2, 0.3, 0.25
    rve = random_spheres(64, 30, c, min_gap=gap, seed=4, polydispersity=cv)
    r = rve.radii
    assert np.all(np.diff(r) <= 0)  # placed largest first
    assert r.max() > 1.2 * r.min()  # really polydisperse
    assert min_image_gap_ratio(rve.centres, r, 1.0, gap) >= 1.0 - 1e-12
    assert rve.particle_volume_fraction == pytest.approx(c, rel=1e-12)
    assert abs(rve.volume_fraction - c) <= surface_tolerance(rve)


def test_polydispersity_sets_coefficient_of_variation():
    rve = random_spheres(96, 300, 0.1, min_gap=0.0, seed=9, polydispersity=0.2)
    cv = rve.radii.std() / rve.radii.mean()
    # Sampling error of the CV for 300 draws is ~ 0.2 / sqrt(2 * 300) ~ 0.01.
    assert 0.16 < cv < 0.24


def test_gap_zero_spheres_may_touch_but_not_overlap():
    rve = random_spheres(32, 25, 0.3, min_gap=0.0, seed=6)
    assert min_image_gap_ratio(rve.centres, rve.radii, 1.0, 0.0) >= 1.0 - 1e-12


def test_phase_map_is_the_voxelised_packing():
    rve = random_spheres(24, 10, 0.2, seed=7)
    assert np.array_equal(rve.phase, voxelize_spheres(rve.shape, rve.size, rve.centres, rve.radii))
    assert rve.phase.dtype == np.int8


def test_same_seed_same_packing_different_seed_different():
    a = random_spheres(32, 15, 0.2, seed=123)
    b = random_spheres(32, 15, 0.2, seed=123)
    d = random_spheres(32, 15, 0.2, seed=124)
    assert np.array_equal(a.centres, b.centres)
    assert np.array_equal(a.phase, b.phase)
    assert not np.allclose(a.centres, d.centres)
    assert not np.array_equal(a.phase, d.phase)
    p1 = random_spheres(48, 15, 0.2, seed=5, polydispersity=0.3)
    p2 = random_spheres(48, 15, 0.2, seed=5, polydispersity=0.3)
    assert np.array_equal(p1.radii, p2.radii) and np.array_equal(p1.centres, p2.centres)


def test_high_fraction_with_gap_is_reachable():
    # Close to the RSA limit (0.3318 for gap 0.1); deterministic for the seed.
    rve = random_spheres(48, 20, 0.30, min_gap=0.1, seed=0)
    assert min_image_gap_ratio(rve.centres, rve.radii, 1.0, 0.1) >= 1.0 - 1e-12


def test_rsa_limit_values():
    assert rsa_limit(0.0) == pytest.approx(RSA_SATURATION_FRACTION)
    assert rsa_limit(0.1) == pytest.approx(0.38413 / 1.05**3)
    assert rsa_limit(0.5) < rsa_limit(0.1)


def test_error_fraction_above_rsa_limit():
    lim = rsa_limit(0.1)
    with pytest.raises(ValueError, match=f"limit {lim:.4f}"):
        random_spheres(32, 20, lim + 1e-3, min_gap=0.1, seed=0)
    with pytest.raises(ValueError, match="random sequential addition"):
        random_spheres(32, 20, 0.3, min_gap=0.5, seed=0)  # limit 0.197


def test_error_grid_too_coarse():
    with pytest.raises(ValueError, match=r"grid too coarse.*need >= 2; use n >= \d+"):
        random_spheres(16, 500, 0.1, seed=0)


def test_error_running_out_of_attempts_is_clear():
    with pytest.raises(RuntimeError, match=r"could not place particle \d+ of 30 after 3 attempts \(reached volume fraction"):
        random_spheres(32, 30, 0.3, seed=0, max_attempts=3)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(particles=0), "particles"),
        (dict(particles=2.5), "particles"),
        (dict(volume_fraction=0.0), r"\(0, 1\)"),
        (dict(volume_fraction=1.5), r"\(0, 1\)"),
        (dict(min_gap=-0.1), "min_gap"),
        (dict(polydispersity=-1.0), "polydispersity"),
        (dict(max_attempts=0), "max_attempts"),
        (dict(size=(1.0, 2.0, 1.0)), "size"),
        (dict(n=(16, 16)), "grid size"),
    ],
)
def test_argument_errors(kwargs, match):
    args = dict(n=32, particles=10, volume_fraction=0.1, seed=0)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        random_spheres(**args)


def test_no_warning_for_adequate_grid():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # fraction resolved, and the minimum gap 0.25 r = 2 voxels (0.1 r would be 0.8: a gap warning)
        random_spheres(48, 10, 0.2, min_gap=0.25, seed=2)


def test_gap_under_one_voxel_is_reported_with_the_grid_that_resolves_it():
    from fftmre.microstructure import UnresolvedGapWarning
    from bench.cases import min_surface_gap
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        coarse = random_spheres(12, 5, 0.2, min_gap=0.1, seed=1)
    gap_warnings = [x for x in w if issubclass(x.category, UnresolvedGapWarning)]
    assert len(gap_warnings) == 1
    msg = str(gap_warnings[0].message)
    assert "less than one voxel apart" in msg and "n >= " in msg
    # the recorded gap is the closest pair's, in voxel edges
    assert coarse.info["min_gap_voxels"] == pytest.approx(min_surface_gap(coarse), rel=1e-12)
    assert coarse.info["min_gap_voxels"] < 1.0 and coarse.info["pairs_under_one_voxel"] >= 1
    need = int(msg.split("n >= ")[1].split()[0])
    # the placement does not depend on the grid: on the suggested grid the same draw is resolved
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        fine = random_spheres(need, 5, 0.2, min_gap=0.1, seed=1)
    assert not [x for x in w if issubclass(x.category, UnresolvedGapWarning)]
    assert fine.info["min_gap_voxels"] == pytest.approx(coarse.info["min_gap_voxels"] * need / 12, rel=1e-9)
    assert fine.info["min_gap_voxels"] >= 1.0


@pytest.mark.parametrize("g1, g2", [(1, 2), (2, 2), (1, 1), (2, 3)])
def test_locked_voxels_counts_matrix_voxels_with_every_node_on_particles(g1, g2):
    from bench.cases import locked_voxels
    from fftmre.microstructure import RVE
    n = 8
    phase = np.ones((n, n, n), dtype=np.int8)  # stiff everywhere but two matrix layers normal to x3
    phase[:, :, 0:g1] = 0
    phase[:, :, 4:4 + g2] = 0
    # a one-voxel layer has every node on the particles around it; a thicker one has nodes of its own
    assert locked_voxels(RVE(phase=phase)) == n * n * ((g1 == 1) + (g2 == 1))


def test_rigid_node_count_around_one_particle_voxel():
    """Around a single particle voxel: face neighbours share 4 of their corner nodes with it, edge
    neighbours 2, corner neighbours 1, every other matrix voxel none; the particle voxel is -1."""
    from bench.cases import rigid_node_count
    from fftmre.microstructure import RVE
    phase = np.zeros((6, 6, 6), dtype=np.int8)
    phase[2, 3, 4] = 1
    c = rigid_node_count(RVE(phase=phase))
    assert c[2, 3, 4] == -1
    assert sorted(np.bincount(c[c >= 0].ravel()).tolist()) == sorted([6 ** 3 - 27, 8, 12, 0, 6])
    assert c[1, 3, 4] == 4 and c[1, 2, 4] == 2 and c[1, 2, 3] == 1 and c[5, 0, 1] == 0


def test_dense_preconditioned_spectrum_matches_the_eigenvalues_of_MA():
    """bench.studies.spectrum's diagonal scaling and M^1/2 factor give the eigenvalues of M A (A symmetric
    indefinite, M SPD with entries over many decades, as the solver's preconditioner has)."""
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from bench.studies.spectrum import preconditioned_spectrum
    rng = np.random.default_rng(4)
    n = 40
    B = rng.standard_normal((n, n))
    A = B + B.T
    Q = np.linalg.qr(rng.standard_normal((n, n)))[0]
    d = 10.0 ** rng.uniform(-6, 6, n)
    G = Q @ np.diag(np.sqrt(rng.uniform(0.5, 2.0, n))) @ Q.T
    M = np.diag(np.sqrt(d)) @ G @ G.T @ np.diag(np.sqrt(d))
    theta, X = preconditioned_spectrum(A, M)
    ref = np.sort(np.linalg.eigvals(M @ A).real)
    assert np.allclose(np.sort(theta), ref, rtol=1e-7, atol=1e-9 * np.abs(ref).max())
    # the returned vectors are eigenvectors of M A after the same scaling: M A (D^-1 x) = theta D^-1 x
    Dinv = np.sqrt(np.diag(M))
    for i in (0, n // 2, n - 1):
        v = X[:, i] * Dinv
        assert np.allclose(M @ A @ v, theta[i] * v, atol=1e-6 * np.abs(theta).max() * np.linalg.norm(v))


def test_resolved_random_hard_case_has_no_locked_voxel():
    """The resolved random RVE of the hard-case suite: every gap >= 2 voxels and no matrix voxel
    with all 8 nodes on particles, at 20 % (voxelised) particles; it has no CI size."""
    from bench import cases
    rve, mats, steps, opts = cases.case("contrast8e7_random_resolved", "quick")
    assert rve.shape == (20, 20, 20)
    assert rve.info["min_gap_voxels"] >= 2.0
    assert cases.locked_voxels(rve) == 0
    assert abs(rve.volume_fraction - 0.2) < 0.01
    assert mats[1].mu / mats[0].mu == pytest.approx(cases.PAPER_CONTRAST)
    assert "contrast8e7_random_resolved" not in cases.names("ci")
    with pytest.raises(ValueError, match="no CI size"):
        cases.case("contrast8e7_random_resolved", "ci")
