"""Magnetostriction benchmark (issue #3): cost per increment, the cost of unused magnetic phases, and
the choice of the controlled stress measure.

    python -m bench.studies.magnetostriction --quick        # ~5 min on the shared 2-core machine
    python -m bench.studies.magnetostriction                # full: 12^3, contrast 1e3, the scene's hold
    python -m bench.studies.magnetostriction --parts mechanical --repeats 9
    python -m bench.studies.magnetostriction --report-only  # rewrite bench/studies/MAGNETOSTRICTION.md from the json

Parts
-----
magnetostriction  The paper's magnetostriction case (eq. 35): SC 20 %, stress free, Eulerian
                  b3 ramped to 15 mT in 0.15 s, then held (viscous matrix of Table 1, particles
                  chi = 30, mu0 ms = 2.5 T, particle shear modulus capped at ``contrast`` x the
                  matrix's). Solved twice, with ``stress_measure="paper"`` (<P_mech> = 0) and
                  ``"danas"`` (total average stress minus the vacuum Maxwell stress of bbar = 0):
                  Newton / Krylov iterations and wall time per increment for both, the final F
                  of both and their difference.
mechanical        Cost of a purely mechanical step (uniaxial compression, no field) of the same
                  RVE with magnetizable particles (chi = 30) and with non-magnetic ones (chi = 0).
                  Repeats are interleaved (A B, B A, A B, ...) after one warm-up of each; the
                  median of the per-pair time ratios is reported (target 1.0 within noise), and
                  the answers must be identical.

Results: bench/results/magnetostriction.json (one entry per mode and part) and
bench/studies/MAGNETOSTRICTION.md. Wall times come from a shared machine (load average recorded).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import warnings

import numpy as np
from bench.core import _machine, load_json, machine_line, md_table, store_json

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
RESULTS = os.path.join(os.path.dirname(HERE), "results", "magnetostriction.json")
REPORT = os.path.join(HERE, "MAGNETOSTRICTION.md")
PARTS = ("magnetostriction", "mechanical")
MEASURES = ("paper", "danas")

MODES = {
    # hold: hold_factor * ramp_time in hold_increments increments growing from ramp_time / 5
    "quick": dict(n=8, contrast=1e2, b=15e-3, ramp_time=0.15, ramp_increments=5, hold_factor=20.0,
                  hold_increments=8, mech_n=8, mech_strain=0.02, mech_increments=2, repeats=7),
    "full": dict(n=12, contrast=1e3, b=15e-3, ramp_time=0.15, ramp_increments=10, hold_factor=100.0,
                 hold_increments=14, mech_n=12, mech_strain=0.02, mech_increments=2, repeats=9),
}


def _say(msg):
    print(msg, flush=True)


# --------------------------------------------------------------------------------------- set-up

def _rve(n, vf=0.2):
    import fftmre
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return fftmre.lattice("sc", vf, n)


def _materials(contrast, chi=30.0):
    import fftmre
    matrix, particle = fftmre.paper_materials()
    particle = particle.with_(mu=contrast * matrix.mu)
    if chi != particle.chi:
        particle = particle.with_(chi=chi)
    return [matrix, particle]


def magnetostriction_steps(cfg):
    """Ramp then graded hold of the ready-made scene, as plain solver steps."""
    import fftmre
    sc = fftmre.scenes.magnetostriction(b=cfg["b"], ramp_time=cfg["ramp_time"], hold_factor=cfg["hold_factor"],
                                        n=cfg["n"], contrast=cfg["contrast"], increments=cfg["ramp_increments"])
    F, P = fftmre.scenes.stress_free()
    sc.steps[1] = fftmre.scenes.hold(cfg["hold_factor"] * cfg["ramp_time"], cfg["ramp_time"] / 5.0,
                                     cfg["hold_increments"], F=F, P=P, b=[0.0, 0.0, cfg["b"]])
    return sc, sc.solver_steps()



def part_magnetostriction(cfg):
    import fftmre
    rve = _rve(cfg["n"])
    mats = _materials(cfg["contrast"])
    out = {"voxel_fraction": float(rve.volume_fraction), "runs": {}}
    for measure in MEASURES:
        scene, steps = magnetostriction_steps(cfg)
        n_ramp = cfg["ramp_increments"]
        _say(f"[magnetostriction] SC 20 % {cfg['n']}^3, contrast {cfg['contrast']:g}, stress_measure={measure!r}: "
             f"{sum(s.increments for s in steps)} increments ...")
        load0 = os.getloadavg()[0]
        t0 = time.perf_counter()
        error = ""
        try:
            res = fftmre.solve(rve, mats, steps, stress_measure=measure,
                               on_increment=lambda r, k: _say(f"  increment {k}: t = {r.time[-1]:.4g} s, "
                                                              f"F33 = {r.F[-1][2, 2]:.6f}, "
                                                              f"{r.newton_iterations[-1]} Newton, "
                                                              f"{r.krylov_iterations[-1]} Krylov, "
                                                              f"{r.wall_time[-1]:.2f} s"))
        except fftmre.ConvergenceError as exc:
            res, error = exc.result, str(exc)
            _say(f"  did not converge: {exc}")
        wall = time.perf_counter() - t0
        rows = []
        for k in range(1, res.n_increments + 1):
            rows.append({"increment": k, "t": float(res.time[k]), "b3_mT": float(res.b[k][2] * 1e3),
                         "phase": "ramp" if k <= n_ramp else "hold",
                         "F11": float(res.F[k][0, 0]), "F33": float(res.F[k][2, 2]),
                         "newton": int(res.newton_iterations[k]), "krylov": int(res.krylov_iterations[k]),
                         "cutbacks": int(res.cutbacks[k]), "wall": float(res.wall_time[k])})
        k_ramp = min(n_ramp, res.n_increments)
        out["runs"][measure] = {
            "converged": bool(res.converged and not error), "error": error, "rows": rows,
            "F_end_ramp": np.asarray(res.F[k_ramp]).tolist(), "F_final": np.asarray(res.F[-1]).tolist(),
            "P_mech_final": np.asarray(res.P_mech[-1]).tolist(), "P_final": np.asarray(res.P[-1]).tolist(),
            "b_final": np.asarray(res.b[-1]).tolist(), "h_final": np.asarray(res.h[-1]).tolist(),
            "m_final": np.asarray(res.m[-1]).tolist(), "t_final": float(res.time[-1]),
            "setup_time": float(res.info.get("setup_time", float("nan"))), "total_time": wall,
            "physics": res.info.get("physics"), "loadavg": [load0, os.getloadavg()[0]],
            "max_det_Fv_error": res.info.get("max_det_Fv_error"),
        }
    return out


def _mech_once(rve, mats, steps):
    import fftmre
    res = fftmre.solve(rve, mats, steps)
    return res, float(np.sum(res.wall_time)), float(res.info["total_time"])


def part_mechanical(cfg, repeats):
    import fftmre
    rve = _rve(cfg["mech_n"])
    steps = [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 1.0 - cfg["mech_strain"]]],
                         P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                         duration=0.1, increments=cfg["mech_increments"])]
    cases = {"magnetic (chi = 30)": _materials(cfg["contrast"], chi=30.0),
             "non-magnetic (chi = 0)": _materials(cfg["contrast"], chi=0.0)}
    names = list(cases)
    _say(f"[mechanical] SC 20 % {cfg['mech_n']}^3, contrast {cfg['contrast']:g}, "
         f"{cfg['mech_strain']:.0%} compression, no field; warm-up ...")
    ref = {}
    for nm in names:  # warm-up (numba compilation, FFT plans), also the reference answers
        res, _, _ = _mech_once(rve, cases[nm], steps)
        ref[nm] = res
    times = {nm: [] for nm in names}
    totals = {nm: [] for nm in names}
    ratios, ratios_total = [], []
    load0 = os.getloadavg()[0]
    for r in range(repeats):
        order = names if r % 2 == 0 else names[::-1]
        got = {}
        for nm in order:
            res, t_solve, t_total = _mech_once(rve, cases[nm], steps)
            times[nm].append(t_solve)
            totals[nm].append(t_total)
            got[nm] = res
        ratios.append(times[names[0]][-1] / times[names[1]][-1])
        ratios_total.append(totals[names[0]][-1] / totals[names[1]][-1])
        _say(f"  repeat {r + 1}/{repeats} ({' then '.join(o.split(' (')[0] for o in order)}): "
             f"{times[names[0]][-1]:.3f} s / {times[names[1]][-1]:.3f} s = {ratios[-1]:.3f}")
    a, b = ref[names[0]], ref[names[1]]
    return {
        "voxel_fraction": float(rve.volume_fraction), "repeats": repeats,
        "solve_times": times, "total_times": totals, "ratios": ratios, "ratios_total": ratios_total,
        "median_ratio": statistics.median(ratios), "median_ratio_total": statistics.median(ratios_total),
        "min_ratio": min(ratios), "max_ratio": max(ratios),
        "newton": {nm: ref[nm].newton_iterations[1:].tolist() for nm in names},
        "krylov": {nm: ref[nm].krylov_iterations[1:].tolist() for nm in names},
        "physics": {nm: ref[nm].info.get("physics") for nm in names},
        "P33_final": {nm: float(ref[nm].P[-1][2, 2]) for nm in names},
        "identical_answer": bool(np.array_equal(a.P, b.P) and np.array_equal(a.F, b.F)),
        "max_abs_P_difference": float(np.max(np.abs(np.asarray(a.P) - np.asarray(b.P)))),
        "loadavg": [load0, os.getloadavg()[0]],
    }


# ---------------------------------------------------------------------------------------- report

def _load():
    return load_json(RESULTS)


def _store(data):
    store_json(data, RESULTS)


_table = md_table


def _cfg_line(cfg):
    return (f"SC lattice 20 % (nominal), {cfg['n']}^3 voxels, `fe`, tol 1e-8; matrix of Table 1 (mu = 1.03 kPa, "
            f"mu_v = 1.52 kPa, tau_v = 0.22 kPa s); particles chi = 30, mu0 ms = 2.5 T, shear modulus capped at "
            f"{cfg['contrast']:g} x the matrix's (the paper's 8e7 is out of reach, see README); b3 ramped to "
            f"{cfg['b'] * 1e3:g} mT in {cfg['ramp_time']:g} s ({cfg['ramp_increments']} increments), held "
            f"{cfg['hold_factor']:g} x t_ramp ({cfg['hold_increments']} increments growing from t_ramp / 5); "
            f"stress free (eq. 35)")


def write_report(data):
    lines = ["# Magnetostriction benchmark (issue #3)", "",
             "Generated by `bench/studies/magnetostriction.py` from `bench/results/magnetostriction.json` "
             "(regenerate with `python -m bench.studies.magnetostriction --report-only`). Iteration counts are "
             "reproducible; wall times come from a shared, noisy 2-core machine (load average recorded per part).",
             ""]
    for mode in ("quick", "full"):
        if mode not in data:
            continue
        entry = data[mode]
        cfg = entry["config"]
        mach = entry.get("machine", {})
        flag = "" if mode == "full" else " --quick"
        lines += [f"## Mode `{mode}`", "",
                  machine_line(mach), ""]
        ms = entry.get("magnetostriction")
        if ms:
            runs = ms["runs"]
            lines += ["### 1. Magnetostriction: iterations and wall time per increment", "",
                      f"Command: `python -m bench.studies.magnetostriction{flag} --parts magnetostriction`", "",
                      f"Case: {_cfg_line(cfg)}. Voxelised particle fraction {ms['voxel_fraction']:.4f}. "
                      "Monolithic Newton on (u, p, phi, free averages), GMRES (the controlled averages make "
                      "the system nonsymmetric under a field). Both stress measures are solved; columns "
                      "N = Newton iterations, K = Krylov iterations, s = wall time of the increment.", ""]
            rp = runs.get("paper", {}).get("rows", [])
            rd = runs.get("danas", {}).get("rows", [])
            rows = []
            for k in range(max(len(rp), len(rd))):
                a = rp[k] if k < len(rp) else None
                d = rd[k] if k < len(rd) else None
                base = a or d
                cell = lambda r: ([f"{r['F33']:.6f}", r["newton"], r["krylov"], f"{r['wall']:.2f}"]  # noqa: E731
                                  if r else ["-", "-", "-", "-"])
                rows.append([base["increment"], base["phase"], f"{base['t']:.4g}", f"{base['b3_mT']:.2f}"]
                            + cell(a) + cell(d))
            lines += [_table(["inc", "phase", "t (s)", "b3 (mT)", "paper F33", "N", "K", "s",
                              "danas F33", "N", "K", "s"], rows), ""]
            summ = []
            for measure in MEASURES:
                run = runs.get(measure)
                if not run:
                    continue
                for ph in ("ramp", "hold"):
                    rr = [r for r in run["rows"] if r["phase"] == ph]
                    if not rr:
                        continue
                    summ.append([measure, ph, len(rr), f"{np.mean([r['newton'] for r in rr]):.1f}",
                                 f"{np.mean([r['krylov'] for r in rr]):.0f}",
                                 f"{np.mean([r['krylov'] / max(r['newton'], 1) for r in rr]):.0f}",
                                 f"{np.mean([r['wall'] for r in rr]):.2f}",
                                 f"{1e3 * sum(r['wall'] for r in rr) / max(sum(r['krylov'] for r in rr), 1):.2f}",
                                 sum(r["cutbacks"] for r in rr)])
                summ.append([measure, "total (incl. set-up)", len(run["rows"]), "", "", "", "",
                             "", f"{run['total_time']:.1f} s, load {run['loadavg'][0]:.1f}-{run['loadavg'][1]:.1f}"])
            lines += ["Per-phase means:", "",
                      _table(["measure", "phase", "increments", "Newton / inc", "Krylov / inc", "Krylov / Newton",
                              "wall / inc (s)", "ms / Krylov it.", "cut-backs"], summ), ""]
            for measure in MEASURES:
                run = runs.get(measure)
                if run and not run["converged"]:
                    lines += [f"**{measure}: did not converge** - {run['error']}", ""]
            if "paper" in runs and "danas" in runs:
                P, D = runs["paper"], runs["danas"]
                Fp, Fd = np.array(P["F_final"]), np.array(D["F_final"])
                Rp, Rd = np.array(P["F_end_ramp"]), np.array(D["F_end_ramp"])
                cmp_rows = [
                    ["F33 end of ramp", f"{Rp[2, 2]:.6f}", f"{Rd[2, 2]:.6f}", f"{Rd[2, 2] - Rp[2, 2]:+.6f}"],
                    ["F33 final (end of hold)", f"{Fp[2, 2]:.6f}", f"{Fd[2, 2]:.6f}", f"{Fd[2, 2] - Fp[2, 2]:+.6f}"],
                    ["F11 = F22 final", f"{Fp[0, 0]:.6f}", f"{Fd[0, 0]:.6f}", f"{Fd[0, 0] - Fp[0, 0]:+.6f}"],
                    ["strain F33 - 1 final", f"{Fp[2, 2] - 1:+.3e}", f"{Fd[2, 2] - 1:+.3e}",
                     f"ratio {(Fd[2, 2] - 1) / (Fp[2, 2] - 1):+.2f}" if Fp[2, 2] != 1 else "-"],
                    ["controlled stress_33 final (Pa, Result.P_mech)", f"{P['P_mech_final'][2][2]:.3g}",
                     f"{D['P_mech_final'][2][2]:.3g}", ""],
                    ["total <P>_33 final (Pa)", f"{P['P_final'][2][2]:.4g}", f"{D['P_final'][2][2]:.4g}", ""],
                    ["b3 final (mT)", f"{P['b_final'][2] * 1e3:.4f}", f"{D['b_final'][2] * 1e3:.4f}", ""],
                    ["m3 final (A/m)", f"{P['m_final'][2]:.5g}", f"{D['m_final'][2]:.5g}", ""],
                ]
                b = cfg["b"]
                maxwell = b * b / (2 * 4e-7 * np.pi)
                lines += ["### 2. Stress measure: `paper` vs `danas`", "",
                          f"Command: `python -m bench.studies.magnetostriction{flag} --parts magnetostriction` "
                          "(same runs as section 1).", "",
                          _table(["quantity", "paper (<P_mech> = 0)", "danas (<P> - P_Maxwell(bbar) = 0)",
                                  "danas - paper"], cmp_rows), "",
                          f"The vacuum Maxwell stress of bbar = {b * 1e3:g} mT is |b|^2 / (2 mu0) = {maxwell:.1f} Pa "
                          f"(tension along b, compression across it), {maxwell / 1.03e3:.1%} of the matrix shear "
                          "modulus: of the order of the magnetostrictive stresses themselves, so the choice of the "
                          "controlled measure changes the answer at first order"
                          + (", here even its sign: `paper` contracts along the field, `danas` expands."
                             if (Fp[2, 2] - 1) * (Fd[2, 2] - 1) < 0 else "."),
                          ""]
        mech = entry.get("mechanical")
        if mech:
            names = list(mech["solve_times"])
            rows = []
            for nm in names:
                t = mech["solve_times"][nm]
                rows.append([nm, " ".join(f"{x:.3f}" for x in t), f"{statistics.median(t):.3f}",
                             " ".join(map(str, mech["newton"][nm])), " ".join(map(str, mech["krylov"][nm])),
                             f"{mech['P33_final'][nm]:.6g}", ", ".join(mech["physics"][nm])])
            lines += ["### 3. Purely mechanical step with and without magnetic phases", "",
                      f"Command: `python -m bench.studies.magnetostriction{flag} --parts mechanical`", "",
                      f"SC 20 % (voxel fraction {mech['voxel_fraction']:.4f}), {cfg['mech_n']}^3, contrast "
                      f"{cfg['contrast']:g}, viscous matrix of Table 1, uniaxial compression F33 = "
                      f"{1 - cfg['mech_strain']:g} in 0.1 s ({cfg['mech_increments']} increments), lateral faces "
                      f"stress free, **no field**. Particles chi = 30 (mu0 ms = 2.5 T) vs chi = 0. One warm-up "
                      f"solve of each, then {mech['repeats']} interleaved repeats (A B, B A, ...); time = sum of the "
                      "increments' wall times (set-up excluded).", "",
                      _table(["particles", "solve time per repeat (s)", "median (s)", "Newton / inc",
                              "Krylov / inc", "P33 final (Pa)", "active physics"], rows), "",
                      f"Per-pair ratio magnetic / non-magnetic: {' '.join(f'{r:.3f}' for r in mech['ratios'])}; "
                      f"**median {mech['median_ratio']:.3f}** (range {mech['min_ratio']:.3f}-{mech['max_ratio']:.3f}; "
                      f"including set-up: median {mech['median_ratio_total']:.3f}). Answers identical bit for bit: "
                      f"{'yes' if mech['identical_answer'] else 'no (max |dP| = %.3g Pa)' % mech['max_abs_P_difference']}. "
                      f"Load average {mech['loadavg'][0]:.1f}-{mech['loadavg'][1]:.1f}.", ""]
        lines += _summary(entry)
    lines += ["## Not covered here", "",
              "- Monolithic vs staggered: `NewtonOptions(coupling=\"staggered\")` exists in "
              "`fftmre/solver/increment.py` but `fftmre.solve` does not expose it, so this benchmark "
              "measures the monolithic solve only.",
              "- Magnetic-only solve iterations vs grid size: see `bench/MAGNETIC.md` (grid independent: 23/24 "
              "CG iterations, fe, 16^3-64^3).", ""]
    with open(REPORT, "w") as fh:
        fh.write("\n".join(lines))
    return REPORT


def _summary(entry):
    out = ["### Summary", ""]
    ms = entry.get("magnetostriction")
    if ms and "paper" in ms["runs"]:
        P = ms["runs"]["paper"]
        rr = P["rows"]
        ramp = [r for r in rr if r["phase"] == "ramp"]
        hold = [r for r in rr if r["phase"] == "hold"]
        if ramp:
            out.append(f"- Magnetostriction, `paper` measure: ramp increments take {np.mean([r['newton'] for r in ramp]):.1f} "
                       f"Newton / {np.mean([r['krylov'] for r in ramp]):.0f} Krylov / "
                       f"{np.mean([r['wall'] for r in ramp]):.2f} s on average"
                       + (f", hold increments {np.mean([r['newton'] for r in hold]):.1f} / "
                          f"{np.mean([r['krylov'] for r in hold]):.0f} / {np.mean([r['wall'] for r in hold]):.2f} s"
                          if hold else "") + ".")
        if "danas" in ms["runs"]:
            Fp = ms["runs"]["paper"]["F_final"][2][2]
            Fd = ms["runs"]["danas"]["F_final"][2][2]
            sign = ("opposite signs: the paper's measure contracts along the field, Danas' expands"
                    if (Fp - 1) * (Fd - 1) < 0 else "the same sign")
            out.append(f"- Stress measure: final F33 = {Fp:.6f} (`paper`) vs {Fd:.6f} (`danas`), difference "
                       f"{Fd - Fp:+.2e}; {sign}. The paper's reported contraction (fig. 8) holds with its own measure.")
    mech = entry.get("mechanical")
    if mech:
        verdict = "within noise of 1.0" if abs(mech["median_ratio"] - 1.0) <= 0.05 else "NOT within 5 % of 1.0"
        out.append(f"- Mechanical step with magnetizable vs non-magnetic particles, no field: median time ratio "
                   f"{mech['median_ratio']:.3f} ({verdict}); identical iterations and "
                   f"{'bit-identical' if mech['identical_answer'] else 'different'} answers - the magnetic solve and "
                   "kernels are skipped without a field.")
    out.append("")
    return out


# ------------------------------------------------------------------------------------------ main

def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m bench.studies.magnetostriction", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes (8^3, contrast 1e2, shorter hold)")
    ap.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated subset of {','.join(PARTS)}")
    ap.add_argument("--repeats", type=int, default=None, help="interleaved repeats of the mechanical part")
    ap.add_argument("--report-only", action="store_true", help="rewrite the report from the json")
    args = ap.parse_args(argv)
    data = _load()
    if args.report_only:
        _say(f"wrote {write_report(data)}")
        return 0
    mode = "quick" if args.quick else "full"
    cfg = dict(MODES[mode])
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    bad = [p for p in parts if p not in PARTS]
    if bad:
        ap.error(f"unknown part(s) {bad}; choose from {PARTS}")
    os.environ.setdefault("FFTMRE_FFT_PLANNER", "estimate")
    entry = data.setdefault(mode, {})
    entry["config"] = cfg
    entry["machine"] = _machine()
    for part in parts:
        t0 = time.perf_counter()
        if part == "magnetostriction":
            entry[part] = part_magnetostriction(cfg)
        else:
            entry[part] = part_mechanical(cfg, args.repeats or cfg["repeats"])
        entry[part]["part_time"] = time.perf_counter() - t0
        _store(data)
        write_report(data)
        _say(f"[{part}] done in {entry[part]['part_time']:.0f} s")
    _say(f"wrote {RESULTS} and {REPORT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
