"""Where a load would bring near-rigid particles into contact, if they moved with the cell.

A near-rigid particle cannot shorten, so the matrix between two of them must flow out sideways as
the load closes their gap; once the gap, moved affinely with the macroscopic deformation gradient,
would have to be negative, only the particles' own deformation (at their stiffness) can carry the
load. A solve then stops with a near-singular Newton system however small its increments. The
estimate is affine: a lattice that buckles or a cluster that rotates can slip past it, so it
warns, it does not forbid.
"""
from __future__ import annotations

import numpy as np

# particles at least this much stiffer than the matrix count as rigid at the scale of a contact
# (the stiffness cap costs 7.5e-4 relative stress at 1e4 against 8e7, bench/CORE.md)
CONTACT_CONTRAST = 1e4


class ContactWarning(UserWarning):
    """The load would bring near-rigid particles into contact (affine estimate)."""


_SHIFTS = np.array([(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)], float)


def candidate_pairs(centres, radii, size, reach):
    """Centre-to-centre vectors (reference, m) and contact distances r_i + r_j of every pair of
    particles, periodic images (a particle's own included) among them, closer than ``reach`` times
    their contact distance."""
    from scipy.spatial import cKDTree
    c = np.asarray(centres, float)
    r = np.asarray(radii, float)
    L = np.asarray(size, float)
    if c.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros(0)
    tree = cKDTree(np.mod(c, L), boxsize=L)
    pairs = tree.query_pairs(reach * 2.0 * float(r.max()), output_type="ndarray")
    i = np.r_[pairs[:, 0], np.arange(len(c))]
    j = np.r_[pairs[:, 1], np.arange(len(c))]
    d = (c[j] - c[i])[:, None, :] + _SHIFTS[None, :, :] * L  # every image: a strong load reorders them
    s = np.repeat((r[i] + r[j])[:, None], len(_SHIFTS), axis=1)
    d, s = d.reshape(-1, 3), s.reshape(-1)
    dist = np.linalg.norm(d, axis=1)
    keep = (dist > 1e-12 * L.max()) & (dist < reach * s)
    return d[keep], s[keep]


def contact_ratio(d, s, F):
    """min over pairs of |F d| / s: below 1, rigid particles moved affinely with F would overlap."""
    if len(s) == 0:
        return np.inf
    return float(np.min(np.linalg.norm(d @ np.asarray(F, float).T, axis=1) / s))


def pair_gap(d, s, F):
    """min over pairs of |F d| - s (m): the surface gap of the closest pair moved affinely with F."""
    if len(s) == 0:
        return np.inf
    return float(np.min(np.linalg.norm(d @ np.asarray(F, float).T, axis=1) - s))


def closest_gap(centres, radii, size, F):
    """Smallest surface gap (m) between two particles (periodic images included) whose centres
    moved affinely with F, or None without spheres. Negative: they would overlap."""
    centres = np.zeros((0, 3)) if centres is None else np.asarray(centres, float).reshape(-1, 3)
    if centres.shape[0] == 0:
        return None
    d, s = candidate_pairs(centres, radii, size, reach=2.0 / float(np.linalg.svd(F, compute_uv=False).min()))
    return pair_gap(d, s, F) if len(s) else None


def estimated_F(F_given, F_value):
    """The macroscopic deformation gradient an incompressible cell takes under a mixed load, for the
    affine estimate: prescribed components as given, free off-diagonal ones 0 and free diagonal ones
    sharing the volume change the prescribed ones leave (stress-free lateral faces of a symmetric
    cell), so that det F = 1."""
    given = np.asarray(F_given, bool)
    F = np.where(given, np.asarray(F_value, float), 0.0)
    diag_free = [k for k in range(3) if not given[k, k]]
    if diag_free:
        fixed = [k for k in range(3) if given[k, k]]
        prod = float(np.prod([F[k, k] for k in fixed])) if fixed else 1.0
        lat = abs(prod) ** (-1.0 / len(diag_free)) if prod != 0 else 1.0
        for k in diag_free:
            F[k, k] = lat
    return F


def first_contact(centres, radii, size, steps, materials):
    """(increment, ratio, F) of the first increment whose end state brings near-rigid particles into
    contact, moved affinely with :func:`estimated_F` (1-based over all steps), or None.

    centres (k, 3), radii (k,), size (3,): the particle geometry (m) of an RVE
    (``RVE.centres``, ``RVE.radii``, ``RVE.size``); materials by phase (0 = matrix). None as well
    when there are no spheres, the matrix is compressible (the lateral stretch is then unknown
    before solving) or no particle phase is CONTACT_CONTRAST times stiffer than the matrix.
    """
    centres = np.zeros((0, 3)) if centres is None else np.asarray(centres, float).reshape(-1, 3)
    if centres.shape[0] == 0 or len(materials) < 2 or not materials[0].incompressible:
        return None
    soft = materials[0].rest_modulus
    if not any(m.rest_modulus >= CONTACT_CONTRAST * soft for m in list(materials)[1:]):
        return None
    ends = []
    F_prev = np.eye(3)
    for step in steps:
        F_end = estimated_F(step.F_given, step.F_value)
        for i in range(1, step.increments + 1):
            ends.append(F_prev + (F_end - F_prev) * i / step.increments)
        F_prev = F_end
    if not ends:
        return None
    # a pair can only close if its gap shrinks by more than the load's largest compression
    smin = min(float(np.linalg.svd(F, compute_uv=False).min()) for F in ends)
    if not smin > 0:
        return None
    d, s = candidate_pairs(centres, radii, size, reach=1.0 / smin)
    for k, F in enumerate(ends, 1):
        ratio = contact_ratio(d, s, F)
        if ratio < 1.0:
            return k, ratio, F
    return None


def describe_F(F):
    """'diag(a, b, c)' or a nested list, 3 decimals: the estimated Fbar of a contact message."""
    F = np.asarray(F, float)
    if np.allclose(F, np.diag(np.diag(F)), atol=5e-4):
        return "diag(" + ", ".join(f"{v:.3f}" for v in np.diag(F)) + ")"
    return "[" + ", ".join("[" + ", ".join(f"{v:.3f}" for v in row) + "]" for row in F) + "]"


def contact_message(increment, ratio, F):
    """The sentence a warning or an error gives for :func:`first_contact`'s answer."""
    return (f"the load brings near-rigid particles into contact at increment {increment}: moved affinely with "
            f"Fbar ~ {describe_F(F)} (incompressible, stress-free lateral faces) the closest pair would sit at "
            f"{ratio:.3f} of its contact distance, leaving no matrix between them to carry the strain at J = 1")
