"""Stability report of the hard cases (issue #6): every named case of bench.cases, each in its
own subprocess under a wall-clock cap.

    python -m bench.hard_cases --quick                 # quick size, 50 s cap per case (< 15 min)
    python -m bench.hard_cases                         # paper size (issue #6 item 1), 2 h cap per case
    python -m bench.hard_cases --size ci               # the CI cases of tests/hard
    python -m bench.hard_cases --quick --cases sc_buckling,tilted_chain --cap 120
    python -m bench.hard_cases --list [--size paper]   # build every case and say what it is, no solve
    python -m bench.hard_cases --report-only           # rewrite bench/STABILITY.md from the json

For each case: converged or not, increments done, cut-backs, Newton and Krylov iterations,
max |J - 1|, the largest equilibrium residual of the accepted increments (Result.residual), wall
time; for a failure, the ConvergenceError's reason, where it stopped and the evidence the Newton
log gives cheaply (negative curvature of the tangent in CG, Krylov solves that hit max_krylov, a
|J - 1| that does not move, a growing residual). A case still running at the cap is killed and
recorded as "did not finish within X s" with the increments and Krylov iterations it had reached
(accepted increments via on_increment; the increment in flight from the Newton log and, inside a
Krylov solve, from a count of its operator applications).

A worker gives its solve max_wall_time = 85 % of the cap (less its start-up) unless the case sets
one: the solve then stops itself with reason "wall_time" and the solver's measured cause of the
increment it ran out in (Result.info["stop"], recorded as "stop"), instead of being killed.

Workers run with OMP_WAIT_POLICY=PASSIVE (unless set): with the OpenMP threading layer's default
spinning, multi-threaded solves on a machine whose cores are shared are many times slower.

Results go to bench/results/hard_cases.json (one section per size, merged) and bench/STABILITY.md.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from bench.core import _machine, load_json, store_json

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS = os.path.join(HERE, "results", "hard_cases.json")
REPORT = os.path.join(HERE, "STABILITY.md")
CAPS = {"ci": 120.0, "quick": 50.0, "paper": 7200.0}

_NEWTON = re.compile(r"newton (\d+): equilibrium (\S+)\s+\|J-1\| (\S+)\s+stress (\S+)")
_RITZ = re.compile(r"Ritz \|theta\| (\S+) to (\S+), (\d+) negative")
_KRYLOV = re.compile(r"krylov: (\d+) iterations, rtol (\S+), (converged|NOT converged) \((\S+)\)(.*)")
_BOUND = re.compile(r"krylov bound raised to (\d+)")


def _say(msg):
    print(msg, flush=True)


# ----------------------------------------------------------------------------------------------
# worker: one case in this process, events as JSON lines to a file
# ----------------------------------------------------------------------------------------------

def worker(name, size, path, threads=None):
    import numpy as np

    import fftmre
    from bench import cases as hc

    fh = open(path, "a", buffering=1)
    t0 = time.perf_counter()

    def emit(**ev):
        ev["t"] = round(time.perf_counter() - t0, 3)
        fh.write(json.dumps(ev) + "\n")

    built = hc.case(name, size)
    rve, materials, steps, opts = built
    if threads:
        opts["threads"] = threads
    budget = os.environ.get("FFTMRE_HARD_CASE_BUDGET")
    if budget and opts.get("max_wall_time") is None:
        # stop inside the solver before the driver's kill: the ConvergenceError (reason "wall_time")
        # then carries the solver's measured cause of the increment it ran out in (Result.info["stop"])
        opts["max_wall_time"] = max(float(budget) - (time.perf_counter() - t0), 1.0)
    # closest pairs once: the gap at each converged Fbar is evidence for loads the affine end-of-load
    # estimate does not cover (a field pulling the particles together, shear)
    # (the solver's own measure, fftmre.solver.diagnosis.particle_gap, which its stop reports too)
    from fftmre.solver.diagnosis import particle_gap
    pairs, h = None, float(np.min(np.asarray(rve.size) / np.asarray(rve.shape)))
    if rve.centres is not None and len(rve.radii):
        from fftmre.microstructure.contact import candidate_pairs
        pairs = candidate_pairs(rve.centres, rve.radii, rve.size, reach=3.0)

    def gap_voxels(F):
        return particle_gap(rve.centres, rve.radii, rve.size, h, F, pairs)["gap_voxels"]

    P13 = max((abs(float(s.P_value[0, 2])) for s in steps if not s.F_given[0, 2]), default=0.0)
    emit(event="start", what=hc.describe(name, size, built), options=dict(opts),
         increments=sum(s.increments for s in steps), voxels=int(np.prod(rve.shape)), P13_target=P13,
         contact_ratio_end=contact_ratio_at_end(rve, steps),
         contact_ratio_by_increment=contact_ratios_by_increment(rve, steps),
         rest_gap_voxels=gap_voxels(np.eye(3)) if pairs is not None and len(pairs[1]) else None,
         **_gap_geometry(rve))

    class Relay(logging.Handler):
        def emit(self, record):
            msg = record.getMessage()
            m = _NEWTON.search(msg)
            if m:
                emit(event="newton", it=int(m.group(1)), eq=float(m.group(2)), J=float(m.group(3)),
                     stress=float(m.group(4)), loading="applying load" in msg)
                return
            m = _BOUND.search(msg)
            if m:
                emit(event="bound", value=int(m.group(1)))
                return
            m = _KRYLOV.search(msg)
            if m:
                rz = _RITZ.search(m.group(5))
                emit(event="krylov", iterations=int(m.group(1)), converged=m.group(3) == "converged",
                     ratio=float(m.group(4)), negative_curvature="negative curvature" in m.group(5),
                     ritz=[float(rz.group(1)), float(rz.group(2)), int(rz.group(3))] if rz else None)
                return
            if "cutting back" in msg:
                emit(event="cutback", message=msg.strip())
            elif "multiplier update" in msg:
                emit(event="uzawa")

    # progress inside a Krylov solve (the solver logs one only when it ends): count the operator
    # applications of the Krylov methods the Newton loop calls, an event every 100
    try:
        from fftmre.solver import increment as _inc

        def counting(fn):
            def run(A, b, M, *a, **k):
                n = [0]

                def A_counted(x):
                    n[0] += 1
                    if n[0] % 100 == 0:
                        emit(event="kprogress", applied=n[0])
                    return A(x)
                return fn(A_counted, b, M, *a, **k)
            return run

        for nm in ("cg", "minres", "gmres"):
            if callable(getattr(_inc, nm, None)):
                setattr(_inc, nm, counting(getattr(_inc, nm)))
    except ImportError:  # pragma: no cover - solver layout changed: no in-solve progress, nothing else lost
        pass

    log = logging.getLogger("fftmre")
    log.addHandler(Relay())  # present before solve, so the solver adds no stream handler of its own
    log.setLevel(logging.INFO)
    log.propagate = False

    def stretch_range(res):
        """Smallest and largest principal stretch over the matrix voxels (phase 0) of the current state."""
        try:
            f = res.current_fields()
        except Exception:  # pragma: no cover - fields unavailable: the range is evidence only
            return None, None
        F = np.asarray(f["F"]).reshape(-1, 3, 3)
        m = np.asarray(f["phase"]).ravel() == 0
        if not m.any():
            return None, None
        lam = np.sqrt(np.clip(np.linalg.eigvalsh(np.einsum("nji,njk->nik", F[m], F[m])), 0.0, None))
        return float(lam.min()), float(lam.max())

    def on_increment(res, k):
        lo, hi = stretch_range(res)
        cr = gap = None
        if pairs is not None and len(pairs[1]):
            g = particle_gap(rve.centres, rve.radii, rve.size, h, res.F[-1], pairs)
            cr, gap = g["contact_ratio"], g["gap_voxels"]
        emit(event="increment", k=k, stretch_min=lo, stretch_max=hi, newton=int(res.newton_iterations[-1]), krylov=int(res.krylov_iterations[-1]),
             cutbacks=int(res.cutbacks[-1]), wall=float(res.wall_time[-1]), residual=float(res.residual[-1]),
             J=float(res.max_J_error[-1]), J_raw=float(res.info.get("max_J_raw", [res.max_J_error[-1]])[-1]),
             F=np.asarray(res.F[-1]).tolist(), P=np.asarray(res.P[-1]).tolist(),
             contact_ratio=cr, gap_voxels=gap)

    err = None
    try:
        res = fftmre.solve(rve, materials, steps, on_increment=on_increment, verbose=2, **opts)
    except fftmre.ConvergenceError as e:
        res, err = e.result, e
    bounds = hc.check_bounds(res, steps, opts) if res is not None else []
    summary = dict(event="done", converged=err is None, solve_time=(res.info.get("total_time") if res else None),
                   bounds=bounds, stop=res.info.get("stop") if res is not None else None,
                   bifurcation=res.info.get("bifurcation") if res is not None else None)
    if err is not None:
        summary.update(reason=err.reason, increment=err.increment, iteration=err.iteration,
                       voxel=list(err.voxel) if err.voxel is not None else None, message=str(err))
    emit(**summary)
    fh.close()
    return 0


def _gap_geometry(rve):
    """Closest surface gap (voxels), pairs under one voxel and locked matrix voxels of a sphere RVE."""
    import numpy as np
    from bench import cases as hc
    if rve.centres is None or len(rve.radii) < 2:
        return {}
    from fftmre.microstructure.random import closest_pair
    h = float(np.min(np.asarray(rve.size) / np.asarray(rve.shape)))
    gap, _, _, under = closest_pair(rve.centres, rve.radii, rve.size, below=h)
    r = np.asarray(rve.radii, float)
    return {"min_gap_voxels": gap / h, "pairs_under_one_voxel": under, "locked_voxels": hc.locked_voxels(rve),
            # one radius: a contact ratio converts to a gap in voxels
            "pair_diameter_voxels": 2.0 * float(r[0]) / h if np.ptp(r) == 0 else None}


def contact_ratios_by_increment(rve, steps):
    """contact_ratio_at_end at the end of every increment of a one-step uniaxial load (else None)."""
    if len(steps) != 1 or contact_ratio_at_end(rve, steps) is None:
        return None
    import numpy as np
    st = steps[0]
    k = int(np.flatnonzero(np.diag(st.F_given))[0])
    lam_end = float(st.F_value[k, k])
    return [contact_ratio_at_end(rve, steps, 1.0 + (lam_end - 1.0) * j / st.increments)
            for j in range(1, st.increments + 1)]


def contact_ratio_at_end(rve, steps, lam=None):
    """Closest particle pair at the end of a uniaxial load, as a fraction of the contact distance.

    The centres move affinely with the end-of-load Fbar: the one prescribed diagonal stretch lam and
    lam^-1/2 laterally (incompressible, stress free); min over pairs and periodic images of
    |Fbar d| / (r_i + r_j) (:mod:`fftmre.microstructure.contact`; values above 3 read 3 or more).
    Below 1, rigid particles would overlap: the matrix alone cannot carry the load, the particles
    themselves must deform. None when the RVE has no particle geometry or the last step is not of
    that form.
    """
    import numpy as np
    from fftmre.microstructure.contact import candidate_pairs, contact_ratio, estimated_F
    if np.asarray(rve.centres).shape[0] == 0:
        return None
    last = steps[-1]
    given = np.flatnonzero(np.diag(last.F_given))
    off = last.F_given & ~np.eye(3, dtype=bool)
    if given.size != 1 or np.any(last.F_value[off] != 0):
        return None
    value = np.array(last.F_value, float)
    if lam is not None:
        value[given[0], given[0]] = float(lam)
    F = estimated_F(last.F_given, value)
    d, s = candidate_pairs(rve.centres, rve.radii, rve.size, reach=3.0 / np.linalg.svd(F, compute_uv=False).min())
    return contact_ratio(d, s, F)


# ----------------------------------------------------------------------------------------------
# driver
# ----------------------------------------------------------------------------------------------

def run_case(name, size, cap, threads=None):
    """Run one case in a subprocess, kill it at ``cap`` seconds; returns the record of the case."""
    fd, path = tempfile.mkstemp(prefix=f"hardcase-{name}-", suffix=".jsonl")
    os.close(fd)
    env = dict(os.environ)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    # the solve's own budget: 85 % of the cap less the start-up, leaving time to close the result
    env["FFTMRE_HARD_CASE_BUDGET"] = f"{0.85 * cap:.3f}"
    env["PYTHONPATH"] = os.pathsep.join([ROOT] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    cmd = [sys.executable, "-m", "bench.hard_cases", "_worker", name, size, path] + ([str(threads)] if threads else [])
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    timed_out = False
    try:
        _, err = proc.communicate(timeout=cap)
    except subprocess.TimeoutExpired:
        timed_out = True
        proc.kill()  # the worker this function started, by its handle
        _, err = proc.communicate()
    wall = time.perf_counter() - t0
    events = []
    with open(path) as fh:
        for line in fh:
            try:
                events.append(json.loads(line))
            except json.JSONDecodeError:
                pass  # a line cut by the kill
    os.unlink(path)
    return summarize(name, size, events, wall, cap, timed_out, proc.returncode, err)


def summarize(name, size, events, wall, cap, timed_out, returncode, stderr):
    start = next((e for e in events if e["event"] == "start"), {})
    done = next((e for e in events if e["event"] == "done"), None)
    incs = [e for e in events if e["event"] == "increment"]
    last_k = incs[-1]["t"] if incs else -1.0
    tail = [e for e in events if e["t"] > last_k] if not (done and done["converged"]) else []
    rec = {
        "case": name, "size": size, "what": start.get("what", ""), "options": start.get("options", {}),
        "P13_target": start.get("P13_target", 0.0),
        "increments_total": start.get("increments"), "increments_done": len(incs),
        "cutbacks": sum(e["cutbacks"] for e in incs),
        "failed_attempts": sum(1 for e in tail if e["event"] == "cutback"),
        "newton": sum(e["newton"] for e in incs), "krylov": sum(e["krylov"] for e in incs),
        "newton_not_accepted": sum(1 for e in tail if e["event"] == "newton" and not e["loading"]),
        "krylov_not_accepted": sum(e["iterations"] for e in tail if e["event"] == "krylov") + _running(tail),
        "max_J_error": max((e["J"] for e in incs), default=None),
        "max_J_raw": max((e.get("J_raw", e["J"]) for e in incs), default=None),
        "max_residual": max((e["residual"] for e in incs), default=None),
        "wall": wall, "solve_time": done.get("solve_time") if done else None,
        "converged": bool(done and done["converged"]),
        "bounds": done.get("bounds", []) if done else [],
        "final_F": incs[-1]["F"] if incs else None, "final_P": incs[-1]["P"] if incs else None,
        # the solver's measured physical cause of a stop (Result.info["stop"]) and the bifurcation
        # load it found on the way (Result.info["bifurcation"])
        "stop": done.get("stop") if done else None, "bifurcation": done.get("bifurcation") if done else None,
    }
    if done and not done["converged"]:
        rec.update(status="ConvergenceError", reason=done["reason"], at_increment=done["increment"],
                   at_iteration=done["iteration"], voxel=done["voxel"], message=done["message"])
    elif timed_out:
        rec.update(status="timeout", reason=f"did not finish within {cap:g} s",
                   at_increment=len(incs) + 1, message="")
    elif not done:
        rec.update(status="crashed", reason=f"worker exited with code {returncode}", message=(stderr or "")[-1500:])
    else:
        rec.update(status="converged", reason="")
    rec["evidence"] = evidence(rec, events, last_k)
    return rec


def _running(tail):
    """Operator applications of a Krylov solve still running when the worker was killed."""
    n = 0
    for e in tail:
        if e["event"] == "kprogress":
            n = e["applied"]
        elif e["event"] == "krylov":
            n = 0
    return n


def _last_attempt(events, last_k):
    """Events of the last Newton attempt after the last accepted increment (the solver logs
    "cutting back" after each failed attempt, the final one included)."""
    segments, cur = [], []
    for e in events:
        if e["t"] <= last_k:
            continue
        if e["event"] == "cutback":
            segments.append(cur)
            cur = []
        else:
            cur.append(e)
    segments.append(cur)
    with_newton = [seg for seg in segments if any(e["event"] == "newton" for e in seg)]
    return with_newton[-1] if with_newton else []


def evidence(rec, events, last_k):
    """What the Newton log of the failing (or unfinished) increment says, in a sentence or two."""
    notes = []
    if rec["status"] == "converged":
        if rec.get("bifurcation"):
            b = rec["bifurcation"]
            notes.append(f"solver's bifurcation load: F33 = {b['F'][2][2]:.4f}, P33 = {b['P'][2][2]:.4g} Pa "
                         f"({b['evidence']})")
        nc = sum(1 for e in events if e["event"] == "krylov" and e["negative_curvature"])
        if nc:
            notes.append(f"negative curvature met in {nc} CG solves on the way (truncated, then converged)")
        return "; ".join(notes + _shear_compliance(events, rec))
    stop = rec.get("stop")
    if stop:  # the solver's own measured cause (fftmre.solver.diagnosis), first
        gap = stop.get("gap") or {}
        load = stop.get("load") or {}
        bif = stop.get("bifurcation")
        notes.append(f"solver's stop cause: {stop['cause']}"
                     + (f" (closest particle gap {gap['last_converged']['voxels']:.2f} voxel at the last converged "
                        f"state, {gap['attempt']['voxels']:.2f} at the failed attempt's target)" if gap else "")
                     + (f", load at t = {load['time']:.4g} s: F33 = {load['F'][2][2]:.4f}, P33 = {load['P'][2][2]:.4g} Pa"
                        if load else "")
                     + (f"; bifurcation load F33 = {bif['F'][2][2]:.4f}, P33 = {bif['P'][2][2]:.4g} Pa ({bif['evidence']})"
                        if bif else ""))
    last = _last_attempt(events, last_k)
    newton = [e for e in last if e["event"] == "newton" and not e["loading"]]
    kry = [e for e in last if e["event"] == "krylov"]
    nc = sum(1 for e in kry if e["negative_curvature"])
    if nc:
        notes.append(f"negative curvature of the tangent in {nc} of {len(kry)} CG solves of the last attempt "
                     f"(the tangent is not positive definite: a loss of stability, or an increment past one)")
    stalled = [e for e in kry if not e["converged"] and not e["negative_curvature"]]
    if stalled:
        worst = max(e["ratio"] for e in stalled)
        bound = _bounds(events, rec["options"].get("max_krylov", 2000))
        early = sum(1 for e in stalled if e["iterations"] < bound.get(id(e), 0))
        notes.append(f"{len(stalled)} of {len(kry)} Krylov solves of the last attempt did not converge, "
                     + (f"{len(stalled) - early} at their bound and {early} before it for lack of progress "
                        if early else "all at their bound ")
                     + f"(max_krylov, raised after solves that were still converging: "
                     f"{max(e['iterations'] for e in stalled)} iterations at most; "
                     + (f"linear residual down only to {worst:.2g} of its start at worst)" if worst < 1 else
                        f"linear residual {worst:.2g} x its start at worst)"))
        rz = [e["ritz"] for e in stalled if e.get("ritz")]
        if rz:
            lo = min(r[0] for r in rz)
            hi = max(r[1] for r in rz)
            notes.append(f"Ritz values of the preconditioned operator in those solves: |theta| from {lo:.1e} to "
                         f"{hi:.1e} (condition ~{hi / max(lo, 1e-300):.0e}), {max(r[2] for r in rz)} negative at most"
                         + (": a near-singular Newton system" if hi / max(lo, 1e-300) > 1e6 else ""))
    tol = rec["options"].get("tol", 1e-8)
    tol_J = rec["options"].get("tol_J", 1e-6)
    locked = next((e for e in events if e["event"] == "start"), {}).get("locked_voxels")
    if len(newton) >= 4:
        J = [e["J"] for e in newton[-4:]]
        eq = [e["eq"] for e in newton[-4:]]
        if min(J) > tol_J and max(J) < 1.05 * min(J) and max(eq) < 100 * tol:
            why = ("locking of Q1-P0 voxels squeezed between near-rigid particles" if locked is None or locked > 0 else
                   "with no matrix voxel locked between particles, so not a resolution effect: the Newton "
                   "corrections are no better than the Krylov solves that did not converge")
            notes.append(f"|J-1| stuck at {J[-1]:.2g} over the last 4 Newton iterations while equilibrium holds "
                         f"({eq[-1]:.1e}): the incompressibility constraint is not met ({why})")
        if all(y > x for x, y in zip(eq, eq[1:])) and eq[-1] > 1e-3:
            notes.append(f"equilibrium residual grew over the last 4 Newton iterations, {eq[0]:.1e} to {eq[-1]:.1e}")
    start = next((e for e in events if e["event"] == "start"), {})
    cr = start.get("contact_ratio_end")
    by_inc = start.get("contact_ratio_by_increment")
    k_fail = rec.get("at_increment")
    cr_fail = by_inc[k_fail - 1] if by_inc and k_fail and 0 < k_fail <= len(by_inc) else None
    if cr_fail is not None and cr_fail >= 1.0 and cr is not None and cr < 1.0:
        notes.append(f"the load would bring rigid particles into contact only later (closest pair at {cr:.2f} of "
                     f"its contact distance at the end of the load, moved affinely), but it fails earlier: at the "
                     f"end of increment {k_fail} that pair is still at {cr_fail:.2f}")
    elif cr_fail is not None and cr is not None and cr >= 1.0 and start.get("pair_diameter_voxels"):
        d = start["pair_diameter_voxels"]
        notes.append(f"no contact, but the closest pair's gap, moved affinely, narrows from "
                     f"{start['min_gap_voxels']:.2f} voxels to {(cr_fail - 1.0) * d:.2f} at the end of increment "
                     f"{k_fail} and {(cr - 1.0) * d:.2f} at the end of the load: ever fewer voxels resolve the "
                     f"matrix squeezed between them")
    elif cr is not None and cr < 1.0:
        notes.append(f"the load brings rigid particles into contact: moved affinely with the end-of-load Fbar "
                     f"(lateral stretch from incompressibility) the closest pair would sit at {cr:.2f} of its contact "
                     f"distance: unless the particles leave the affine path sideways (buckling; no imperfection is applied "
                     f"here), the matrix alone cannot accommodate the strain and the near-rigid particles must "
                     f"deform (a contact problem at the particles' stiffness, not a solver failure)")
    conv = [e for e in events if e["event"] == "increment" and e.get("contact_ratio") is not None]
    if cr is None and conv:
        g0 = start.get("rest_gap_voxels")
        notes.append(f"closest surfaces, moved affinely with the converged Fbar of increments 1 to {len(conv)}: "
                     + ", ".join(f"{e['gap_voxels']:.2f}" for e in conv) + " voxels apart"
                     + (f" ({g0:.2f} at rest)" if g0 is not None else "")
                     + f", {conv[-1]['contact_ratio']:.2f} of the contact distance at the last one"
                     + (": under one voxel, the matrix between them is no longer resolved and the load is closing "
                        "the gap (particles pulled into contact, not a solver failure)"
                        if conv[-1]["gap_voxels"] < 1.0 and len(conv) > 1
                        and conv[-1]["gap_voxels"] < conv[-2]["gap_voxels"] else ""))
    if start.get("pairs_under_one_voxel") and stalled:
        notes.append(f"the RVE has {start['pairs_under_one_voxel']} sphere pair(s) closer than one voxel (closest "
                     f"{start['min_gap_voxels']:.2f} voxel) and {start['locked_voxels']} matrix voxels whose 8 nodes all "
                     f"lie on particles; MINRES stalls on this saddle-point system although it is symmetric with an "
                     f"SPD preconditioner and its recursive residual follows the true one (measured): the "
                     f"residual left is mostly pressure, spread over the matrix rather than at the gaps")
    incs = [e for e in events if e["event"] == "increment" and e.get("stretch_min") is not None]
    if incs:
        e = incs[-1]
        prev = (f" ({incs[-2]['stretch_min']:.2f} to {incs[-2]['stretch_max']:.2f} at increment {incs[-2]['k']})"
                if len(incs) > 1 else "")
        notes.append(f"matrix principal stretches at the last converged increment ({e['k']}): {e['stretch_min']:.2f} "
                     f"to {e['stretch_max']:.2f}{prev}")
    if newton:
        e = newton[-1]
        notes.append(f"last Newton iterate: equilibrium {e['eq']:.1e}, |J-1| {e['J']:.1e}, stress {e['stress']:.1e}")
    if rec["status"] == "timeout":
        notes.append(f"reached {rec['increments_done']} of {rec['increments_total']} increments and "
                     f"{rec['krylov'] + rec['krylov_not_accepted']} Krylov iterations "
                     f"({rec['krylov_not_accepted']} of them in the unfinished increment)")
    return "; ".join(notes + _shear_compliance(events, rec))


def _bounds(events, start):
    """{id(krylov event): the Krylov bound in force for that solve}, from the bound's start and the
    "raised" events (logged after the solve that raised it; the bound persists over increments). Logs
    from before the bound events were recorded give every solve the starting bound."""
    bound, out = int(start), {}
    for e in events:
        if e["event"] == "bound":
            bound = e["value"]
        elif e["event"] == "krylov":
            out[id(e)] = bound
    return out


def _shear_compliance(events, rec):
    """With a shear-stress imperfection P13 != 0 prescribed: where F13 / P13 changes sign (the
    homogenized shear stiffness through zero, a macroscopic buckling point)."""
    if not rec.get("P13_target"):
        return []
    rows = [(e["k"], e["F"][2][2], e["F"][0][2], e["P"][0][2]) for e in events if e["event"] == "increment"]
    for i in range(1, len(rows)):
        if (rows[i][2] * rows[i][3] > 0) != (rows[i - 1][2] * rows[i - 1][3] > 0):
            return [f"shear compliance F13/P13 changes sign between increments {rows[i - 1][0]} (F33 = "
                    f"{rows[i - 1][1]:.3f}, F13 = {rows[i - 1][2]:.2e}) and {rows[i][0]} (F33 = {rows[i][1]:.3f}, "
                    f"F13 = {rows[i][2]:.2e}) under P13 = {rows[i][3]:.3g} Pa: the homogenized shear stiffness "
                    f"went through zero (macroscopic buckling of the particle columns)"]
    return [f"F13/P13 kept its sign up to F33 = {rows[-1][1]:.3f}"] if rows else []


# ----------------------------------------------------------------------------------------------
# results and report
# ----------------------------------------------------------------------------------------------

def _load(path=RESULTS):
    return load_json(path)


def _save(data, path=RESULTS):
    store_json(data, path)



def _f(x, fmt=".2g"):
    if x is None:
        return "-"
    return format(x, fmt)


def _md(s):
    return str(s).replace("|", "\\|").replace("\n", " ")


def _jcell(c):
    """max |J-1|; with the pressure filter, the raw voxel value beside the controlled one when they differ."""
    j, raw = c.get("max_J_error"), c.get("max_J_raw")
    if j is not None and raw is not None and raw > 10.0 * max(j, 1e-300):
        return f"{_f(j)} (raw {_f(raw)})"
    return _f(j)


def _per_case(cases, key, default, fmt="{}"):
    """'v' when every case has the same value of key, else 'v (most cases); w: case, case; ...'."""
    by = {}
    for name, c in cases.items():
        v = c.get(key, default)
        if key == "commit" and c.get("dirty"):
            v = f"{v} + local changes"
        by.setdefault(fmt.format(v) if v is not None else "?", []).append(name)
    ranked = sorted(by.items(), key=lambda kv: -len(kv[1]))
    head = ranked[0][0] + (" (the other cases)" if len(ranked) > 1 else "")
    return "; ".join([head] + [f"{v}: {', '.join(ns)}" for v, ns in ranked[1:]])


def write_report(data, path=REPORT):
    out = ["# Stability of the hard cases", "",
           "Issue #6: the hard cases of the reference study, each a named scene of `bench/cases.py` "
           "(`bench.cases.case(name, size)`), run by `bench/hard_cases.py`, each case in its own process "
           "under a wall-clock cap. CI runs the `ci` size of every case in `tests/hard` (converges or stops "
           "with a documented `ConvergenceError`; no NaN; no counter past its bound; thread-count "
           "independence).", "",
           "Columns: **increments** done / total; **cut-backs**, **Newton** and **Krylov** iterations summed over "
           "the accepted increments (`Result` histories), and in parentheses those spent in attempts that were "
           "not accepted (failed attempts of the failing increment, or the increment unfinished at the cap; read "
           "from the Newton log, which `Result` does not keep); "
           "**max abs(J-1)** over the accepted increments (incompressible voxels; with the pressure filter, the "
           "default, the part the filtered pressure controls, and in parentheses the raw voxel value where it is 10x larger: "
           "plane checkerboards of J the filter leaves free, bench/studies/PRESSURE_FILTER.md); **residual**: the largest "
           "`Result.residual` of the accepted increments, the solver's dimensionless equilibrium norm (the rms "
           "strain a reference medium needs to remove the residual, in the preconditioner's metric). It is the "
           "one norm of the div P residual and, under a field, the div B residual together: the solver does not "
           "report them separately, so one column stands for both max abs(div P) and abs(div B); **wall**: process "
           "time of the case including start-up (imports, numba cache, FFT plans). For a failure: the "
           "ConvergenceError's reason and where it stopped, and the evidence read from the Newton log.", ""]
    from bench import cases as hc
    order = [s for s in ("quick", "ci", "paper") if s in data.get("runs", {})]
    for size in order:
        run = data["runs"][size]
        m = run.get("machine", {})
        cases = run["cases"]
        green = sum(1 for c in cases.values() if c["converged"])
        missing = [n for n in hc.names(size) if n not in cases]
        out += [f"## Size `{size}`", "",
                f"Command: `{run['command']}` - cap per case {_per_case(cases, 'cap', run.get('cap'), '{:g} s')}; "
                f"{green} of {len(cases)} cases converged"
                + (f" ({len(missing)} of the {len(missing) + len(cases)} cases of this size not run yet: "
                   f"{', '.join(missing)})" if missing else "")
                + f"; {sum(c['wall'] for c in cases.values()):.0f} s of case wall "
                f"time. Machine: {m.get('cpu', '?')}, {m.get('cores', '?')} cores (load average "
                f"{_f(m.get('load_average_at_start'), '.1f')} at the start of the last run: shared with other jobs, wall "
                f"times are upper bounds); commit {_per_case(cases, 'commit', m.get('commit', '?'))}.", "",
                "| case | converged | increments | cut-backs | Newton | Krylov | max abs(J-1) | residual (div P, div B) "
                "| wall (s) | reason, where |",
                "|---|---|---|---|---|---|---|---|---|---|"]
        for name, c in cases.items():
            kr = f"{c['krylov']}" + (f" (+{c['krylov_not_accepted']})" if c.get("krylov_not_accepted") else "")
            nw = f"{c['newton']}" + (f" (+{c['newton_not_accepted']})" if c.get("newton_not_accepted") else "")
            where = ""
            if c["status"] == "ConvergenceError":
                where = (f"{c['reason']} at increment {c['at_increment']}, Newton iteration {c['at_iteration']}"
                         + (f", voxel {tuple(c['voxel'])}" if c.get("voxel") else "")
                         + f", after {c['failed_attempts']} failed attempt{'s' if c['failed_attempts'] != 1 else ''}")
            elif c["status"] != "converged":
                where = f"{c['reason']} (in increment {c.get('at_increment', '?')})"
            if c.get("bounds"):
                where += f"; BOUNDS VIOLATED: {'; '.join(c['bounds'])}"
            out.append(f"| {name} | {'yes' if c['converged'] else '**no**'} | {c['increments_done']} / "
                       f"{c['increments_total']} | {c['cutbacks']} | {nw} | {kr} | {_jcell(c)} | "
                       f"{_f(c['max_residual'])} | {c['wall']:.0f} | {_md(where)} |")
        out += ["", "Cases (this size):", ""]
        for name, c in cases.items():
            out.append(f"- **{name}**: {_md(c['what'])}.")
        ev = [(n, c) for n, c in cases.items() if c.get("evidence")]
        if ev:
            out += ["", "Evidence:", ""]
            for name, c in ev:
                msg = f" Solver message: \"{_md(c['message'][:400])}\"" if c.get("message") else ""
                out.append(f"- **{name}**: {_md(c['evidence'])}.{msg}")
        limits = [(n, physical_limit(n, size)) for n, c in cases.items() if not c["converged"]]
        limits = [(n, text) for n, text in limits if text]
        if limits:
            out += ["", "Physical limits measured apart (the stop's cause, by a study of its own):", ""]
            out += [f"- **{name}**: {_md(text)}" for name, text in limits]
        out.append("")
    with open(path, "w") as fh:
        fh.write("\n".join(out))


def physical_limit(name, size):
    """What a bench study measured of the physical limit behind a case's stop at ``size``, or "" (none studied)."""
    if name != "magnetostriction_saturation" or size != "paper":
        return ""
    path = Path(__file__).resolve().parent / "results" / "pull_in.json"
    if not path.exists():
        return ""
    data = json.loads(path.read_text())
    curves = sorted(data["curves"].values(), key=lambda r: (r["n"], r["b_mT"]))
    if not curves:
        return ""
    said = "; ".join(r["sentence"] for r in curves)
    text = (f"the field pulls the particles towards contact through states it makes unstable (magnetic pull-in), "
            f"measured with the field held and the stretch prescribed, relaxed matrix, {curves[0]['n']}^3 "
            f"(bench/studies/PULL_IN.md, `python -m bench.studies.pull_in`): {said}.")
    for r in data.get("ramps", {}).values():
        last = r["rows"][-1]
        text += (f" The hard case's ramp in {r['increments']} increments at {r['n']}^3 (`python -m bench.studies.pull_in "
                 f"--ramp {r['increments']} --n {r['n']}`) reaches {last['b_mT']:.0f} mT at F33 = {last['F33']:.3f} "
                 f"with the closest gap at {last['gap_voxels']:.2f} voxels in its last full increment")
        # where the cut-backs of the next increment got to: the stop message's last converged time and gap
        t = re.search(r"\(t = ([0-9.eE+-]+) s", r.get("error") or "")
        g = re.search(r"([0-9.]+) voxel \([0-9.]+ of the contact distance\) at the last converged", r.get("error") or "")
        if t and g:
            from bench import cases as hc
            from bench.studies.pull_in import RAMP_DURATION
            b_stop = float(t.group(1)) / RAMP_DURATION * hc.SATURATION_B * 1000.0
            text += f", cut back to {b_stop:.1f} mT with the gap at {float(g.group(1)):.2f} voxels,"
        text += f" before it stops ({r['stop_cause']}): a continuous, steep path into near-contact."
    if data.get("ramps"):
        text += (" So the 32^3 stop on its budget inside increment 3 is one of cost, not of the solver: at 16^3 the "
                 "same 20 increments, cut back, reach the gap at the grid's resolution.")
    return text


# ----------------------------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------------------------

def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "_worker":
        name, size, path = argv[1:4]
        return worker(name, size, path, int(argv[4]) if len(argv) > 4 else None)
    ap = argparse.ArgumentParser(prog="python -m bench.hard_cases", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="the quick size (8^3-12^3, paper loads), 50 s cap per case")
    ap.add_argument("--size", choices=("ci", "quick", "paper"), default=None,
                    help="case size (default: paper, or quick with --quick)")
    ap.add_argument("--cases", default=None, help="comma list of case names (default: every case of the size)")
    ap.add_argument("--cap", type=float, default=None, help="wall-clock cap per case (s)")
    ap.add_argument("--threads", type=int, default=None, help="threads per solve (default: fftmre's)")
    ap.add_argument("--list", action="store_true", help="build every case of the size and describe it; no solve")
    ap.add_argument("--report-only", action="store_true", help="only rewrite bench/STABILITY.md from the json")
    ap.add_argument("--json", default=RESULTS, help=argparse.SUPPRESS)
    ap.add_argument("--report", default=REPORT, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.report_only:
        write_report(_load(args.json), args.report)
        _say(f"wrote {args.report}")
        return 0
    size = args.size or ("quick" if args.quick else "paper")
    from bench import cases as hc
    names = hc.names(size)
    if args.cases:
        want = [c.strip() for c in args.cases.split(",") if c.strip()]
        unknown = [c for c in want if c not in hc.CASES]
        if unknown:
            ap.error(f"unknown case(s) {unknown}; known: {', '.join(hc.CASES)}")
        names = [n for n in want]
    if args.list:
        for n in names:
            t0 = time.perf_counter()
            line = hc.describe(n, size)
            _say(f"{n}: {line} [built in {time.perf_counter() - t0:.1f} s]")
        return 0
    cap = args.cap or CAPS[size]
    cmd = "python -m bench.hard_cases" + (" --quick" if args.quick and size == "quick" else f" --size {size}")
    if args.cases:
        cmd += f" --cases {args.cases}"
    if args.cap:
        cmd += f" --cap {args.cap:g}"
    if args.threads:
        cmd += f" --threads {args.threads}"
    machine = _machine()
    if args.cases:  # a partial rerun: keep the other cases of this size and say which command made what
        prev = _load(args.json).get("runs", {}).get(size)
        if prev:
            cmd = prev.get("command", "?") + "; then " + cmd
    _say(f"hard cases, size {size}: {len(names)} cases, cap {cap:g} s each")
    t0 = time.perf_counter()
    cases = {}
    for n in names:
        rec = run_case(n, size, cap, args.threads)
        # per case: a partial rerun mixes caps and commits in one table
        rec.update(cap=cap, commit=machine.get("commit"), dirty=bool(machine.get("fftmre_dirty")),
                   date=machine.get("date"))
        cases[n] = rec
        kr = rec["krylov"] + rec.get("krylov_not_accepted", 0)
        _say(f"  {n:28s} {'ok  ' if rec['converged'] else 'FAIL'} {rec['increments_done']}/{rec['increments_total']} "
             f"inc, {rec['newton']} Newton, {kr} Krylov, {rec['cutbacks']} cut-backs, {rec['wall']:.0f} s"
             + (f" - {rec['reason']}" if not rec["converged"] else ""))
        data = _load(args.json)
        data.setdefault("runs", {})
        prev = data["runs"].get(size, {}) if args.cases else {}
        merged = dict(prev.get("cases", {}))
        merged.update(cases)
        data["runs"][size] = {"command": cmd, "cap": cap, "machine": machine, "elapsed": time.perf_counter() - t0,
                              "cases": merged}
        _save(data, args.json)
        write_report(data, args.report)
    _say(f"done in {time.perf_counter() - t0:.0f} s -> {args.json}, {args.report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
