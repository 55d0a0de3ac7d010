"""Finite-rotation correction of the Newton update on stiff particles.

A Newton correction moves the nodes of a near-rigid particle along the tangent of its rotation,
x + alpha (t + w x y): a rotation by theta applied linearly stretches the particle by
|E| = theta^2 / sqrt(2) (Green strain, second order). Times a particle modulus 8e7 x the matrix's,
rotations of a few mrad, which random packings need under compression, give stresses 1e3 x the
matrix modulus: the full Newton step raises the residual by orders of magnitude and the line
search finds no decrease for any step it tries (random 20 %, 12^3, contrast 7.9e7:
bench/STABILITY.md), although the direction is a descent direction.

:class:`RigidClusters` finds the connected stiff regions of the phase map once and, for each
Newton direction, fits the infinitesimal rigid motion (t, w) of each region's nodes; the line
search then moves those nodes along the rotation itself,

    c(alpha) = (exp(alpha [w]x) - I - alpha [w]x) y,     y = current node position - centroid,

added to the linear trial state. c is O(alpha^2), so the directional derivative at alpha = 0 and
the sufficient-decrease test are unchanged, and a rigid motion is followed exactly (no spurious
particle strain). Percolating regions (connected to their own periodic image) have no finite
rotation of their own and are left alone.
"""
from __future__ import annotations

import itertools

import numpy as np

#: stiff phases: a rest modulus at least this multiple of the softest phase's. Below it the
#: second-order stretch of a linear rotation costs about what the matrix strain does.
STIFF_RATIO = 100.0

_CORNERS = np.array(list(itertools.product((0, 1), repeat=3)), dtype=np.int64)


def _skew(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _expm_minus_linear(w):
    """exp([w]x) - I - [w]x (Rodrigues), accurate for small |w|."""
    th = float(np.linalg.norm(w))
    W = _skew(w)
    W2 = W @ W
    if th < 1e-4:  # series: (1/2 - th^2/24) W^2 + (-1/6 + th^2/120) W^3
        return (0.5 - th * th / 24.0) * W2 + (-1.0 / 6.0 + th * th / 120.0) * (W2 @ W)
    return (np.sin(th) / th - 1.0) * W + (1.0 - np.cos(th)) / (th * th) * W2


class RigidClusters:
    """Face-connected regions of stiff voxels, their nodes and unwrapped reference positions.

    phase_modulus: (n1, n2, n3) rest modulus per voxel (any consistent unit); h: voxel edges (m,
    any unit, only ratios matter). Nodes are the voxel corners (node (i, j, k) = corner (0, 0, 0)
    of voxel (i, j, k), the Q1 convention of :mod:`fftmre.discretization.fe`).
    """

    def __init__(self, phase_modulus, h, stiff_ratio=STIFF_RATIO):
        mod = np.asarray(phase_modulus, float)
        self.shape = shape = mod.shape
        self.h = np.asarray(h, float)
        soft = mod[mod > 0].min() if np.any(mod > 0) else 0.0
        stiff = mod >= stiff_ratio * soft if soft > 0 else np.zeros(shape, bool)
        self.clusters = []  # (flat node indices, reference offsets from the centroid (n, 3))
        self.percolating = 0
        if not stiff.any() or stiff.all():
            return
        seen = np.zeros(shape, bool)
        n = np.array(shape)
        for start in map(tuple, np.argwhere(stiff)):
            if seen[start]:
                continue
            # breadth-first search on face neighbours, carrying unwrapped integer coordinates
            seen[start] = True
            vox = [np.array(start)]
            frontier = [np.array(start)]
            where = {start: np.array(start)}
            wraps = False
            while frontier:
                nxt = []
                for v in frontier:
                    for d in range(3):
                        for s in (-1, 1):
                            u = v.copy()
                            u[d] += s
                            key = tuple(u % n)
                            if not stiff[key]:
                                continue
                            if seen[key]:
                                if np.any(where[key] != u):
                                    wraps = True  # reached again through another periodic image
                                continue
                            seen[key] = True
                            where[key] = u
                            vox.append(u)
                            nxt.append(u)
                frontier = nxt
            if wraps:
                self.percolating += 1
                continue
            V = np.array(vox)
            corners = (V[:, None, :] + _CORNERS[None, :, :]).reshape(-1, 3)
            corners = np.unique(corners, axis=0)
            wrapped = corners % n
            flat = np.ravel_multi_index(wrapped.T, shape)
            if np.unique(flat).size != flat.size:  # a node met through two images: treat as percolating
                self.percolating += 1
                continue
            X = corners * self.h
            self.clusters.append((flat, X - X.mean(axis=0)))

    def __len__(self):
        return len(self.clusters)

    def rotations(self, u, Fbar, du, dFbar):
        """Per cluster, the rotation vector w (rad) of the best rigid fit of the nodal increment
        dFbar X + du, and the current centred node positions y (needed by :meth:`correction`)."""
        uf = u.reshape(3, -1)
        duf = du.reshape(3, -1)
        out = []
        for flat, X in self.clusters:
            y = X @ np.asarray(Fbar).T + uf[:, flat].T
            y -= y.mean(axis=0)
            d = X @ np.asarray(dFbar).T + duf[:, flat].T
            d -= d.mean(axis=0)
            # least squares d ~ w x y: (sum |y|^2 I - y y^T) w = sum y x d
            inertia = np.eye(3) * np.einsum("ni,ni->", y, y) - y.T @ y
            w = np.linalg.solve(inertia, np.cross(y, d).sum(axis=0))
            out.append((w, y))
        return out

    def correction(self, fits, alpha, out):
        """out (3, n1, n2, n3) = the finite-rotation correction at step ``alpha`` (zero off the
        clusters; a node shared by several clusters takes their mean)."""
        of = out.reshape(3, -1)
        of[...] = 0.0
        count = np.zeros(of.shape[1])
        for (flat, _), (w, y) in zip(self.clusters, fits):
            c = y @ _expm_minus_linear(alpha * w).T
            np.add.at(of.T, flat, c)
            np.add.at(count, flat, 1.0)
        shared = count > 1
        of[:, shared] /= count[shared]
        return out
