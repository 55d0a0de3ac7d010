"""Partial-volume (composite-voxel) phase maps for the one-phase-per-voxel solver.

The FFT solver assigns exactly one material to every voxel. A centre-sampled
phase map therefore rounds every voxel cut by a particle surface to 0 or 1,
so the particle volume jumps with the grid and the interface is a staircase.
This module keeps the solver untouched and instead adds a few *interface
phases*: the sub-voxel particle fraction ``f`` of every voxel (from
:func:`sphere_volume_fractions`) is binned, and each bin becomes its own phase
id whose material is a mix of the matrix and particle materials at the bin's
fraction.

Phase ids of the returned map::

    0            matrix           (f == 0, no sub-sample inside a particle)
    1            particle         (f == 1, every sub-sample inside)
    2 .. bins+1  interface bin k  (0 < f < 1, k = min(floor(f * bins), bins - 1))

i.e. ``bins`` equal-width bins of ``(0, 1)``; together with the two pure phases
the ``bins + 2`` ids cover every fraction in ``[0, 1]``.

Representative fraction of a bin (``fraction=``):

* ``"mean"`` (default): the mean ``f`` of the voxels in the bin, so the
  fraction-weighted particle volume ``sum_k f_k N_k h^3`` equals the sub-sampled
  volume exactly (only the sub-sampling error O(1/subvoxel^2) per cut voxel is
  left); the materials then depend on the realisation.
* ``"midpoint"``: the bin centre ``(k + 1/2) / bins``; the materials depend only
  on ``bins`` and ``rule``, so one materials list serves a whole ensemble of
  random RVEs; the volume error is a rounding of each cut voxel by at most
  half a bin, which averages out over many voxels.

Mixing rules (``rule=``), applied to the shear modulus ``mu`` of the two
incompressible neo-Hookean phases at particle fraction ``f``::

    "voigt"      mu = (1 - f) mu_m + f mu_p              (arithmetic; upper bound)
    "reuss"      mu = 1 / ((1 - f) / mu_m + f / mu_p)    (harmonic; lower bound)
    "geometric"  mu = mu_m^(1 - f) mu_p^f                (log-linear, between the two)

The same rule mixes the relative permeability ``1 + chi`` (``chi = mu_r - 1``)
and, for compressible phases, the bulk modulus ``kappa``. Quantities that are
additive over volume are mixed linearly whatever the rule: the saturation
induction ``mu0_ms`` (a magnetic moment per volume) and a viscous branch
(``mu_v`` and the viscosity ``tau_v`` of branches in parallel). A voxel is
isotropic after mixing: the rule cannot represent the direction of the
interface inside the voxel (a laminate voxel is Voigt along and Reuss across
the interface), which is the price of keeping the solver's one-material-per-
voxel model.

Whether any of this buys accuracy per unit of time is measured in
``bench/partial_volume.py`` (report in ``bench/ENSEMBLE.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..materials.material import Material
from .voxelize import _MAX_PHASE_ID, sphere_volume_fractions

if TYPE_CHECKING:  # for the annotations only: rve.py imports this module
    from .rve import RVE

__all__ = ["PartialVolume", "partial_volume", "mix_modulus", "MIXING_RULES", "VOXELISATIONS", "AUTO_PARTIAL_VOLUME",
           "RESOLVED_GAP_VOXELS", "choose_voxelisation", "closest_gap_voxels", "represented_fraction", "voxelised"]

MIXING_RULES = ("voigt", "reuss", "geometric")
_FRACTIONS = ("mean", "midpoint")


def mix_modulus(a: float, b: float, f, rule: str):
    """Modulus of a voxel holding volume fraction ``f`` of ``b`` in ``a`` under ``rule``.

    ``a`` is the matrix value, ``b`` the particle value; ``f`` may be an array.
    """
    f = np.asarray(f, dtype=float)
    if rule == "voigt":
        out = (1.0 - f) * a + f * b
    elif rule == "reuss":
        out = 1.0 / ((1.0 - f) / a + f / b)
    elif rule == "geometric":
        out = a ** (1.0 - f) * b ** f
    else:
        raise ValueError(f"unknown mixing rule {rule!r}; choose one of {MIXING_RULES}")
    return out if out.ndim else float(out)


def _check_bins(bins) -> int:
    if isinstance(bins, bool) or not isinstance(bins, (int, np.integer)) or int(bins) < 1:
        raise ValueError(f"bins must be an integer >= 1, got {bins!r}")
    bins = int(bins)
    if bins + 1 > _MAX_PHASE_ID:
        raise ValueError(f"bins must be <= {_MAX_PHASE_ID - 1} (phase ids are int8), got {bins}")
    return bins


@dataclass(eq=False)
class PartialVolume:
    """A partial-volume voxelisation: phase map with interface bins plus a materials builder.

    Attributes
    ----------
    rve : RVE
        Same cell, centres and radii as the source; ``phase`` holds ids 0 (matrix),
        1 (particle) and ``2 .. bins + 1`` (interface bins). Pass it to
        :func:`fftmre.solve` / :func:`fftmre.solve_magnetic` together with
        :meth:`materials`.
    fractions : (n1, n2, n3) float ndarray
        Sub-sampled particle fraction of every voxel, in [0, 1].
    bins : int
        Number of interface bins.
    rule : str
        Mixing rule, one of :data:`MIXING_RULES`.
    bin_edges : (bins + 1,) ndarray
        ``linspace(0, 1, bins + 1)``: bin ``k`` holds ``edges[k] <= f < edges[k + 1]``
        (the last one also ``f`` just below 1), always with ``0 < f < 1``.
    phase_fraction : (bins + 2,) ndarray
        Particle fraction represented by every phase id: ``[0, 1, f_1, ..., f_bins]``.
    counts : (bins + 2,) int ndarray
        Voxels per phase id.
    """

    rve: RVE
    fractions: np.ndarray
    bins: int
    rule: str
    bin_edges: np.ndarray
    phase_fraction: np.ndarray
    counts: np.ndarray
    info: dict = field(default_factory=dict)

    @property
    def n_phases(self) -> int:
        return self.bins + 2

    @property
    def particle_volume(self) -> float:
        """Fraction-weighted particle volume ``sum_id phase_fraction[id] N_id h^3`` (m^3)."""
        return float(self.counts @ self.phase_fraction) * float(np.prod(self.rve.voxel_size))

    @property
    def volume_fraction(self) -> float:
        """Fraction-weighted particle volume fraction (compare ``rve.volume_fraction``,
        which counts every non-matrix voxel as a whole particle voxel)."""
        return self.particle_volume / self.rve.volume

    def materials(self, matrix, particle) -> list:
        """Materials list indexed by phase id: ``[matrix, particle, mix(f_1), ..., mix(f_bins)]``.

        Both must be neo-Hookean, both incompressible or both compressible (the mixing of an
        incompressible with a compressible phase is not defined here). See the module docstring
        for what is mixed how.
        """
        for what, m in (("matrix", matrix), ("particle", particle)):
            if not isinstance(m, Material):
                raise TypeError(f"{what} must be an fftmre.Material, got {type(m).__name__}")
        why = mixable(matrix, particle)
        if why:
            raise ValueError(f"partial-volume mixing needs neo-Hookean phases, both incompressible or both "
                             f"compressible: {why}")
        out = [matrix, particle]
        for k in range(self.bins):
            f = float(self.phase_fraction[2 + k])
            mu_r = mix_modulus(1.0 + matrix.chi, 1.0 + particle.chi, f, self.rule)
            chi = max(mu_r - 1.0, 0.0)
            kw = dict(mu=mix_modulus(matrix.mu, particle.mu, f, self.rule), chi=chi,
                      # saturation is a moment per volume: linear in f, and kept > 0 when chi > 0
                      mu0_ms=((1.0 - f) * matrix.mu0_ms + f * particle.mu0_ms) if chi > 0 else 0.0,
                      name=f"interface {k + 1}/{self.bins} (f = {f:.3f}, {self.rule})")
            # branches in parallel: modulus and viscosity add with the volume weights
            mu_v = (1.0 - f) * matrix.mu_v + f * particle.mu_v
            if mu_v > 0:
                kw.update(mu_v=mu_v, tau_v=(1.0 - f) * (matrix.tau_v if matrix.mu_v > 0 else 0.0)
                          + f * (particle.tau_v if particle.mu_v > 0 else 0.0))
            if not matrix.incompressible:
                kw["kappa"] = mix_modulus(matrix.kappa, particle.kappa, f, self.rule)
            out.append(Material(**kw))
        return out

    def __repr__(self) -> str:
        return (f"PartialVolume(shape={self.rve.shape}, bins={self.bins}, rule={self.rule!r}, "
                f"volume_fraction={self.volume_fraction:.4f}, "
                f"interface_voxels={int(self.counts[2:].sum())})")


def partial_volume(rve: RVE, bins: int = 4, rule: str = "geometric", subvoxel: int = 4,
                   fraction: str = "mean") -> PartialVolume:
    """Partial-volume voxelisation of a sphere RVE (see the module docstring for the rules).

    Parameters
    ----------
    rve : RVE
        Must carry the sphere ``centres`` and ``radii`` (lattices, random packings, chains);
        its phase map is not used, the spheres are re-voxelised.
    bins : int
        Number of interface phases (>= 1).
    rule : "voigt" | "reuss" | "geometric"
        Mixing rule of the moduli at the bin's fraction.
    subvoxel : int
        Sub-samples per voxel edge for the fractions (``subvoxel**3`` per voxel).
    fraction : "mean" | "midpoint"
        Representative fraction of a bin.

    Returns
    -------
    PartialVolume
    """
    bins = _check_bins(bins)
    if rule not in MIXING_RULES:
        raise ValueError(f"unknown mixing rule {rule!r}; choose one of {MIXING_RULES}")
    if fraction not in _FRACTIONS:
        raise ValueError(f"fraction must be one of {_FRACTIONS}, got {fraction!r}")
    # an RVE (rve.py, which offers this as RVE.with_partial_volume), by its attributes
    if not all(hasattr(rve, a) for a in ("phase", "size", "centres", "radii", "info", "shape")):
        raise TypeError(f"rve must be an fftmre RVE, got {type(rve).__name__}")
    if len(rve.radii) == 0:
        raise ValueError("partial-volume voxelisation needs an RVE made of spheres (centres and radii); "
                         "this one has none (a laminate or a plain phase map)")
    frac = sphere_volume_fractions(rve.shape, rve.size, rve.centres, rve.radii, subvoxel=subvoxel)
    edges = np.linspace(0.0, 1.0, bins + 1)
    cut = (frac > 0.0) & (frac < 1.0)
    k = np.minimum((frac * bins).astype(np.int64), bins - 1)
    phase = np.where(frac >= 1.0, 1, 0).astype(np.int8)
    phase[cut] = (2 + k[cut]).astype(np.int8)
    counts = np.bincount(phase.ravel().astype(np.intp), minlength=bins + 2)
    rep = np.empty(bins + 2)
    rep[0], rep[1] = 0.0, 1.0
    mid = 0.5 * (edges[:-1] + edges[1:])
    if fraction == "mean":
        sums = np.bincount(phase.ravel().astype(np.intp), weights=frac.ravel(), minlength=bins + 2)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = sums[2:] / counts[2:]
        # an empty bin gets its midpoint: it is never used but keeps the list well defined
        rep[2:] = np.where(counts[2:] > 0, mean, mid)
    else:
        rep[2:] = mid
    info = dict(rve.info)
    info.update(partial_volume=dict(bins=bins, rule=rule, subvoxel=int(subvoxel), fraction=fraction))
    out_rve = type(rve)(phase=phase, size=rve.size, centres=rve.centres.copy(), radii=rve.radii.copy(), info=info)
    exact = float(np.sum(4.0 / 3.0 * math.pi * rve.radii ** 3))
    return PartialVolume(rve=out_rve, fractions=frac, bins=bins, rule=rule, bin_edges=edges,
                         phase_fraction=rep, counts=counts,
                         info=dict(exact_particle_volume=exact, subvoxel=int(subvoxel), fraction=fraction))


# ------------------------------------------------------------------- the default of a scene

#: ways to voxelise a sphere RVE: decided from the geometry, centre-sampled, or partial volume
VOXELISATIONS = ("auto", "centre", "partial_volume")
#: the partial-volume voxelisation ``"auto"`` chooses: Reuss bins are matrix-like unless almost all
#: particle, so no two bodies weld across a sub-voxel gap; midpoint fractions give every
#: realisation of an ensemble the same materials (bench/studies/SUBVOXEL_GAPS.md, section 5)
AUTO_PARTIAL_VOLUME = dict(bins=4, rule="reuss", fraction="midpoint", subvoxel=4)
#: ``"auto"`` keeps centre sampling only where every surface gap is at least this many voxels
#: (the resolution at which the centre-sampled answer is within a few per cent of the
#: partial-volume one on the paper's random RVE, SUBVOXEL_GAPS.md)
RESOLVED_GAP_VOXELS = 2.0


def represented_fraction(rve) -> float:
    """Particle volume fraction a phase map stands for: 1 per particle voxel and, in a partial-volume
    map (``rve.info["partial_volume"]``), each interface bin's midpoint fraction per voxel (exact for
    ``fraction="midpoint"``; :attr:`PartialVolume.volume_fraction` is exact for either)."""
    phase = np.asarray(getattr(rve, "phase", rve))
    if not phase.size:
        return math.nan
    pv = (getattr(rve, "info", None) or {}).get("partial_volume")
    if not pv:
        return float(np.count_nonzero(phase) / phase.size)
    bins = int(pv["bins"])
    weight = np.concatenate([[0.0, 1.0], (np.arange(bins) + 0.5) / bins])
    counts = np.bincount(phase.ravel().astype(np.intp), minlength=bins + 2)[:bins + 2]
    return float(counts @ weight / phase.size)


def closest_gap_voxels(rve) -> float | None:
    """Smallest surface gap between two spheres of ``rve`` (periodic images included), in voxels
    of its coarsest direction; None without at least two spheres (or one and its images)."""
    from .contact import closest_gap

    if len(getattr(rve, "radii", ())) == 0:
        return None
    gap = closest_gap(rve.centres, rve.radii, rve.size, np.eye(3))
    if gap is None:
        return None
    return float(gap) / float(np.max(rve.voxel_size))


def mixable(matrix, particle) -> str:
    """Why ``matrix`` and ``particle`` cannot be mixed in partial-volume voxels ("" if they can)."""
    for what, m in (("matrix", matrix), ("particle", particle)):
        if not isinstance(m, Material) or m.law != "neohooke":
            return f"the {what} is not a neo-Hookean fftmre.Material (law {getattr(m, 'law', None)!r})"
    if matrix.incompressible != particle.incompressible:
        return "one phase is incompressible and the other is not"
    return ""


def choose_voxelisation(rve, matrix, particle, voxelisation: str = "auto",
                        gap_bound: float | None = None) -> tuple[str, str]:
    """The voxelisation a sphere RVE gets, and why: ``("centre" | "partial_volume", reason)``.

    ``"auto"`` chooses partial volume (:data:`AUTO_PARTIAL_VOLUME`) when two particle surfaces
    come closer than :data:`RESOLVED_GAP_VOXELS` voxels and the two materials can be mixed, else
    centre sampling. ``gap_bound`` (m), when given, is a guaranteed lower bound of the gap used in
    place of the drawn one (a random ensemble's ``min_gap * r``, so that every realisation gets
    the same voxelisation). ``"partial_volume"`` raises ``ValueError`` where it cannot apply.
    """
    if voxelisation not in VOXELISATIONS:
        raise ValueError(f"unknown voxelisation {voxelisation!r}; use one of {', '.join(VOXELISATIONS)}")
    if voxelisation == "centre":
        return "centre", "centre-sampled voxels (asked for)"
    spheres = len(getattr(rve, "radii", ())) > 0
    why_not = "" if spheres else "the RVE has no spheres"
    why_not = why_not or mixable(matrix, particle)
    if voxelisation == "partial_volume":
        if why_not:
            raise ValueError(f"partial-volume voxels cannot be used here: {why_not}")
        return "partial_volume", "partial-volume voxels (asked for)"
    if why_not:
        return "centre", f"centre-sampled voxels ({why_not})"
    gap = closest_gap_voxels(rve)
    if gap_bound is not None:
        bound = float(gap_bound) / float(np.max(rve.voxel_size))
        gap = bound if gap is None else min(gap, bound)
    if gap is None or gap >= RESOLVED_GAP_VOXELS:
        return "centre", ("centre-sampled voxels (a single sphere)" if gap is None else
                          f"centre-sampled voxels (closest surfaces {gap:.2f} voxels apart, resolved)")
    p = AUTO_PARTIAL_VOLUME
    return "partial_volume", (f"partial-volume voxels, {p['bins']} {p['rule'].capitalize()} bins (closest "
                              f"surfaces {gap:.2f} voxel apart, under the {RESOLVED_GAP_VOXELS:g} voxels "
                              "centre sampling resolves)")


def voxelised(rve, voxelisation: str):
    """``rve`` as the solver gets it under a decided voxelisation (``"centre"``: itself;
    ``"partial_volume"``: :func:`partial_volume` with :data:`AUTO_PARTIAL_VOLUME`). Returns
    ``(rve, PartialVolume or None)``."""
    if voxelisation == "centre":
        return rve, None
    if voxelisation != "partial_volume":
        raise ValueError(f"voxelisation must be decided ('centre' or 'partial_volume'), got {voxelisation!r}")
    pv = partial_volume(rve, **AUTO_PARTIAL_VOLUME)
    return pv.rve, pv
