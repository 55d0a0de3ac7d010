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

import numpy as np

from .nodes import _CORNERS

#: stiff phases: a rest modulus at least this multiple of the softest phase's. Below it the
#: second-order stretch of a linear rotation costs about what the matrix strain does.
STIFF_RATIO = 100.0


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


def _unwrapped_regions(stiff, counter):
    """Face-connected regions of ``stiff`` on the periodic grid, each as its voxels' integer
    coordinates unwrapped across the periodic faces (one image); regions connected to their own
    periodic image are counted in ``counter.percolating`` and left out.

    scipy.ndimage.label finds the regions of the box; a union-find with image shifts then joins the
    labels that touch across each periodic face pair (a join that closes a loop with a nonzero
    shift is a percolating region)."""
    from scipy import ndimage
    n = np.array(stiff.shape)
    lab, K = ndimage.label(stiff)
    parent = np.arange(K + 1)
    shift = np.zeros((K + 1, 3), np.int64)  # image shift of a label relative to its parent
    perc = np.zeros(K + 1, bool)

    def find(a):
        s = np.zeros(3, np.int64)
        while parent[a] != a:
            s += shift[a]
            a = parent[a]
        return a, s

    for d in range(3):
        lo = np.take(lab, 0, axis=d).ravel()
        hi = np.take(lab, -1, axis=d).ravel()
        both = (lo > 0) & (hi > 0)
        e = np.zeros(3, np.int64)
        e[d] = n[d]
        for a, b in {(int(x), int(y)) for x, y in zip(hi[both], lo[both])}:
            # voxel n-1 of label a touches voxel 0 of label b: b's image sits at +n along d
            ra, sa = find(a)
            rb, sb = find(b)
            if ra == rb:
                if np.any(sb - sa != e):
                    perc[ra] = True
                continue
            parent[rb] = ra
            shift[rb] = sa + e - sb
            perc[ra] |= perc[rb]
    roots = np.empty(K + 1, np.int64)
    offs = np.zeros((K + 1, 3), np.int64)
    for a in range(1, K + 1):
        roots[a], offs[a] = find(a)
    coords = np.argwhere(stiff)
    labs = lab[stiff]
    order = np.argsort(roots[labs], kind="stable")
    r_sorted = roots[labs][order]
    cuts = np.flatnonzero(np.diff(r_sorted)) + 1
    for grp in np.split(order, cuts):
        if grp.size == 0:
            continue
        r = roots[labs[grp[0]]]
        if perc[r]:
            counter.percolating += 1
            continue
        yield coords[grp] + offs[labs[grp]]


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
        self.stiff = stiff  # (n1, n2, n3) the voxels of the clusters' phases
        self.clusters = []  # (flat node indices, reference offsets from the centroid (n, 3))
        self.percolating = 0
        if not stiff.any() or stiff.all():
            return
        for V in _unwrapped_regions(stiff, self):
            corners = (V[:, None, :] + _CORNERS[None, :, :]).reshape(-1, 3)
            lo = corners.min(axis=0)
            ext = corners.max(axis=0) - lo + 1
            code = np.unique(np.ravel_multi_index((corners - lo).T, ext))  # sorted like the coordinates
            corners = np.stack(np.unravel_index(code, ext), axis=1) + lo
            wrapped = corners % np.array(shape)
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
