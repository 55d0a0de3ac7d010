"""The paper's kind of random RVE with gaps under a voxel, at the real contrast, with default options.

Twenty spheres, c = 0.2, drawn with a minimum surface gap of 0.186 r: on 16^3 (r = 2.15 voxels) the
closest pair of this draw is 0.43 voxel apart, so the voxelised spheres touch along edges and at
corners. The solver makes the particles exact rigid bodies (``rigid_particles="auto"`` at 8e7),
joins the regions that share a node into one body and drops the J = 1 constraint of the matrix
voxels locked between two bodies (bench/studies/SUBVOXEL_GAPS.md). A percolating join (a chain of
contacts around the cell) still falls back to the full system; this draw has none.
"""
import warnings

import numpy as np
import pytest

import fftmre
from fftmre import Material, Step

MATRIX = fftmre.paper_materials()[0].with_(mu_v=0.0)
CONTRAST = 7.94e7
N = 16


def _closest_gap_voxels(rve):
    c, r = np.asarray(rve.centres), np.asarray(rve.radii)
    d = c[:, None, :] - c[None, :, :]
    d -= np.round(d)  # minimum image in the unit cell
    dist = np.sqrt((d ** 2).sum(-1))
    np.fill_diagonal(dist, np.inf)
    return float((dist - (r[:, None] + r[None, :])).min()) * N


@pytest.fixture(scope="module")
def rve():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fftmre.random_spheres(N, 20, 0.2, min_gap=0.186, seed=3)


def test_the_draw_has_sub_voxel_gaps(rve):
    assert 0.35 < _closest_gap_voxels(rve) < 0.5


def test_random_rve_with_sub_voxel_gaps_converges_at_8e7_with_defaults(rve):
    step = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.98]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = fftmre.solve(rve, [MATRIX, Material(mu=CONTRAST * MATRIX.mu)], step, threads=1)
    assert res.converged and res.info["rigid_particles"]
    bodies = res.info["rigid_bodies"]
    assert bodies["joined"] > 0 and bodies["dropped_pressures"] > 0  # the sub-voxel gaps were met
    assert res.residual[-1] <= 1e-6 * (1 + 1e-9) and res.max_J_error[-1] <= 1e-6 * (1 + 1e-9)
    P = res.P[-1]
    # the lateral faces are free, and the rigid filler stiffens the response well beyond the
    # homogeneous matrix's -mu (lam - lam^-2) (and beyond its dilute bound 1 + 2.5 c at c = 0.2)
    assert abs(P[0, 0]) < 1e-5 * MATRIX.mu and abs(P[1, 1]) < 1e-5 * MATRIX.mu
    matrix_only = MATRIX.mu * (0.98 - 0.98 ** -2)
    assert P[2, 2] / matrix_only > 1.5
