"""The particle split of the displacement preconditioner: rigid motions of the stiff clusters
against their own deformation (docs/physics.md section 9.2), on the Q1 nodes of the clusters.

The trilinear scheme provides it (:meth:`fftmre.discretization.fe.TrilinearFE.particle_split`);
the solver asks the scheme for it and applies it around the reference medium's inverse
(:class:`fftmre.preconditioner.MechanicalPreconditioner`, passed in at each application).
"""
from __future__ import annotations

import numba
import numpy as np

from .nodes import corner_sum, node_max


@numba.njit(cache=True)
def rigid_remainder(r, nodes, ptr, Y, Iinv, out):
    """out[:, node] = r - (t + w x y) on each stiff cluster's nodes, 0 elsewhere: the part of a nodal
    field a rigid motion of its cluster cannot carry (least-squares fit t, w; y = node offset from the
    cluster centroid, Iinv the inverse of sum |y|^2 I - y y^T). r, out: (3, n_nodes)."""
    out[...] = 0.0
    for c in range(ptr.size - 1):
        a, b = ptr[c], ptr[c + 1]
        t0 = t1 = t2 = 0.0
        for k in range(a, b):
            n = nodes[k]
            t0 += r[0, n]
            t1 += r[1, n]
            t2 += r[2, n]
        m = 1.0 / (b - a)
        t0 *= m
        t1 *= m
        t2 *= m
        q0 = q1 = q2 = 0.0  # sum y x (r - t)
        for k in range(a, b):
            n = nodes[k]
            d0, d1, d2 = r[0, n] - t0, r[1, n] - t1, r[2, n] - t2
            y0, y1, y2 = Y[k, 0], Y[k, 1], Y[k, 2]
            q0 += y1 * d2 - y2 * d1
            q1 += y2 * d0 - y0 * d2
            q2 += y0 * d1 - y1 * d0
        w0 = Iinv[c, 0, 0] * q0 + Iinv[c, 0, 1] * q1 + Iinv[c, 0, 2] * q2
        w1 = Iinv[c, 1, 0] * q0 + Iinv[c, 1, 1] * q1 + Iinv[c, 1, 2] * q2
        w2 = Iinv[c, 2, 0] * q0 + Iinv[c, 2, 1] * q1 + Iinv[c, 2, 2] * q2
        for k in range(a, b):
            n = nodes[k]
            y0, y1, y2 = Y[k, 0], Y[k, 1], Y[k, 2]
            out[0, n] = r[0, n] - t0 - (w1 * y2 - w2 * y1)
            out[1, n] = r[1, n] - t1 - (w2 * y0 - w0 * y2)
            out[2, n] = r[2, n] - t2 - (w0 * y1 - w1 * y0)


@numba.njit(cache=True)
def cluster_moments(r, nodes, Y, out):
    """out (3, 3) = sum over the cluster nodes of r[:, node] (X - X_c)^T: E^T r, the first moment of a
    nodal force field over the clusters (what a macroscopic strain with rigid particles works against)."""
    out[...] = 0.0
    for k in range(nodes.size):
        n = nodes[k]
        for i in range(3):
            for j in range(3):
                out[i, j] += r[i, n] * Y[k, j]


@numba.njit(cache=True)
def subtract_affine(G, nodes, Y, out):
    """out[:, node] -= G (X - X_c) on the cluster nodes: minus E G, the rigid-particle part of a strain G."""
    for k in range(nodes.size):
        n = nodes[k]
        for i in range(3):
            out[i, n] -= G[i, 0] * Y[k, 0] + G[i, 1] * Y[k, 1] + G[i, 2] * Y[k, 2]


#: clusters below this modulus ratio keep the plain reference: the split pays off from ~1e4 on (SC 20 %,
#: 20 % compression in 4 increments, pressure filter on, Krylov iterations plain / split, 8^3: 1e2
#: 1688 / 5025, 1e3 4816 / 6165, 1e4 10373 / 7486, 1e5 17848 / 7465, 1e6 24157 / 7685, 8e7 26043 / 6039;
#: 24^3: 1e3 22813 / 33015, 1e4 66169 / 38062; bench/CORE.md)
SPLIT_MIN_RATIO = 1e4


class ParticleSplit:
    """The displacement block of the preconditioner split into rigid motions and particle deformation.

    With a homogeneous reference of the matrix's modulus, the preconditioned Newton operator of a
    cell with near-rigid particles has a cluster of eigenvalues spread from ~1e5 to the contrast
    (8e7): the particles' own deformation modes, which the reference sees as soft. Here every nodal
    field is split, on the nodes of each stiff cluster (:class:`fftmre.discretization.fe.clusters.RigidClusters`),
    into the cluster's least-squares rigid motion and the remainder (an orthogonal projection P), and

        M_u = (I - P) K0^-1 (I - P) + P K0^-1 P / kappa        (kappa: the cluster's modulus ratio),

    in the variables (du + E dFbar, dp, dFbar), where E dFbar = dFbar (X - X_c) on each cluster:
    a macroscopic strain then moves the particles rigidly instead of deforming them. The particle
    cluster collapses onto the matrix's spectrum (SC 20 %, 8^3, 8e7: |theta| from 4.8e-4..7.9e7 to
    4.8e-4..28; bench/studies/SPECTRUM.md). The cost is a second K0^-1 per application (6 FFTs more).
    Nodes that two clusters share (sub-voxel gaps) stay out of both: the projection stays orthogonal.
    """

    def __init__(self, rigid, voxel_modulus):
        """rigid: RigidClusters of the Q1 nodes; voxel_modulus: (n1, n2, n3) rest modulus ratio per voxel."""
        vm = np.asarray(voxel_modulus, float)
        n_nodes = vm.size
        modulus = node_max(vm).ravel()  # a node's modulus: the stiffest voxel it touches
        owner = np.zeros(n_nodes, np.int64)
        for flat, _ in rigid.clusters:
            owner[flat] += 1
        nodes, Y, ptr, Iinv, kap = [], [], [0], [], []
        for flat, X in rigid.clusters:
            keep = owner[flat] == 1
            if keep.sum() < 4 or modulus[flat].max() < SPLIT_MIN_RATIO:
                continue
            f, y = flat[keep], X[keep] - X[keep].mean(axis=0)
            inertia = np.eye(3) * np.einsum("ni,ni->", y, y) - y.T @ y
            nodes.append(f)
            Y.append(y)
            ptr.append(ptr[-1] + f.size)
            Iinv.append(np.linalg.inv(inertia))
            kap.append(float(modulus[f].max()))
        self.shared_nodes = int(np.count_nonzero(owner > 1))
        self._on_cluster = (owner > 0).reshape(vm.shape)
        self._soft_voxel = ~rigid.stiff
        self.n_clusters = len(nodes)
        self.nodes = np.concatenate(nodes) if nodes else np.zeros(0, np.int64)
        self.Y = np.concatenate(Y) if Y else np.zeros((0, 3))
        self.ptr = np.asarray(ptr, np.int64)
        self.Iinv = np.asarray(Iinv).reshape(-1, 3, 3)
        self.inv_kappa = np.zeros(n_nodes)
        for c in range(self.n_clusters):
            self.inv_kappa[self.nodes[self.ptr[c]:self.ptr[c + 1]]] = 1.0 / kap[c]
        self.kappa = np.asarray(kap)
        self._P = np.empty((3, n_nodes))
        self._G = np.empty((3, 3))

    def locked_voxels(self):
        """(n_voxels,) bool: soft voxels whose 8 corner nodes all lie on stiff clusters."""
        return ((corner_sum(self._on_cluster) == 8) & self._soft_voxel).ravel()

    def remainder(self, r, out):
        """out = P r (flat (3, n_nodes) views of nodal fields)."""
        rigid_remainder(r, self.nodes, self.ptr, self.Y, self.Iinv, out)
        return out

    def moments(self, ru):
        """E^T r: sum over the cluster nodes of r (X - X_c)^T, (3, 3)."""
        cluster_moments(ru, self.nodes, self.Y, self._G)
        return self._G

    def add_affine(self, G, out):
        """out -= E G: the nodal field G (X - X_c) on the cluster nodes, subtracted."""
        subtract_affine(np.ascontiguousarray(G, dtype=np.float64), self.nodes, self.Y, out)

    def apply(self, precond, ru, zu, scratch):
        """zu = M_u ru for the split block (flat (3, n_nodes) arrays; ru is left unchanged).

        scratch: two spare nodal fields (3, n1, n2, n3)."""
        shape = scratch[0].shape
        P = self._P
        self.remainder(ru, P)
        precond.apply_u(P.reshape(shape), scratch[1])
        self.remainder(scratch[1].reshape(3, -1), zu)
        zu *= self.inv_kappa                       # P K0^-1 P r / kappa
        rz = scratch[0].reshape(3, -1)
        np.subtract(ru, P, out=rz)
        precond.apply_u(scratch[0], scratch[1])
        a = scratch[1].reshape(3, -1)
        zu += a
        zu -= self.remainder(a, P)                 # + (I - P) K0^-1 (I - P) r
        return zu
