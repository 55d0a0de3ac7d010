"""The finite-rotation correction of the Newton update on stiff particles (fftmre/discretization/fe/clusters.py)."""
import numpy as np
import pytest

from fftmre.microstructure import random_spheres
from fftmre.discretization.fe.clusters import RigidClusters


def _rodrigues(w):
    th = np.linalg.norm(w)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / th
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def test_linear_rotation_corrected_to_exact():
    n = 10
    rve = random_spheres(n, 1, 0.1, seed=0)
    mod = np.where(rve.phase.reshape(n, n, n) > 0, 1e6, 1.0)
    rc = RigidClusters(mod, (1.0 / n,) * 3)
    assert len(rc) == 1 and rc.percolating == 0
    flat, X = rc.clusters[0]
    w = np.array([0.02, -0.01, 0.03])
    W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
    u = np.zeros((3, n, n, n))
    du = np.zeros((3, n, n, n))
    du.reshape(3, -1)[:, flat] = (X @ W.T).T  # the linearized rotation on the particle's nodes
    fits = rc.rotations(u, np.eye(3), du, np.zeros((3, 3)))
    assert np.allclose(fits[0][0], w, rtol=1e-12)
    c = rc.correction(fits, 1.0, np.empty_like(du))
    moved = X + (du + c).reshape(3, -1)[:, flat].T
    # corrected: an exact rotation (distances kept); uncorrected: stretched by theta^2 / 2
    assert np.allclose(moved, X @ _rodrigues(w).T, atol=1e-15)
    lin = X + du.reshape(3, -1)[:, flat].T
    d0 = np.linalg.norm(X[1:] - X[0], axis=1)
    assert np.max(np.abs(np.linalg.norm(lin[1:] - lin[0], axis=1) / d0 - 1)) > 1e-4
    assert np.max(np.abs(np.linalg.norm(moved[1:] - moved[0], axis=1) / d0 - 1)) < 1e-13
    assert np.all(c.reshape(3, -1)[:, np.setdiff1d(np.arange(n ** 3), flat)] == 0.0)


def test_no_clusters_without_contrast():
    mod = np.ones((6, 6, 6))
    mod[2:4, 2:4, 2:4] = 50.0  # below STIFF_RATIO
    assert len(RigidClusters(mod, (1.0,) * 3)) == 0


def test_percolating_region_left_alone():
    mod = np.ones((6, 6, 6))
    mod[:, 2:4, 2:4] = 1e6  # a column through the periodic cell: no rotation of its own
    rc = RigidClusters(mod, (1.0,) * 3)
    assert len(rc) == 0 and rc.percolating == 1


def test_region_across_the_periodic_faces_is_one_cluster():
    n = 10
    mod = np.ones((n, n, n))
    idx = np.array([8, 9, 0, 1])
    mod[np.ix_(idx, idx, idx)] = 1e6  # a 4^3 cube split over the eight corners of the box
    rc = RigidClusters(mod, (1.0,) * 3)
    assert len(rc) == 1 and rc.percolating == 0
    flat, X = rc.clusters[0]
    assert flat.size == 5 ** 3  # the cube's nodes, each once
    assert np.allclose(np.sort(np.unique(X[:, 0])), np.arange(5) - 2.0)  # unwrapped: one image, centred
