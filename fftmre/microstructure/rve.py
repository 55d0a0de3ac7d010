"""Periodic voxel representative volume elements (RVEs).

An :class:`RVE` is the hand-over object between the microstructure
generators of fftmre and the FFT solver: a phase map on a regular periodic
grid plus, where the geometry is made of spheres, the exact particle centres
and radii so that users can re-voxelise, rotate or post-process the
continuum geometry.

Geometry convention used throughout :mod:`fftmre.microstructure`: the cell
is the box ``[0, L1) x [0, L2) x [0, L3)`` (metres), voxel ``(i, j, k)`` has
its centre at ``((i + 0.5) h1, (j + 0.5) h2, (k + 0.5) h3)`` with
``h = L / shape``, and everything is periodic with period ``L`` along each
axis.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from numbers import Integral, Real

import numpy as np

from .partial_volume import partial_volume
from .voxelize import _MAX_PHASE_ID, _cell_size, _grid_shape  # noqa: F401 - the generators import them from here

__all__ = [
    "RVE",
    "rotation90_matrix",
    "VoxelFractionWarning",
]

# Relative deviation between requested and voxelised fraction above which the
# generators warn: beyond this the grid is usually too coarse for the solver
# result to be meaningful for the requested microstructure.
FRACTION_WARN_RTOL = 0.10


class VoxelFractionWarning(UserWarning):
    """The voxelised volume fraction differs notably from the requested one."""


class UnresolvedGapWarning(UserWarning):
    """Two particles are closer than one voxel: the grid does not resolve the matrix between them."""


# --------------------------------------------------------------------------
# small validation helpers shared by the generator modules
# --------------------------------------------------------------------------


def _cube_edge(size) -> float:
    """Validate the edge of a cubic cell (m)."""
    if isinstance(size, bool) or not isinstance(size, (Real, np.floating, np.integer)):
        raise ValueError(
            f"size must be a single positive number (edge of the cubic cell, m), got {size!r}"
        )
    a = float(size)
    if not (math.isfinite(a) and a > 0.0):
        raise ValueError(f"size (edge of the cubic cell) must be positive and finite, got {a}")
    return a


def _check_fraction(volume_fraction) -> float:
    """Validate a requested volume fraction, which must lie in (0, 1)."""
    try:
        c = float(volume_fraction)
    except (TypeError, ValueError):
        raise ValueError(f"volume_fraction must be a number, got {volume_fraction!r}") from None
    if not (0.0 < c < 1.0):
        raise ValueError(f"volume_fraction must lie in (0, 1), got {c}")
    return c


def _check_diameter(radius: float, shape, size) -> None:
    """Refuse particles whose diameter spans fewer than 2 voxels.

    Below two voxels a sphere degenerates into a handful of voxels whose
    shape and volume have little to do with the sphere, so FFT results on
    such a grid would silently describe a different microstructure.
    """
    h = max(L / m for L, m in zip(size, shape))
    d_vox = 2.0 * radius / h
    if d_vox < 2.0:
        need = max(math.ceil(L / radius) for L in size)
        raise ValueError(
            "grid too coarse to represent a particle: diameter "
            f"{d_vox:.3g} voxels, need >= 2; use n >= {need}"
        )


def _warn_fraction(requested: float, achieved: float, what: str) -> None:
    """Warn if the voxelised fraction misses the request by > 10 % relative."""
    rel = abs(achieved - requested) / requested
    if rel > FRACTION_WARN_RTOL:
        warnings.warn(
            f"{what}: voxelised volume fraction {achieved:.4g} differs from the "
            f"requested {requested:.4g} by {100 * rel:.1f} % (> "
            f"{100 * FRACTION_WARN_RTOL:.0f} %); refine the grid",
            VoxelFractionWarning,
            stacklevel=3,
        )


def _validate_phase(array, *, copy: bool) -> np.ndarray:
    """Check a phase map and return it as a C-contiguous int8 array."""
    arr = np.asarray(array)
    if arr.ndim != 3:
        raise ValueError(f"phase map must be 3-D, got {arr.ndim}-D array of shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"phase map must be non-empty, got shape {arr.shape}")
    if arr.dtype.kind == "b":
        # A boolean mask is an unambiguous two-phase map (True = particle).
        arr = arr.astype(np.int8)
    elif arr.dtype.kind not in "iu":
        hint = ""
        if arr.dtype.kind == "f" and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr)):
            hint = "; the values are integral, convert with .astype(np.int8)"
        raise ValueError(f"phase map must have an integer dtype, got {arr.dtype}{hint}")
    lo, hi = int(arr.min()), int(arr.max())
    if lo < 0:
        raise ValueError(f"phase ids must be >= 0, found {lo}")
    if hi > _MAX_PHASE_ID:
        raise ValueError(f"phase ids must be <= {_MAX_PHASE_ID} (stored as int8), found {hi}")
    if copy:
        return np.ascontiguousarray(arr, dtype=np.int8).copy()
    return np.ascontiguousarray(arr, dtype=np.int8)


# --------------------------------------------------------------------------
# rotations
# --------------------------------------------------------------------------

# Plane (p, q) in which a positive (right-handed) quarter turn about `axis`
# carries e_p onto e_q; np.rot90(..., axes=(p, q)) turns the array the same way.
_ROT_PLANE = {0: (1, 2), 1: (2, 0), 2: (0, 1)}


def _check_axis(axis) -> int:
    if isinstance(axis, bool) or not isinstance(axis, (Integral, np.integer)) or int(axis) not in (0, 1, 2):
        raise ValueError(f"axis must be 0, 1 or 2, got {axis!r}")
    return int(axis)


def rotation90_matrix(axis: int, k: int = 1) -> np.ndarray:
    """Rotation matrix of ``k`` right-handed quarter turns about ``axis``.

    The convention is the one of :meth:`RVE.rotated90`: a material point at
    position ``x`` (m) of the original cell is found at ``R @ x`` (modulo the
    rotated cell size) in the rotated cell, a vector ``v`` becomes ``R @ v``
    and a second-order tensor ``T`` (e.g. an effective permeability or a
    macroscopic stretch) becomes ``R @ T @ R.T``. A positive turn about axis
    2 carries e0 onto e1 (about 0: e1 -> e2, about 1: e2 -> e0).

    Parameters
    ----------
    axis : int
        Rotation axis, 0, 1 or 2.
    k : int
        Number of quarter turns; negative values turn backwards.

    Returns
    -------
    (3, 3) float ndarray with entries in {-1, 0, 1}, orthogonal, det = +1.
    """
    axis = _check_axis(axis)
    p, q = _ROT_PLANE[axis]
    r1 = np.zeros((3, 3))
    r1[axis, axis] = 1.0
    r1[q, p] = 1.0
    r1[p, q] = -1.0
    return np.linalg.matrix_power(r1, int(k) % 4)


# --------------------------------------------------------------------------
# the RVE container
# --------------------------------------------------------------------------


@dataclass(eq=False)
class RVE:
    """Periodic voxel RVE.

    Attributes
    ----------
    phase : (n1, n2, n3) int8 ndarray
        Phase id per voxel: 0 = matrix, 1 = particles; further ids >= 0 are
        allowed for multi-phase maps.
    size : tuple of 3 floats
        Physical edge lengths ``(L1, L2, L3)`` of the periodic cell (m).
    centres : (k, 3) float ndarray
        Particle centres (m), in ``[0, L)``; empty for laminates and plain
        phase maps.
    radii : (k,) float ndarray
        Particle radii (m).
    info : dict
        Generator metadata (requested fraction, seed, ...), for provenance.
    """

    phase: np.ndarray
    size: tuple = (1.0, 1.0, 1.0)
    centres: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    radii: np.ndarray = field(default_factory=lambda: np.zeros(0))
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.phase = _validate_phase(self.phase, copy=False)
        self.size = _cell_size(self.size)
        c = np.asarray(self.centres, dtype=float)
        if c.size == 0:
            c = np.zeros((0, 3))
        r = np.asarray(self.radii, dtype=float).reshape(-1)
        if c.ndim != 2 or c.shape[1] != 3:
            raise ValueError(f"centres must have shape (k, 3), got {c.shape}")
        if r.shape[0] != c.shape[0]:
            raise ValueError(
                f"radii must have one entry per centre: {r.shape[0]} radii for {c.shape[0]} centres"
            )
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(r))):
            raise ValueError("centres and radii must be finite")
        if np.any(r < 0):
            raise ValueError("radii must be >= 0")
        self.centres = c
        self.radii = r
        self.info = dict(self.info)

    # ---- construction -----------------------------------------------------

    @classmethod
    def from_phase_map(cls, array, size=None) -> "RVE":
        """Build an RVE from an existing voxel phase map.

        Parameters
        ----------
        array : array_like, 3-D, integer (or boolean) dtype
            Phase ids per voxel, all in ``[0, 127]``. The data are copied.
        size : float or 3 floats, optional
            Physical cell edge lengths (m); default ``(1, 1, 1)``.

        Raises
        ------
        ValueError
            If the array is not 3-D, is empty, has a non-integer dtype or
            contains ids outside ``[0, 127]``; the message names the problem.
        """
        phase = _validate_phase(array, copy=True)
        return cls(phase=phase, size=_cell_size(size), info={"generator": "from_phase_map"})

    # ---- derived quantities ------------------------------------------------

    @property
    def shape(self) -> tuple[int, int, int]:
        """Grid shape ``(n1, n2, n3)``."""
        return tuple(int(s) for s in self.phase.shape)  # type: ignore[return-value]

    @property
    def n_voxels(self) -> int:
        """Total number of voxels."""
        return int(self.phase.size)

    @property
    def voxel_size(self) -> tuple[float, float, float]:
        """Voxel edge lengths ``size / shape`` (m)."""
        return tuple(L / n for L, n in zip(self.size, self.shape))  # type: ignore[return-value]

    @property
    def volume(self) -> float:
        """Cell volume (m^3)."""
        return float(np.prod(self.size))

    @property
    def volume_fraction(self) -> float:
        """Voxelised volume fraction of all non-matrix phases (phase != 0)."""
        return np.count_nonzero(self.phase) / self.n_voxels

    @property
    def phase_fractions(self) -> dict[int, float]:
        """Voxelised volume fraction of every phase id present."""
        counts = np.bincount(self.phase.reshape(-1).astype(np.intp))
        return {int(i): c / self.n_voxels for i, c in enumerate(counts) if c > 0}

    @property
    def particle_volume_fraction(self) -> float:
        """Continuum volume fraction of the stored spheres (overlaps not removed)."""
        return float(np.sum(4.0 / 3.0 * np.pi * self.radii**3) / self.volume)

    # ---- transformations --------------------------------------------------

    def rotated90(self, axis: int, k: int = 1) -> "RVE":
        """Return the RVE turned by ``k`` right-handed quarter turns about ``axis``.

        The phase map is turned with ``np.rot90`` in the plane normal to
        ``axis``, the cell size is permuted accordingly and the centres are
        mapped with ``R = rotation90_matrix(axis, k)`` and wrapped into the
        rotated cell. Because the rotated voxel centres coincide with the
        original ones, re-voxelising the rotated centres reproduces the
        rotated phase map. Tensors computed on the original RVE transform as
        ``R @ T @ R.T`` to the rotated one.
        """
        axis = _check_axis(axis)
        R = rotation90_matrix(axis, k)
        phase = np.ascontiguousarray(np.rot90(self.phase, int(k), axes=_ROT_PLANE[axis]))
        new_size = tuple(float(v) for v in np.abs(R) @ np.asarray(self.size))
        centres = self.centres @ R.T
        if centres.size:
            centres = np.mod(centres, np.asarray(new_size))
            # np.mod can return exactly L for tiny negative inputs.
            centres[centres >= np.asarray(new_size)] = 0.0
        info = dict(self.info)
        info["rotations"] = list(info.get("rotations", [])) + [(axis, int(k))]
        return RVE(phase=phase, size=new_size, centres=centres, radii=self.radii.copy(), info=info)

    def with_partial_volume(self, bins: int = 4, rule: str = "geometric", subvoxel: int = 4,
                            fraction: str = "mean"):
        """Partial-volume voxelisation of this sphere RVE: interface voxels get mixed phases.

        Returns a :class:`fftmre.microstructure.partial_volume.PartialVolume` whose ``rve`` is
        the phase map (ids 0 matrix, 1 particle, 2 .. bins + 1 interface bins) and whose
        ``materials(matrix, particle)`` builds the matching materials list. See
        :func:`fftmre.microstructure.partial_volume.partial_volume` for the rules.
        """
        return partial_volume(self, bins=bins, rule=rule, subvoxel=subvoxel, fraction=fraction)

    def __repr__(self) -> str:
        return (
            f"RVE(shape={self.shape}, size={self.size}, particles={len(self.radii)}, "
            f"volume_fraction={self.volume_fraction:.4f})"
        )
