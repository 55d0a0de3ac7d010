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


def _join_shared(regions, n, counter, merge):
    """The regions' node sets (unwrapped integer corners), those sharing a node joined into one when
    ``merge``: two particles closer than a voxel share a voxel corner (an edge or corner contact of
    their voxels), and a node cannot move with two rigid bodies. Records in ``counter`` the shared
    nodes, the sharing pairs and how many regions were absorbed; a join that meets a region's own
    periodic image again (a loop of contacts around the cell) makes the result percolating.

    Union-find over the regions, each with the image shift of its corners into its root's frame."""
    K = len(regions)
    if K < 2:
        return regions
    flat = np.concatenate([np.ravel_multi_index((c % n).T, tuple(n)) for c in regions])
    rid = np.concatenate([np.full(len(c), k) for k, c in enumerate(regions)])
    xyz = np.concatenate(regions)
    order = np.argsort(flat, kind="stable")
    f, rid, xyz = flat[order], rid[order], xyz[order]
    dup = np.flatnonzero(f[1:] == f[:-1])  # entry dup and dup + 1 are one node in two regions
    counter.shared_nodes = int(np.unique(f[dup]).size)
    counter.merged_pairs = len({(int(min(a, b)), int(max(a, b))) for a, b in zip(rid[dup], rid[dup + 1])})
    if not merge or not dup.size:
        return regions
    parent = np.arange(K)
    shift = np.zeros((K, 3), np.int64)  # a region's corners + shift = its parent's frame
    perc = np.zeros(K, bool)

    def find(a):
        s = np.zeros(3, np.int64)
        while parent[a] != a:
            s += shift[a]
            a = parent[a]
        return a, s

    for i in dup:
        ra, sa = find(int(rid[i]))
        rb, sb = find(int(rid[i + 1]))
        ya, yb = xyz[i] + sa, xyz[i + 1] + sb
        if ra == rb:
            perc[ra] |= bool(np.any(ya != yb))
            continue
        parent[rb] = ra
        shift[rb] = ya - yb
        perc[ra] |= perc[rb]
    groups = {}
    for k in range(K):
        r, s = find(k)
        groups.setdefault(int(r), []).append(regions[k] + s)
    out = []
    for r, members in groups.items():
        if perc[r]:
            counter.percolating += 1
            continue
        out.append(np.unique(np.concatenate(members), axis=0))
    counter.merged = K - len(groups)
    return out


class RigidClusters:
    """Face-connected regions of stiff voxels, their nodes and unwrapped reference positions.

    phase_modulus: (n1, n2, n3) rest modulus per voxel (any consistent unit); h: voxel edges (m,
    any unit, only ratios matter). Nodes are the voxel corners (node (i, j, k) = corner (0, 0, 0)
    of voxel (i, j, k), the Q1 convention of :mod:`fftmre.discretization.fe`). ``merge_shared``:
    regions that share a node (voxels touching along an edge or at a corner: particles closer than a
    voxel) become one cluster (the rigid bodies' clusters, :mod:`fftmre.discretization.fe.rigid_bodies`);
    ``shared_nodes``, ``merged_pairs`` and ``merged`` count them either way.
    """

    def __init__(self, phase_modulus, h, stiff_ratio=STIFF_RATIO, merge_shared=False):
        mod = np.asarray(phase_modulus, float)
        self.shape = shape = mod.shape
        self.h = np.asarray(h, float)
        soft = mod[mod > 0].min() if np.any(mod > 0) else 0.0
        stiff = mod >= stiff_ratio * soft if soft > 0 else np.zeros(shape, bool)
        self.stiff = stiff  # (n1, n2, n3) the voxels of the clusters' phases
        self.clusters = []  # (flat node indices, reference offsets from the centroid (n, 3))
        self.percolating = 0
        self.shared_nodes = 0  # nodes on two or more face-connected regions (before any merge)
        self.merged = 0  # face-connected regions absorbed into another by merge_shared
        self.merged_pairs = 0  # pairs of regions sharing a node
        if not stiff.any() or stiff.all():
            return
        regions = []
        for V in _unwrapped_regions(stiff, self):
            corners = (V[:, None, :] + _CORNERS[None, :, :]).reshape(-1, 3)
            lo = corners.min(axis=0)
            ext = corners.max(axis=0) - lo + 1
            code = np.unique(np.ravel_multi_index((corners - lo).T, ext))  # sorted like the coordinates
            regions.append(np.stack(np.unravel_index(code, ext), axis=1) + lo)
        regions = _join_shared(regions, np.array(shape), self, merge_shared)
        for corners in regions:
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
