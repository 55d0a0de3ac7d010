"""The physical cause of a stop, measured: particle gaps, contact, loss of stability.

A solve that cannot converge an increment even after its cut-backs stops with a
:class:`~fftmre.solver.errors.ConvergenceError`. Its numerical reason (:class:`~fftmre.solver.errors.Reason`)
says what the Newton-Krylov iteration met; this module says what in the physics brought it there,
with the quantity that shows it, so that the user can tell a contact, a buckling or a gap the grid
no longer resolves from a solver setting to change:

- ``"contact"``: near-rigid particles moved affinely with the macroscopic deformation would touch at
  the failing increment (no matrix left between them to carry the strain);
- ``"bifurcation"``: the tangent lost positive definiteness (negative curvature in CG) or an
  incremental shear compliance changed sign (the homogenized shear stiffness through zero);
- ``"gap_closing"``: the load is closing a particle gap that is now under one voxel, or that the failed
  attempt would close from a resolved gap at rest to below the two voxels centre-sampled voxels resolve
  (:data:`~fftmre.microstructure.RESOLVED_GAP_VOXELS`): a finer grid resolves it further;
- ``"unresolved_gap"``: particles closer than a voxel already at rest (the geometry, not the load);
- ``"wall_time"``: the wall-clock budget ran out;
- ``"numerical"``: none of these: a smaller increment, a looser tolerance or other solver settings
  are what to change. A load-controlled field ramp (a field and some prescribed stress) that stops
  so may instead have met states the field makes unstable, the magnetic pull-in of docs/physics.md
  section 7.5, which the failing attempts cannot show: its stop says so (``"limit_point_possible"``) and
  :func:`fftmre.pull_in.held_field_response` measures it.

:func:`particle_gap` is also what the hard-case bench reports per converged increment.
"""
from __future__ import annotations

import numpy as np

from ..microstructure.contact import candidate_pairs, contact_ratio, estimated_F, pair_gap
from ..microstructure.partial_volume import RESOLVED_GAP_VOXELS

__all__ = ["particle_gap", "extrapolated_F", "StabilityTrack", "shear_compliance_change", "bifurcation_from_history",
           "stop_cause", "CAUSES"]

CAUSES = ("contact", "bifurcation", "gap_closing", "unresolved_gap", "wall_time", "numerical")


def _list(a):
    return np.asarray(a, float).tolist()


def particle_gap(centres, radii, size, voxel, F, pairs=None):
    """The closest pair of spheres moved affinely with ``F``: {"gap_voxels": surface gap / voxel
    edge (negative: they would overlap), "contact_ratio": centre distance / (r_i + r_j) (below 1:
    overlap)}, or None without at least one pair of spheres (periodic images count).

    centres (k, 3), radii (k,), size (3,) and voxel (the smallest voxel edge) in m; F (3, 3).
    ``pairs``: the (d, s) of :func:`fftmre.microstructure.contact.candidate_pairs`, to reuse over
    many F (its reach must cover them).
    """
    if centres is None or np.asarray(centres).size == 0:
        return None
    F = np.asarray(F, float)
    if pairs is None:
        smin = float(np.linalg.svd(F, compute_uv=False).min())
        if not smin > 0:
            return None
        pairs = candidate_pairs(np.asarray(centres, float).reshape(-1, 3), radii, size, reach=2.0 / smin)
    d, s = pairs
    if len(s) == 0:
        return None
    return {"gap_voxels": float(pair_gap(d, s, F) / voxel), "contact_ratio": float(contact_ratio(d, s, F))}


def extrapolated_F(step, F_start, F_now, done, incompressible=True, at=1.0):
    """The macroscopic F at the fraction ``at`` of ``step`` (1: its end): its prescribed components
    on the step's straight load path, and the free ones extrapolated at the constant logarithmic
    strain rate that took the cell from the step's start ``F_start`` to the last converged ``F_now``
    at the fraction ``done`` of the step, F_start expm(at / done logm(F_start^-1 F_now)) (which keeps
    det F > 0 and an isochoric path isochoric, where a straight line through a strongly nonlinear
    response, a field-driven magnetostriction, would soon invert F). With nothing of the step done
    yet, the free components of an incompressible cell are :func:`estimated_F`'s (stress-free
    lateral faces), of a compressible one those of ``F_start``, both on a straight line."""
    from scipy.linalg import expm, logm

    given = np.asarray(step.F_given, bool)
    F_start, F_now = np.asarray(F_start, float), np.asarray(F_now, float)
    path = F_start + (np.asarray(step.F_value, float) - F_start) * at
    if done > 1e-12:
        L = np.real(logm(np.linalg.solve(F_start, F_now)))
        free = F_start @ np.real(expm(L * (at / done)))
    else:
        end = estimated_F(given, step.F_value) if incompressible else F_start
        free = F_start + (end - F_start) * at
    return np.where(given, path, free)


def shear_compliance_change(F_rows, P_rows, free=None):
    """Where an incremental shear compliance F_ij / P_ij changes sign along the history: the
    homogenized shear stiffness went through zero (the macroscopic buckling of particle columns
    under a small shear stress, the imperfection). ``F_rows``, ``P_rows``: (n, 3, 3) converged
    states (P: the controlled stress). ``free``: (3, 3) bool, the stress-controlled components
    (default: every off-diagonal one whose P stays nonzero). Returns (row before, row after, i, j)
    of the first change, or None."""
    F_rows, P_rows = np.asarray(F_rows, float), np.asarray(P_rows, float)
    if len(F_rows) < 3:
        return None
    for i in range(3):
        for j in range(3):
            if i == j or (free is not None and not free[i, j]):
                continue
            P = P_rows[1:, i, j]
            # a held shear stress, not the round-off of a prescribed zero (the stress control meets
            # its target to ~tol x the stress scale): above 1e-6 of the largest stress of the history
            if not np.all(np.abs(P) > 1e-6 * float(np.abs(P_rows).max())) or np.any(np.sign(P) != np.sign(P[0])):
                continue
            c = F_rows[1:, i, j] * np.sign(P)
            noise = 1e-9 * float(np.abs(F_rows).max())  # a shear strain at round-off says nothing
            for k in range(1, len(c)):
                if (c[k] > 0) != (c[k - 1] > 0) and abs(c[k - 1]) > noise and abs(c[k]) > noise:
                    return k, k + 1, i, j
    return None


def _load(result, row):
    """The state of ``row``: its increment (row 0 is the start state, of a restart too), time (s), F, P (Pa)."""
    return {"increment": int(row) + int(result.info.get("restart_increment", 0)), "row": int(row),
            "time": float(result.time[row]), "F": _list(result.F[row]), "P": _list(result.P[row])}


def bifurcation_from_history(result, negative_curvature=None, track=None):
    """The bifurcation load read from the converged history of ``result``, or None.

    ``negative_curvature``: per row, how many CG solves of that increment met negative curvature
    of the tangent (``result.info["negative_curvature"]``). The first row with any marks the loss of
    positive definiteness: the load is that of the row before it, the last state whose tangent CG
    found positive definite. Failing that, the first sign change of a shear compliance
    (:func:`shear_compliance_change`): the load of the row before it. Returns {"evidence": sentence,
    "increment", "time", "F", "P"} (F, P of that row; P in Pa). ``track``: a :class:`StabilityTrack`
    of the solve, whose sub-increment resolution takes precedence for negative curvature."""
    if track is not None and track.met is not None:
        return track.bifurcation()
    nc = list(result.info.get("negative_curvature", []) if negative_curvature is None else negative_curvature)
    first = next((k for k, n in enumerate(nc) if n), None)
    if first is not None and first >= 1:
        out = _load(result, first - 1)
        out["evidence"] = (f"negative curvature of the tangent in {nc[first]} CG solve(s) of increment {first}: "
                           f"it was positive definite up to increment {first - 1}")
        return out
    ch = shear_compliance_change(result.F, result.P_mech)
    if ch is not None:
        a, b, i, j = ch
        out = _load(result, a)
        out["evidence"] = (f"the shear compliance F{i + 1}{j + 1}/P{i + 1}{j + 1} changes sign between increments "
                           f"{a} (F{i + 1}{j + 1} = {result.F[a][i, j]:.3e}) and {b} "
                           f"(F{i + 1}{j + 1} = {result.F[b][i, j]:.3e}) under P{i + 1}{j + 1} = "
                           f"{result.P_mech[b][i, j]:.3g} Pa: the homogenized shear stiffness went through zero")
        out["between"] = [int(a), int(b)]
        return out
    return None


class StabilityTrack:
    """The last converged state whose tangent CG found positive definite, followed over every
    accepted (sub-)increment: where negative curvature is first met, the state before it is the
    bifurcation load, to within one sub-increment (finer than the rows of the result)."""

    def __init__(self, t, F, P):
        self.definite = (float(t), _list(F), _list(P))  # time (s), F, P (Pa)
        self.met = None  # (time, count) of the first accepted attempt that met negative curvature

    def accept(self, t, F, P, negative_curvature):
        """After an accepted attempt ending at time t (s) in F, P (Pa), with that many CG solves that
        met negative curvature."""
        if self.met is not None:
            return
        if negative_curvature:
            self.met = (float(t), int(negative_curvature))
        else:
            self.definite = (float(t), _list(F), _list(P))

    def bifurcation(self, negative_curvature_now=0, increment=None):
        """{"evidence", "time", "F", "P"} of the bifurcation load, or None without negative curvature
        (``negative_curvature_now``: the count of a failed attempt, which ends the search there)."""
        t, F, P = self.definite
        if self.met is not None:
            ev = (f"negative curvature of the tangent in {self.met[1]} CG solve(s) of the converged attempt ending "
                  f"at t = {self.met[0]:.6g} s: positive definite up to t = {t:.6g} s")
        elif negative_curvature_now:
            ev = (f"negative curvature of the tangent in {negative_curvature_now} CG solve(s) of the failing "
                  f"increment {increment}: positive definite up to t = {t:.6g} s, the last converged state")
        else:
            return None
        return {"evidence": ev, "time": t, "F": F, "P": P}


def _fmt_F(F):
    F = np.asarray(F, float)
    big = [(abs(F[i, j] - (i == j)), i, j) for i in range(3) for j in range(3)]
    big = sorted(big, reverse=True)[:2]
    return ", ".join(f"F{i + 1}{j + 1} = {F[i, j]:.4f}" for _, i, j in sorted(big, key=lambda t: (t[1], t[2])))


def _fmt_P(P):
    P = np.asarray(P, float)
    i, j = np.unravel_index(int(np.argmax(np.abs(P))), (3, 3))
    return f"P{i + 1}{j + 1} = {P[i, j]:.4g} Pa"


def stop_cause(result, reason, *, particles, size, voxel, step, F_start, done, tried, incompressible,
               contact_increment, increment, negative_curvature_now=0, last=None, track=None):
    """The measured physical cause of a stop at ``increment``: (info dict, sentence).

    result: the Result closed at its last converged increment (row -1). reason: the Reason of the
    last failure. particles: (centres, radii) of a sphere RVE or (None, None); size (m), voxel (the
    smallest voxel edge, m). step: the Step being solved, F_start its start F, done the fraction of it
    converged, tried the fraction the last failed attempt reached for. incompressible: whether the
    matrix is. contact_increment: the up-front affine estimate of the first contact (or None).
    negative_curvature_now: CG solves of the last failed attempt that met negative curvature.
    last: (time (s), F, P (Pa)) of the last converged state when sub-increments of the failing
    increment converged after a cut-back (they are not rows of the result); None: row -1.
    track: the solve's :class:`StabilityTrack` (the bifurcation load to within a sub-increment).

    The dict (``result.info["stop"]``, JSON-friendly): "cause" (one of :data:`CAUSES`),
    "increment", "reason", "load" (increment, time (s), F and P (Pa) of the last converged state:
    the contact or bifurcation load), "gap" (None without spheres; else "voxels" and "contact_ratio"
    of the closest pair at "rest", the "last_converged" F, the failed attempt's F ("attempt") and
    the extrapolated end of the step ("end_of_step"), both by :func:`extrapolated_F`), "F_end_of_step", "bifurcation"
    (:func:`bifurcation_from_history`, or the last converged state when the failing attempt alone
    met negative curvature), "negative_curvature" (that count).
    """
    row = len(result.time) - 1
    load = _load(result, row)
    if last is not None and last[0] > load["time"]:
        load = {"increment": load["increment"], "row": row, "time": float(last[0]), "F": _list(last[1]),
                "P": _list(last[2]), "within_increment": int(increment)}
    F_now = np.asarray(load["F"], float)
    F_end = extrapolated_F(step, F_start, F_now, done, incompressible)
    F_try = extrapolated_F(step, F_start, F_now, done, incompressible, at=tried)
    centres, radii = particles
    gap = None
    if centres is not None and np.asarray(centres).size:
        c = np.asarray(centres, float).reshape(-1, 3)
        smin = min(float(np.linalg.svd(F, compute_uv=False).min()) for F in (F_now, F_end, F_try, np.eye(3)))
        pairs = candidate_pairs(c, radii, size, reach=2.0 / max(smin, 1e-3)) if smin > 0 else None
        if pairs is not None and len(pairs[1]):
            gap = {}
            for key, F in (("rest", np.eye(3)), ("last_converged", F_now), ("attempt", F_try), ("end_of_step", F_end)):
                g = particle_gap(c, radii, size, voxel, F, pairs)
                gap[key] = {"voxels": g["gap_voxels"], "contact_ratio": g["contact_ratio"]}
    bif = bifurcation_from_history(result, track=track)
    where = (f"increment {load['increment']}" if "within_increment" not in load else
             f"t = {load['time']:.6g} s within increment {increment}")
    if bif is None and negative_curvature_now and track is not None:
        bif = track.bifurcation(negative_curvature_now, increment)
    elif bif is None and negative_curvature_now:
        bif = dict(load, evidence=f"negative curvature of the tangent in {negative_curvature_now} CG solve(s) of the "
                                  f"failing increment {increment}: positive definite up to {where}")
    info = {"increment": int(increment), "reason": str(reason), "load": load, "gap": gap,
            "F_end_of_step": _list(F_end), "bifurcation": bif, "negative_curvature": int(negative_curvature_now)}
    at = f"at the last converged state, {where} ({_fmt_F(F_now)}, {_fmt_P(load['P'])})"

    budget = str(reason) == "wall_time"
    info, text = _classify(info, gap, bif, negative_curvature_now, contact_increment, increment, at)
    if info["cause"] == "numerical" and _field_under_stress_control(step):
        # unstable states are not visible in the load-controlled attempts themselves: a held-field probe tells
        info["limit_point_possible"] = True
        text += (", or the load-controlled field ramp met states the field makes unstable (magnetic pull-in: the "
                 "particles' attraction outgrows the matrix's stiffness, so no equilibrium lies near the last one; "
                 "fftmre.pull_in.held_field_response measures the held-field stiffness and tells which)")
    if budget and info["cause"] == "numerical":  # the budget ran out with no physical cause in sight
        info["cause"] = "wall_time"
        return info, ""
    return info, (f"the increment the budget ran out in: {text}" if budget else text)


def _field_under_stress_control(step):
    """Whether ``step`` applies a field and prescribes some stress (a load-controlled field ramp)."""
    fielded = any(getattr(step, k, None) is not None for k in ("b", "B", "H"))
    given = getattr(step, "F_given", None)
    return bool(fielded and given is not None and not np.all(given))


def _classify(info, gap, bif, negative_curvature_now, contact_increment, increment, at):
    """The cause and its sentence, from the measurements (see :func:`stop_cause`)."""

    def gap_text(keys=("last_converged", "attempt", "end_of_step")):
        names = {"rest": "at rest", "last_converged": "at the last converged state", "attempt": "at the failed "
                 "attempt's target", "end_of_step": "at the extrapolated end of the step"}
        return ", ".join(f"{gap[k]['voxels']:.2f} voxel ({gap[k]['contact_ratio']:.3f} of the contact distance) "
                         f"{names[k]}" for k in keys)

    contact_now = gap is not None and gap["attempt"]["contact_ratio"] < 1.0
    if contact_now or (contact_increment is not None and increment >= contact_increment and gap is None):
        info["cause"] = "contact"
        text = ("physical cause: contact. The closest particles, moved affinely with Fbar, are "
                + (gap_text() if gap is not None else f"in contact from increment {contact_increment} on")
                + f"; contact load {at}")
        return info, text
    if bif is not None and (negative_curvature_now or bif.get("between")):
        info["cause"] = "bifurcation"
        text = (f"physical cause: loss of stability (bifurcation). {bif['evidence'][0].upper()}{bif['evidence'][1:]}; "
                f"bifurcation load: t = {bif['time']:.6g} s ({_fmt_F(bif['F'])}, {_fmt_P(bif['P'])}). "
                "To follow the post-bifurcation path pass imperfection= (a seeded perturbation, fftmre.solve)")
        return info, text
    # a gap the load is closing, under a voxel already or, from a resolved gap at rest, by the failed
    # attempt under the two voxels below which centre-sampled voxels do not resolve it (each surface is
    # placed to half a voxel). SC 20 %, 16^3, 8e7, b3 ramped at the paper's rate: the cut-backs stop at
    # 127-129 mT with the gap at 1.06-1.09 voxels, 4.39 at rest (bench/studies/PULL_IN.md)
    closing = gap is not None and gap["attempt"]["voxels"] < gap["last_converged"]["voxels"] + 1e-12
    resolved_at_rest = gap is not None and gap["rest"]["voxels"] >= RESOLVED_GAP_VOXELS
    if closing and gap["rest"]["voxels"] >= 1.0 and (gap["last_converged"]["voxels"] < 1.0 or (
            resolved_at_rest and gap["attempt"]["voxels"] < RESOLVED_GAP_VOXELS)):
        info["cause"] = "gap_closing"
        text = ("physical cause: the load closes a particle gap below the grid's resolution. The closest particles, "
                f"moved affinely with Fbar, are {gap['rest']['voxels']:.2f} voxel apart at rest, " + gap_text()
                + f" (under {RESOLVED_GAP_VOXELS:g} voxels the voxels do not resolve the matrix between them; on a "
                f"grid k times finer the same gap spans k times as many); load {at}")
        return info, text
    if gap is not None and gap["rest"]["voxels"] < 1.0:
        info["cause"] = "unresolved_gap"
        text = (f"physical cause: particles {gap['rest']['voxels']:.2f} voxel apart at rest, a gap the grid does "
                f"not resolve; load {at}")
        return info, text
    info["cause"] = "numerical"
    text = ("no physical cause found (no contact"
            + (f": the closest particle gap is {gap['attempt']['voxels']:.2f} voxels at the failed attempt's "
               "target" if gap else "") + ", no negative curvature, no shear-compliance sign change): a numerical failure")
    return info, text
