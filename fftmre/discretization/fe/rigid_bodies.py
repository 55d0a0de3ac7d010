"""Near-rigid particles as exact rigid bodies in the Q1 Newton systems (``rigid_particles``;
docs/physics.md section 9.3).

At a particle/matrix modulus ratio of 1e7-1e8 a particle's own strain is O(1/contrast): keeping it
as unknowns only conditions the Newton systems badly (MINRES needs 300-3300 iterations per Newton
step on SC 20 % at 8e7 at rest, > 4000 once the cell is compressed by 10 %,
bench/studies/RIGID_COARSE.md). Here every stiff cluster
(:class:`fftmre.discretization.fe.clusters.RigidClusters`: face-connected stiff voxels, their corner nodes) is
made an exact rigid body. The Newton unknowns become

    xi = (u on the matrix nodes, (t, w) per particle, the pressures of the voxels not inside one
          particle, the free components of Fbar),

and x = Z xi puts on a particle's nodes du = t + w x y - dFbar X, y the nodes' current offsets from
the particle's centroid and X their reference offsets (m): a macroscopic strain moves a particle's
centroid affinely and the particle itself rigidly. A rigid increment of the current configuration
leaves J = 1 in every voxel whose 8 nodes belong to one particle, to round-off, so those pressures
are dropped; the particle's modulus drops out of Z^T A Z (its stress at a rotation is zero). The
Krylov solver works on Z^T A Z xi = Z^T b, preconditioned by the fictitious extension

    B0 = W^T M0 W,

W spreading a particle's net force and torque over its nodes and W^T taking the least-squares rigid
fit of the FFT response (M0: the block preconditioner of :class:`fftmre.solver.increment.CellProblem`,
whose reference medium is the matrix's); B0 is also the metric of the Newton norms. MINRES
iterations per Newton step on the real systems then stay flat in the contrast (SC 20 %, 8e7: 30-43
at rest for 12^3-24^3, 62-104 at 10 % compression for 12^3-16^3). An exact coarse solve on the 6 N_p
rigid unknowns (:meth:`RigidBodies.balanced_preconditioner`, the balancing form of Tang, Nabben,
Vuik and Erlangga 2009) gains one iteration or none on those systems; the solver does not use it.

The Newton update moves a particle by the finite rotation exp(alpha [w]x) about its current
centroid (:meth:`fftmre.discretization.fe.clusters.RigidClusters.correction`), so the deformation gradient in
its voxels stays a rotation at any rotation angle.

With rigid particles a particle's stress is a reaction: the nodal forces R_u left on its nodes at
equilibrium with the matrix (their net force and torque vanish). The macroscopic stress includes
it, <P> - (1/N) sum_particle nodes R_u X^T (the virial of the reactions, the Fbar rows of Z^T R),
and that is what the control acts on and the solver reports.

Under a magnetic field the Newton unknowns gain the nodal potential phi and the free components of
Hbar (:class:`fftmre.solver.increment.CellProblem`); Z and Z^T are the identity on them, B0 keeps
the magnetic blocks of M0 (:class:`fftmre.preconditioner.MagneticPreconditioner` on phi, 1/(N mu_ref)
on Hbar) and the Newton norms gain the field's equilibrium and control rows. The field's stress
P_mag(F, H) is evaluated at the particles' own F, a rotation R, where an isotropic magnetization
sees |F^-T H| = |H|: the particles' torque and their pull on the matrix come from the field
distribution, not from a strain. R_u on a particle's nodes is the full residual's, the field's
stress included, so the reaction is what the particle's mechanical stress would carry there, and its
virial goes into <P_mech> (both measures of docs/physics.md section 6) as into <P>. SC 20 %,
stress free, b3 = 20 mT, 8^3 against the full system: the magnetostrictive strain to 3.4 /
contrast, <B>, <H>, <m> to 0.04-0.15 / contrast (1e6 and 1e7); at 8e7, 12^3, b3 to 30 mT in two
increments, 96-201 GMRES iterations per Newton step (the full system 589-1411, 154 s CPU against
9 s) (tests/test_rigid_field.py, bench/studies/RIGID_FIELD.md).

What it changes in the answer: the particles' own strain, O(1/contrast) relative (one Newton step of
SC 20 %, 2 % compression, relative change of dP33 / dFbar11 against the full system:
contrast 1e2 7.5e-2 / 1.8e-8, 1e4 8.0e-4 / 1.9e-8, 7.9e7 1.8e-7 / 1.9e-8 at 12^3; at 10 %
compression 9.2e-2, 1.1e-3, 1.3e-7). :data:`RIGID_MIN_RATIO` is where ``rigid_particles="auto"``
engages.

Particles closer than a voxel (the paper's random RVE, 20 spheres, c = 0.2, gaps >= 0.1 r: 0.43
voxel at 32^3; bench/studies/SUBVOXEL_GAPS.md). Their voxels touch: at 32^3 the three draws keep 17-20
face-connected regions of 20 particles, 15-37 nodes shared by two regions, 76-107 matrix voxels with
all 8 nodes on particles. Two changes make the rigid space apply there:

- regions that share a node are joined into one body (``RigidClusters(merge_shared=True)``; 10-15
  bodies at 32^3, 14-19 at 64^3): a node moves with one body, and at 1e7-1e8 the voxel model welds
  the two through the node anyway;
- a matrix voxel not inside one body whose 8 nodes are all on bodies, or 7 of them with the free
  node being the free corner of another such voxel (a node in a narrowing gap or a dimple), loses
  its constraint J = 1 and pressure unknown (:func:`locking_voxels`, ``between``; 89-146 voxels
  at 32^3 and 51-124 at 64^3): its J is set by the bodies' relative motion and at most one free
  node, and J = 1 there would constrain the bodies against each other, where the continuum gap
  lets the matrix flow out. With the 8-node ones alone MINRES still stalls on the paper's RVE
  (32^3, 8e7, 2 % compression: 2000 iterations without convergence at the second Newton step).

``Result.info["rigid_bodies"]`` counts the bodies, the joined regions, their shared nodes and the
dropped pressures. What it changes in the answer (5 spheres, c = 0.2, closest gap 0.98 voxel at
12^3, contrast 1e4, 2 % compression, P33): at 12^3 the full system gives -218.1 Pa, the rigid
bodies -173.0 (joined without dropping any pressure: -221.3): 5 locked voxels stiffen the full
system by half; on the same spheres at 16^3 (gaps 1.3 voxels) the full system gives -141.98, the
rigid bodies -142.03 (3.5e-4, 6 dropped pressures; at contrast 1e6 the full system -142.20, 1.1e-3). The dropped constraints thus remove locking
of the voxel model, which moves the answer towards the finer grid's, not away from it.
"""
from __future__ import annotations

import numba
import numpy as np

from .clusters import RigidClusters
from .nodes import corner_sum

#: ``rigid_particles="auto"`` makes particles rigid from this modulus ratio to the matrix on: the change
#: of the average stress is about 8/ratio (7.5e-2 at 1e2, 8.0e-4 at 1e4, 1.8e-7 at 7.9e7 on one Newton
#: step of SC 20 %; module docstring), so below 1e-5 from 1e6 on.
RIGID_MIN_RATIO = 1e6



# The rigid space's maps run once per Krylov iteration each (Z, Z^T and the two halves of B0); as
# numpy fancy indexing they cost 3-4x the FFTs of the iteration at 32^3, as single loops over the
# bodies' nodes a few per cent of it.
@numba.njit(cache=True)
def _rigid_motion(xu, nodes, cid, Y, X, q, G):
    """xu[:, node] = t + w x y - G X on the bodies' nodes: a rigid increment (t, w) = q[c] of each body
    c about its centroid (y: current offset, X: reference offset, m) under a macroscopic jump G."""
    for n in range(nodes.size):
        c = cid[n]
        t0, t1, t2 = q[c, 0, 0], q[c, 0, 1], q[c, 0, 2]
        w0, w1, w2 = q[c, 1, 0], q[c, 1, 1], q[c, 1, 2]
        y0, y1, y2 = Y[n, 0], Y[n, 1], Y[n, 2]
        X0, X1, X2 = X[n, 0], X[n, 1], X[n, 2]
        k = nodes[n]
        xu[0, k] = t0 + w1 * y2 - w2 * y1 - (G[0, 0] * X0 + G[0, 1] * X1 + G[0, 2] * X2)
        xu[1, k] = t1 + w2 * y0 - w0 * y2 - (G[1, 0] * X0 + G[1, 1] * X1 + G[1, 2] * X2)
        xu[2, k] = t2 + w0 * y1 - w1 * y0 - (G[2, 0] * X0 + G[2, 1] * X1 + G[2, 2] * X2)


@numba.njit(cache=True)
def _rigid_resultants(ru, nodes, cid, Y, X, q, M):
    """q[c] = (sum f, sum y x f) over body c's nodes (net force, torque about the centroid) and
    M = sum over all bodies' nodes of f X^T (the virial, N m), for nodal forces f = ru[:, node]."""
    q[...] = 0.0
    M[...] = 0.0
    for n in range(nodes.size):
        c = cid[n]
        k = nodes[n]
        f0, f1, f2 = ru[0, k], ru[1, k], ru[2, k]
        y0, y1, y2 = Y[n, 0], Y[n, 1], Y[n, 2]
        q[c, 0, 0] += f0
        q[c, 0, 1] += f1
        q[c, 0, 2] += f2
        q[c, 1, 0] += y1 * f2 - y2 * f1
        q[c, 1, 1] += y2 * f0 - y0 * f2
        q[c, 1, 2] += y0 * f1 - y1 * f0
        for a in range(3):
            M[0, a] += f0 * X[n, a]
            M[1, a] += f1 * X[n, a]
            M[2, a] += f2 * X[n, a]


@numba.njit(cache=True)
def _take(xu, idx, out):
    """out = xu[:, idx].ravel() (component-major)."""
    m = idx.size
    for c in range(3):
        for n in range(m):
            out[c * m + n] = xu[c, idx[n]]


@numba.njit(cache=True)
def _put(xu, idx, v):
    """xu[:, idx] = v.reshape(3, -1)."""
    m = idx.size
    for c in range(3):
        for n in range(m):
            xu[c, idx[n]] = v[c * m + n]


def locking_voxels(on, inside):
    """Matrix voxels whose J = 1 would lock the bodies (bool (n1, n2, n3)): those with all 8 corners
    on bodies (``on``: node on a body) but not inside one (a gap under a voxel between two bodies:
    J is a function of their relative motion), and those with 7 whose one free node is the free
    corner of another such voxel (a node in a narrowing gap or a dimple: two or more J = 1
    constraints on 3 displacements with the bodies). A 7-node voxel alone, at the inner corner of a
    voxelised sphere's staircase, keeps its constraint. Measured on the paper's RVE at 32^3, 8e7,
    2 % compression: the 8-node ones alone leave MINRES stalled (2000 iterations without
    convergence), with the 7-node ones on two bodies 8 Newton steps and 14641 MINRES iterations,
    with this set (146 voxels) 4 and 1481; every 7-node voxel (685) gives 4 and 1009 but moves
    resolved cells' stress (2.3e-3 against 3.5e-4 on a draw with 1.3-voxel gaps)."""
    n_on = corner_sum(on)
    seven = n_on == 7
    per_node = np.zeros(on.shape, np.int64)  # per free node: the 7-node voxels it is the free corner of
    for o in ((a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1)):  # node (i,j,k) = corner o of voxel - o
        per_node += np.roll(seven, o, axis=(0, 1, 2))
    per_node[on] = 0
    crowded = corner_sum(per_node >= 2) > 0
    return ((n_on == 8) & ~inside) | (seven & crowded)


class RigidBodies:
    """The rigid-body space x = Z xi of a CellProblem's stiff clusters, its transpose, the
    fictitious-extension preconditioner B0 and the particles' reaction stress.

    ``problem``: a :class:`fftmre.solver.increment.CellProblem` on Q1 nodes whose ``rigid``
    (RigidClusters) holds the clusters. :meth:`unsupported` says why the space cannot be built (None
    when it can); :meth:`set_state` fixes the linearization (current node positions) before use.
    """

    def __init__(self, problem):
        self.pb = pb = problem
        g = pb.grid
        self.nn = nn = g.n_voxels
        rigid = pb.rigid
        if rigid is not None and rigid.shared_nodes:
            # particles closer than a voxel share voxel corners, and a node moves with one body only:
            # the regions sharing a node become one body (welded, as the voxel model at 1e7-1e8 welds
            # them through the node); the Newton update rotates these joined clusters
            rigid = RigidClusters(pb.model.ref_modulus.reshape(g.shape), g.voxel_size, merge_shared=True)
        #: the clusters the bodies are made of (the problem's own, or those joined at shared nodes)
        self.rigid = rigid
        self.joined = rigid.merged if rigid is not None else 0
        clusters = rigid.clusters if rigid is not None else []
        self.n_bodies = len(clusters)
        if rigid is None:  # the problem keeps no clusters when all of them percolate: count those
            self.percolating = RigidClusters(pb.model.ref_modulus.reshape(g.shape), g.voxel_size).percolating
        else:
            self.percolating = rigid.percolating
        owner = np.zeros(nn, np.int64)
        for flat, _ in clusters:
            owner[flat] += 1
        self.shared_nodes = int(np.count_nonzero(owner > 1))  # left after joining (none)
        self.joined_nodes = rigid.shared_nodes if rigid is not None else 0  # nodes the joins met at
        label = np.full(nn, -1, np.int64)
        for c, (flat, _) in enumerate(clusters):
            label[flat] = c
        self.nodes = np.concatenate([f for f, _ in clusters]) if clusters else np.zeros(0, np.int64)
        self.X = np.concatenate([X for _, X in clusters]) if clusters else np.zeros((0, 3))
        self.cid = np.concatenate([np.full(f.size, c) for c, (f, _) in enumerate(clusters)]) if clusters \
            else np.zeros(0, np.int64)
        self.count = np.bincount(self.cid, minlength=self.n_bodies).astype(float)
        self.soft_nodes = np.flatnonzero(label < 0)
        # voxels whose 8 corners all belong to one body: J = 1 there for every rigid motion
        lab3 = label.reshape(g.shape)
        inside = lab3 >= 0
        for o in ((a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1)):
            inside &= np.roll(lab3, tuple(-v for v in o), axis=(0, 1, 2)) == lab3
        self.inside = inside.ravel()
        self.voxel_body = np.where(self.inside, lab3.ravel(), -1)
        # matrix voxels whose J the bodies' motion sets (a gap under a voxel): J = 1 there would lock
        # the bodies against each other, where the continuum gap lets the matrix flow out, and MINRES
        # stalls on it (the paper's RVE at 32^3, bench/studies/SUBVOXEL_GAPS.md): their
        # incompressibility constraint (pressure unknown) is dropped
        self.between = locking_voxels(lab3 >= 0, inside).ravel()
        self.free_J = self.inside | self.between  # voxels whose J the bodies set
        self.keep_p = np.flatnonzero(~self.free_J) if pb.has_p else np.zeros(0, np.int64)
        # the pressure filter on the kept pressures only: the solver's own filter weighs its plane
        # checkerboards by 1/pdiag, i.e. by the particles' modulus, on the particle voxels, and
        # restricted to the kept voxels it is neither a projection nor consistent with its norm
        # (Newton converged linearly under shear: SC 20 %, 8^3, 1e6, 10 % shear, 14 Newton steps, 6
        # with this filter)
        self.pfilter = None
        if pb.pfilter is not None:
            from .pressure_filter import SpuriousPressureFilter
            excluded = pb.pfilter.m.ravel() == 0.0
            self.pfilter = SpuriousPressureFilter(g.shape, exclude=excluded | self.free_J)
        mod = pb.model.ref_modulus
        soft = mod[mod > 0].min() if np.any(mod > 0) else 0.0
        stiff = rigid.stiff.ravel() if rigid is not None else np.zeros(nn, bool)
        self.min_ratio = float(mod[stiff].min() / soft) if stiff.any() and soft > 0 else 0.0
        self.Y = np.zeros_like(self.X)
        self.Iinv = np.zeros((self.n_bodies, 3, 3))
        self.Gw = np.zeros((self.n_bodies, 3, 3))
        self._ru = g.empty_real(3)
        self._zu = g.empty_real(3)
        self._rp = np.zeros(pb.nv)
        self._zp = np.zeros(pb.nv)
        self._zphi = g.empty_real(1) if pb.has_phi else None
        self._G0 = np.zeros((3, 3))  # no macroscopic jump in the spread of B0
        self._M = np.zeros((3, 3))
        # full-space work vectors of apply (Z xi and A Z xi), reused by every Krylov iteration; the
        # size follows the control (the free Fbar components), so they are made on first use
        self._x = self._Ax = np.zeros(0)
        self._layout()

    # -- applicability -----------------------------------------------------
    def unsupported(self, auto=False):
        """Why the particles cannot be made rigid bodies (a sentence), or None. ``auto``: also
        require every body at least RIGID_MIN_RATIO x the matrix's modulus and a mixed formulation."""
        if self.percolating:
            return (f"{self.percolating} stiff region(s) percolate through the periodic cell (a laminate layer or "
                    "a spanning cluster), which must deform with Fbar and cannot be a rigid body")
        if not self.n_bodies:
            return "the cell has no particles stiffer than 100 x the matrix"
        if self.shared_nodes:  # joined at construction: only a failed join leaves one
            return f"{self.shared_nodes} nodes are shared by two particles after joining them"
        if auto and self.min_ratio < RIGID_MIN_RATIO:
            return f"the stiffest phases are only {self.min_ratio:.3g} x the matrix (rigid from {RIGID_MIN_RATIO:g})"
        if auto and not self.pb.has_p:
            return "not the mixed formulation"
        return None

    # -- layout ------------------------------------------------------------
    def _layout(self):
        pb = self.pb
        nu, nq, npk, nf = 3 * self.soft_nodes.size, 6 * self.n_bodies, self.keep_p.size, pb.nf
        # under a field the potential and the free Hbar components are unknowns of xi as they are
        nphi, nh = (pb.nv, pb.nh) if pb.has_phi else (0, 0)
        sizes = (nu, nq, npk, nf, nphi, nh)
        ends = np.cumsum(sizes)
        #: slices of xi: 0 matrix u, 1 (t, w) per body, 2 kept pressures, 3 free Fbar, 4 phi, 5 free Hbar
        self.sl = tuple(slice(int(e - n), int(e)) for e, n in zip(ends, sizes))
        self.size = int(ends[-1])

    def set_state(self, u, Fbar):
        """Linearize at nodal displacement u (3, n1, n2, n3) and average gradient Fbar: the bodies'
        current node offsets y and inverse inertia tensors (and the layout, which follows the control)."""
        self._layout()
        if not self.n_bodies:
            return
        uf = u.reshape(3, -1)
        y = self.X @ np.asarray(Fbar, float).T + uf[:, self.nodes].T
        cen = np.stack([np.bincount(self.cid, y[:, i], self.n_bodies) for i in range(3)], axis=1)
        y -= cen[self.cid] / self.count[self.cid, None]
        self.Y = y
        S = np.zeros((self.n_bodies, 3, 3))
        np.add.at(S, self.cid, y[:, :, None] * y[:, None, :])
        inertia = np.eye(3)[None] * np.trace(S, axis1=1, axis2=2)[:, None, None] - S
        self.Iinv = np.linalg.inv(inertia)

    def _macro(self, f):
        G = np.zeros(9)
        G[self.pb.free_idx] = f
        return G.reshape(3, 3)

    # -- the space ---------------------------------------------------------
    def Z(self, xi, out=None):
        """x = Z xi, a full Newton vector of the CellProblem (dropped pressures zero)."""
        pb, s = self.pb, self.sl
        x = np.zeros(pb.size) if out is None else out
        if out is not None:
            x[...] = 0.0
        xu = x[pb.slices[0]].reshape(3, self.nn)
        _put(xu, self.soft_nodes, xi[s[0]])
        if self.n_bodies:
            _rigid_motion(xu, self.nodes, self.cid, self.Y, self.X, xi[s[1]].reshape(-1, 2, 3),
                          self._macro(xi[s[3]]))
        if pb.has_p:
            x[pb.slices[1]][self.keep_p] = xi[s[2]]
        x[pb.slices[2]] = xi[s[3]]
        if pb.has_phi:  # Z is the identity on (phi, free Hbar)
            x[pb.slices[3]] = xi[s[4]]
            x[pb.slices[4]] = xi[s[5]]
        return x

    def moments(self, ru):
        """sum over the bodies' nodes of ru X^T (3, 3): the virial of nodal forces ru (3, n_nodes)."""
        M = np.zeros((3, 3))
        _rigid_resultants(ru, self.nodes, self.cid, self.Y, self.X, np.zeros((self.n_bodies, 2, 3)), M)
        return M

    def ZT(self, x):
        """xi = Z^T x for a full Newton vector x (a residual)."""
        pb, s = self.pb, self.sl
        xi = np.empty(self.size)
        xu = x[pb.slices[0]].reshape(3, self.nn)
        _take(xu, self.soft_nodes, xi[s[0]])
        M = np.zeros((3, 3))
        if self.n_bodies:
            _rigid_resultants(xu, self.nodes, self.cid, self.Y, self.X, xi[s[1]].reshape(-1, 2, 3), M)
        if pb.has_p:
            xi[s[2]] = x[pb.slices[1]][self.keep_p]
        xi[s[3]] = x[pb.slices[2]] - M.ravel()[pb.free_idx]
        if pb.has_phi:
            xi[s[4]] = x[pb.slices[3]]
            xi[s[5]] = x[pb.slices[4]]
        return xi

    def apply(self, xi):
        """(Z^T A Z + G) xi: the Newton operator on the rigid space, G the bodies' geometric stiffness
        (:meth:`reduce`)."""
        if self._x.size != self.pb.size:
            self._x, self._Ax = np.zeros(self.pb.size), np.zeros(self.pb.size)
        y = self.ZT(self.pb.apply(self.Z(xi, out=self._x), out=self._Ax))
        if self.n_bodies:
            w = xi[self.sl[1]].reshape(-1, 2, 3)[:, 1]
            y[self.sl[1]].reshape(-1, 2, 3)[:, 1] += np.einsum("cij,cj->ci", self.Gw, w)
        return y

    def expand(self, xi, x_jump):
        """The full Newton correction x_jump + Z xi."""
        return x_jump + self.Z(xi)

    def add_affine(self, jump, x):
        """x's nodal part on the bodies' nodes -= jump X: a prescribed macroscopic jump moves the
        bodies rigidly (only their centroids follow it)."""
        xu = x[self.pb.slices[0]].reshape(3, self.nn)
        xu[:, self.nodes] -= (self.X @ np.asarray(jump, float).T).T
        return x

    # -- preconditioner and metric ----------------------------------------
    def metric(self, r, out=None):
        """B0 r = W^T M0 W r: the block preconditioner of the full system seen through the rigid
        space (a body's net force and torque spread over its nodes, the rigid fit of the response
        taken back); also the metric of the Newton norms on the rigid space."""
        pb, s = self.pb, self.sl
        z = np.empty(self.size) if out is None else out
        ru = self._ru.reshape(3, -1)
        _put(ru, self.soft_nodes, r[s[0]])  # every node is a soft node or a body's: no zeroing needed
        if self.n_bodies:
            q = r[s[1]].reshape(-1, 2, 3)
            spread = np.empty((self.n_bodies, 2, 3))
            spread[:, 0] = q[:, 0] / self.count[:, None]
            spread[:, 1] = np.einsum("cij,cj->ci", self.Iinv, q[:, 1])
            _rigid_motion(ru, self.nodes, self.cid, self.Y, self.X, spread, self._G0)
        pb.precond.apply_u(self._ru, self._zu)
        zu = self._zu.reshape(3, -1)
        _take(zu, self.soft_nodes, z[s[0]])
        if self.n_bodies:
            zq = z[s[1]].reshape(-1, 2, 3)
            _rigid_resultants(zu, self.nodes, self.cid, self.Y, self.X, zq, self._M)
            zq[:, 0] /= self.count[:, None]
            zq[:, 1] = np.einsum("cij,cj->ci", self.Iinv, zq[:, 1])
        if pb.has_p:
            rp, zp = self._rp, self._zp
            rp[...] = 0.0
            rp[self.keep_p] = r[s[2]]
            if pb.jumps is not None:
                pb.jumps.precondition(rp, zp, pb.precond.pdiag,
                                      pb.precond.Sinv if pb.precond.pressure_block == "spectral" else None)
            else:
                pb.precond.apply_p(rp, zp, None)
            if self.pfilter is not None:
                self.pfilter.correct(pb.precond.pdiag, rp, zp)
            zk = zp[self.keep_p]
            if pb.gauge:  # the undetermined mean pressure stays out of the Krylov space
                zk -= zk.mean()
            z[s[2]] = zk
        z[s[3]] = pb.Cff_inv @ r[s[3]]
        if pb.has_phi:  # the magnetic blocks of M0 as they are (the potential lives on every node)
            pb.mprecond.apply(r[s[4]], self._zphi)
            z[s[4]] = self._zphi.ravel()
            z[s[5]] = pb.Chh_inv * r[s[5]]
        return z

    def project_gauge(self, b):
        """With Fbar fully prescribed and every phase incompressible only the zero-mean part of the
        kept constraint rows is in the operator's range."""
        if self.pb.has_p and self.keep_p.size:
            b[self.sl[2]] -= b[self.sl[2]].mean()
        return b

    # -- residual, norms, stress ------------------------------------------
    def reduce(self, R, info):
        """The Newton residual on the rigid space, Z^T R, and ``info``'s average stresses with the
        bodies' reactions (call :meth:`set_state` at R's state first)."""
        pb = self.pb
        ru = R[pb.slices[0]].reshape(3, -1)
        M = self.moments(ru) / pb.nv
        # the second derivative of the finite rotation exp([w]x) y against the nodal forces: with
        # reactions on the bodies' nodes Z^T A Z alone is not the Hessian on the rotation manifold,
        # and Newton converged linearly under shear (SC 20 %, 8^3, 1e6, 10 % shear: 14 Newton steps)
        self.Gw = np.zeros((self.n_bodies, 3, 3))
        if self.n_bodies:
            r = ru[:, self.nodes].T
            np.add.at(self.Gw, self.cid, 0.5 * (r[:, :, None] * self.Y[:, None, :] + self.Y[:, :, None] * r[:, None, :])
                      - np.einsum("ni,ni->n", r, self.Y)[:, None, None] * np.eye(3)[None])
        for key in ("Pbar", "Pmech"):
            if key in info:
                info[key] = info[key] - M
        if "dP_free" in info:
            info["dP_free"] = (info["Pmech"] - pb.P_target).ravel()[pb.free_idx]
        return self.ZT(R)

    def norms(self, r, Mr):
        """As :meth:`fftmre.solver.increment.CellProblem.norms`, on the rigid space: equilibrium of the
        matrix nodes and of the bodies (net force, torque), |J - 1| outside the bodies, averages."""
        pb, s = self.pb, self.sl
        n = pb.nv * pb.mu0
        ue = slice(s[0].start, s[1].stop)
        eu = float(r[ue] @ Mr[ue]) + (float(r[s[4]] @ Mr[s[4]]) if pb.has_phi else 0.0)
        eu = float(np.sqrt(max(eu, 0.0) / n))
        ej = 0.0
        if pb.has_constraint:
            e = pb.constraint_error()
            e[self.free_J] = 0.0
            ej = float(np.abs(e[pb.inc]).max())
            pb.J_raw = ej
            if self.pfilter is not None:
                ej = float(np.abs(self.pfilter.controlled(pb.precond.pdiag, e)).max())
        else:
            pb.J_raw = 0.0
        ef = float(np.abs(r[s[3]]).max()) / n if pb.nf else 0.0
        if pb.has_phi and pb.nh:
            ef = max(ef, float(np.abs(r[s[5]]).max()) / pb.nv)
        merit = max(float(r @ Mr), 0.0) / n
        return eu, ej, ef, merit

    def reaction_stress(self, R):
        """(n_voxels, 3, 3): each body's reaction stress, -sum over its nodes of R_u X^T, spread evenly
        over the voxels inside it (what the voxel stresses lack for their cell mean to be the
        macroscopic stress; the stress distribution inside a rigid body is not resolved)."""
        pb = self.pb
        out = np.zeros((pb.nv, 3, 3))
        if not self.n_bodies:
            return out
        ru = R[pb.slices[0]].reshape(3, -1)
        for c in range(self.n_bodies):
            at = self.cid == c
            vox = self.voxel_body == c
            if vox.any():
                out[vox] = -(ru[:, self.nodes[at]] @ self.X[at]) / vox.sum()
        return out

    # -- exact coarse space -------------------------------------------------
    def balanced_preconditioner(self, M=None):
        """The balancing preconditioner (I - Q A) M (I - A Q) + Q on the rigid space, with
        Q = R^T Ec^-1 R the exact solve on the 6 N_p rigid unknowns (Ec: the (t, w) block of
        Z^T A Z, 6 N_p operator applications and a dense Cholesky factor). M defaults to B0."""
        from scipy.linalg import cho_factor, cho_solve
        M = self.metric if M is None else M
        s = self.sl
        nq = 6 * self.n_bodies
        if not nq:
            return M
        cols = np.zeros((self.size, nq))
        e = np.zeros(self.size)
        for j in range(nq):
            e[s[1].start + j] = 1.0
            cols[:, j] = self.apply(e)
            e[s[1].start + j] = 0.0
        cols[s[1].stop:] = 0.0  # the displacement block only: Ec stays SPD in the saddle point
        Ec = cols[s[1]]
        cho = cho_factor(0.5 * (Ec + Ec.T))

        def apply(r):
            a = cho_solve(cho, r[s[1]])
            z = M(r - cols @ a)
            z[s[1]] -= cho_solve(cho, cols.T @ z)
            z[s[1]] += a
            return z
        return apply
