"""The interface every discretization implements."""
from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def weighted_mean(X, w):
    """<X> = (1/N) sum_e sum_q w_q X[e, q] for X (N, nq, 3, 3)."""
    out = np.zeros((3, 3))
    N, nq = X.shape[0], X.shape[1]
    for e in range(N):
        for q in range(nq):
            for i in range(3):
                for j in range(3):
                    out[i, j] += w[q] * X[e, q, i, j]
    return out / N


class Discretization:
    """Gradient at quadrature points and its weighted transpose on a :class:`~fftmre.grid.Grid`.

    Attributes
    ----------
    nq : int
        Quadrature points per voxel.
    weights : (nq,) array
        Quadrature weights, summing to one (a voxel average).
    """

    name = "base"
    nq = 1
    weights = np.ones(1)

    # -- capabilities: what a scheme offers beyond the gradient; the solver asks for these, never
    # for a scheme's name. The defaults say "not offered".
    fused = False  # has fused_apply: the mechanical tangent applied in one pass over the voxels
    fused_at_displacement = False  # fused_apply takes the linearization point (u, Fbar) rather than F
    fused_coupled = False  # has fused_coupled_apply: the coupled (field) tangent in one pass, at (u, Fbar, phi, Hbar)
    closed_form_reference = False  # the isotropic reference medium's inverse has a closed form
    fft_components = (1, 3, 9)  # field components the preconditioners transform (FFT plans to prepare)
    rigid_bodies = None  # or a method: problem -> the stiff clusters as exact rigid bodies (docs/physics.md section 9.3)

    def rigid_clusters(self, voxel_modulus):
        """The stiff clusters of a rest modulus ratio map (n1, n2, n3) on this scheme's nodes, which
        the line search rotates finitely and the particle split and the rigid bodies are built on;
        None: the scheme has no nodes to cluster (or there is no stiff cluster)."""
        return None

    def particle_split(self, clusters, voxel_modulus):
        """The particle split of the displacement preconditioner (docs/physics.md section 9.2) on
        ``clusters`` (from :meth:`rigid_clusters`)."""
        raise NotImplementedError(f"the {self.name!r} discretization has no particle split")

    def has_spurious_pressures(self):
        """Whether one pressure per voxel has modes the discrete divergence cannot see, which
        :meth:`pressure_filter` removes (docs/physics.md section 4.6)."""
        return False

    def pressure_filter(self, clusters=None):
        """The filter of the spurious pressure modes (only where :meth:`has_spurious_pressures`)."""
        raise NotImplementedError(f"the {self.name!r} discretization has no spurious pressure filter")

    #: the factory of the scheme's pressure-jump stabilisation term, ``pressure_jumps(model, delta,
    #: clusters)`` (docs/physics.md section 4.7), or None where its pressures need none
    pressure_jumps = None

    def __init__(self, grid):
        self.grid = grid

    @property
    def n_points(self):
        return self.grid.n_voxels * self.nq

    def symbols(self):
        """Gradient symbols D (nq, 3, *cshape), complex, in 1/m: grad u at q = IFFT(D_q[j] u_hat[i])."""
        raise NotImplementedError

    def gradient(self, u, out):
        """Write grad u at quadrature points: u (c, n1, n2, n3) -> out (n_voxels, nq, c, 3)."""
        raise NotImplementedError

    def divergence(self, P, out):
        """Weighted transpose of :meth:`gradient`: P (n_voxels, nq, c, 3) -> out (c, n1, n2, n3).

        Defined by sum(out * du) == sum_e sum_q w_q P[e, q] : (grad du)[e, q] for every du,
        i.e. the gradient of the voxel-summed energy with respect to the nodal field.
        """
        raise NotImplementedError

    def mean(self, X):
        """Cell average of a tensor field at quadrature points, (N, nq, 3, 3) -> (3, 3)."""
        return weighted_mean(X, self.weights)

    def divergence_symbol(self):
        """B(k) = sum_q w_q D_q (3, *cshape): the symbol of the voxel-mean divergence."""
        D = self.symbols()
        return np.tensordot(self.weights, D, axes=(0, 0))
