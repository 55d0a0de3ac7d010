"""Viscous matrix benchmark and study (issue #4): cost of the viscous branch, relaxation time versus
particle content, det Fv drift of the two viscous updates.

    python -m bench.studies.viscous_study --quick         # ~10 min on the shared 2-core machine
    python -m bench.studies.viscous_study                 # full: 16^3, 20 random particles, contrast 1e3
    python -m bench.studies.viscous_study --parts relaxation --micro sc,bcc
    python -m bench.studies.viscous_study --report-only   # rewrite bench/studies/VISCOUS_STUDY.md and the plot

Parts
-----
cost        One increment (F33: 1 -> 0.99 in 0.02 s from rest, stress-free lateral faces) of an SC
            20 % RVE with the Table 1 matrix (mu_v = 1.52 kPa) and with its branch removed
            (mu_v = 0). Interleaved repeats after a warm-up; the viscous return map
            (``fftmre.materials.viscous.isochoric_branch``) and the application of its stored
            algorithmic tangent are timed by wrapping them (the package is not modified), which
            gives the share of the increment's time they take.
relaxation  Compression relaxation (paper section 4.3; ``fftmre.scenes.compression_relaxation``):
            F33 to 0.95 in 0.1 s (5 increments), lateral faces stress free, then held 2 s (12
            increments growing geometrically). Characteristic relaxation time of the P33 hold
            history by ``fftmre.relaxation_time`` (t_relax: time after the ramp from which P33 stays
            within 1 % of its steady value; tau: fitted exponential time constant) for particle
            volume fractions 0, 10, 20, 30 % of SC, BCC and random RVEs. Table + plot; the paper
            reports a growth of up to ~40 % with the particle content.
detfv       det Fv drift of ``viscous_update="backward_euler"`` (the paper's) vs ``"exponential"``:
            on the SC 20 % compression relaxation above, and on a homogeneous matrix cell at
            dt = 0.02, 0.01, 0.005 s (uniform increments, ramp 0.1 s + hold 2 s) to show the order.

Results: bench/results/viscous_study.json, bench/results/viscous_study_relaxation.png and
bench/studies/VISCOUS_STUDY.md.
"""
from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import subprocess
import sys
import time
import warnings

from bench.core import load_json, machine_line, md_table, store_json

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
RESULTS = os.path.join(os.path.dirname(HERE), "results", "viscous_study.json")
PLOT = os.path.join(os.path.dirname(HERE), "results", "viscous_study_relaxation.png")
REPORT = os.path.join(HERE, "VISCOUS_STUDY.md")
PARTS = ("cost", "relaxation", "detfv")
MICROS = ("sc", "bcc", "random")
FRACTIONS = (0.0, 0.1, 0.2, 0.3)

MODES = {
    "quick": dict(n=8, contrast=1e2, random_particles=6, cost_n=8, repeats=5, strain=0.05, ramp_time=0.1,
                  hold_time=2.0, ramp_increments=5, hold_increments=12, homog_dts=(0.02, 0.01, 0.005)),
    "full": dict(n=16, contrast=1e3, random_particles=20, cost_n=16, repeats=7, strain=0.05, ramp_time=0.1,
                 hold_time=2.0, ramp_increments=5, hold_increments=12, homog_dts=(0.02, 0.01, 0.005, 0.0025)),
}


def _say(msg):
    print(msg, flush=True)


def _machine():
    import numba
    cpu = ""
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), "")
    except OSError:
        pass
    commit, dirty = "", None
    try:  # read-only git queries
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                text=True).stdout.strip()
        dirty = subprocess.run(["git", "diff-index", "--quiet", "HEAD", "--", "fftmre"], cwd=ROOT,
                               capture_output=True).returncode != 0
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
            "numba": numba.__version__, "commit": commit, "fftmre_dirty": dirty,
            "date": time.strftime("%Y-%m-%d %H:%M:%S")}


# --------------------------------------------------------------------------------------- set-up

def make_rve(micro, vf, n, particles=20, seed=0):
    """The RVE of the study; vf = 0 is the homogeneous matrix cell."""
    import fftmre
    if vf == 0:
        return fftmre.RVE.from_phase_map(np.zeros((n, n, n), dtype=np.int8))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if micro == "random":
            return fftmre.random_spheres(n, particles, vf, min_gap=0.1, seed=seed)
        return fftmre.lattice(micro, vf, n)


def materials(contrast, mu_v=None):
    import fftmre
    matrix, particle = fftmre.paper_materials()
    if mu_v is not None:
        matrix = matrix.with_(mu_v=mu_v)
    return [matrix, particle.with_(mu=contrast * matrix.mu, chi=0.0)]


def relaxation_steps(cfg):
    """Compression relaxation of the ready-made scene (ramp + graded hold), as plain solver steps."""
    import fftmre
    sc = fftmre.scenes.compression_relaxation(strain=cfg["strain"], ramp_time=cfg["ramp_time"],
                                              hold_time=cfg["hold_time"], microstructure="sc", volume_fraction=0.2,
                                              n=cfg["n"], increments=cfg["ramp_increments"], contrast=cfg["contrast"])
    F, P = fftmre.scenes.uniaxial_F(1.0 - cfg["strain"])
    sc.steps[1] = fftmre.scenes.hold(cfg["hold_time"], cfg["ramp_time"] / 4.0, cfg["hold_increments"], F=F, P=P)
    return sc.solver_steps()


# ----------------------------------------------------------------------------------------- cost

class _Timers:
    """Wrap the viscous kernels that fftmre.materials.model calls through module attributes."""

    def __init__(self):
        import fftmre.materials.neohooke as nh
        import fftmre.materials.viscous as vb
        self.nh, self.vb = nh, vb
        self.orig_branch = vb.isochoric_branch
        self.orig_tangent = nh.stored_tangent_apply
        self.reset()

    def reset(self):
        self.t = {"return_map": 0.0, "viscous_tangent": 0.0}
        self.calls = {"return_map": 0, "viscous_tangent": 0}

    def __enter__(self):
        def branch(*a, **k):
            t0 = time.perf_counter()
            try:
                return self.orig_branch(*a, **k)
            finally:
                self.t["return_map"] += time.perf_counter() - t0
                self.calls["return_map"] += 1

        def tangent(A, pts, dF, dP, accumulate, *rest, **k):
            if not accumulate:  # elastic stored tangents (svk, compressible): not the branch
                return self.orig_tangent(A, pts, dF, dP, accumulate, *rest, **k)
            t0 = time.perf_counter()
            try:
                return self.orig_tangent(A, pts, dF, dP, accumulate, *rest, **k)
            finally:
                self.t["viscous_tangent"] += time.perf_counter() - t0
                self.calls["viscous_tangent"] += 1

        self.vb.isochoric_branch = branch
        self.nh.stored_tangent_apply = tangent
        return self

    def __exit__(self, *exc):
        self.vb.isochoric_branch = self.orig_branch
        self.nh.stored_tangent_apply = self.orig_tangent
        return False


def part_cost(cfg, repeats):
    import fftmre
    rve = make_rve("sc", 0.2, cfg["cost_n"])
    steps = [fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.99]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                         duration=0.02, increments=1)]
    cases = {"viscous (mu_v = 1.52 kPa)": materials(cfg["contrast"]),
             "elastic (mu_v = 0)": materials(cfg["contrast"], mu_v=0.0)}
    names = list(cases)
    _say(f"[cost] SC 20 % {cfg['cost_n']}^3, contrast {cfg['contrast']:g}, one increment F33 -> 0.99 in 0.02 s; "
         f"warm-up ...")
    for nm in names:
        fftmre.solve(rve, cases[nm], steps)
    rec = {nm: {"wall": [], "return_map": [], "viscous_tangent": [], "newton": None, "krylov": None,
                "P33": None, "calls": None} for nm in names}
    load0 = os.getloadavg()[0]
    with _Timers() as tm:
        for r in range(repeats):
            order = names if r % 2 == 0 else names[::-1]
            for nm in order:
                tm.reset()
                res = fftmre.solve(rve, cases[nm], steps)
                d = rec[nm]
                d["wall"].append(float(res.wall_time[1]))
                d["return_map"].append(tm.t["return_map"])
                d["viscous_tangent"].append(tm.t["viscous_tangent"])
                d["newton"], d["krylov"] = int(res.newton_iterations[1]), int(res.krylov_iterations[1])
                d["P33"] = float(res.P[1][2, 2])
                d["calls"] = dict(tm.calls)
            _say(f"  repeat {r + 1}/{repeats}: " + ", ".join(f"{nm.split(' (')[0]} {rec[nm]['wall'][-1]:.3f} s"
                                                             for nm in names))
    out = {"voxel_fraction": float(rve.volume_fraction), "repeats": repeats, "cases": rec,
           "loadavg": [load0, os.getloadavg()[0]]}
    for nm in names:
        d = rec[nm]
        d["median_wall"] = statistics.median(d["wall"])
        d["ms_per_krylov"] = 1e3 * d["median_wall"] / max(d["krylov"], 1)
        shares = [(a + b) / w for a, b, w in zip(d["return_map"], d["viscous_tangent"], d["wall"])]
        d["share_return_map"] = statistics.median(a / w for a, w in zip(d["return_map"], d["wall"]))
        d["share_viscous_tangent"] = statistics.median(b / w for b, w in zip(d["viscous_tangent"], d["wall"]))
        d["share_viscous_total"] = statistics.median(shares)
    v, e = rec[names[0]], rec[names[1]]
    out["median_ratio"] = statistics.median(a / b for a, b in zip(v["wall"], e["wall"]))
    out["ratio_per_krylov"] = v["ms_per_krylov"] / e["ms_per_krylov"]
    return out


# ----------------------------------------------------------------------------------- relaxation

def run_relaxation(micro, vf, cfg, viscous_update="backward_euler", record_detfv=False):
    import fftmre
    rve = make_rve(micro, vf, cfg["n"], particles=cfg["random_particles"])
    mats = materials(cfg["contrast"])
    steps = relaxation_steps(cfg)
    det_hist = []

    def on_inc(r, k):
        if record_detfv:
            ck = r.checkpoint()
            det_hist.append(max((float(np.abs(np.linalg.det(v) - 1.0).max()) for key, v in ck.items()
                                 if key.startswith("Fv_")), default=0.0))

    t0 = time.perf_counter()
    row = {"micro": micro if vf > 0 else "homogeneous", "vf_nominal": vf, "vf_voxel": float(rve.volume_fraction),
           "n": cfg["n"], "viscous_update": viscous_update}
    try:
        res = fftmre.solve(rve, mats, steps, viscous_update=viscous_update, on_increment=on_inc)
        row["converged"] = True
    except fftmre.ConvergenceError as exc:
        res = exc.result
        row.update(converged=False, error=str(exc))
    row["wall"] = time.perf_counter() - t0
    row["t"] = np.asarray(res.time).tolist()
    row["P33"] = np.asarray(res.P)[:, 2, 2].tolist()
    row["newton"] = int(np.sum(res.newton_iterations))
    row["krylov"] = int(np.sum(res.krylov_iterations))
    row["max_det_Fv_error"] = res.info.get("max_det_Fv_error")
    if record_detfv:
        row["det_Fv_history"] = det_hist
    if row["converged"]:
        try:
            rx = fftmre.relaxation_time(res.time, np.asarray(res.P)[:, 2, 2], hold_start=cfg["ramp_time"])
            row.update(t_relax=rx.t_relax, tau=rx.tau, tau_std=rx.tau_std, s0=rx.s0, s_inf=rx.s_inf,
                       steady=rx.steady, t_relax_source=rx.t_relax_source)
        except ValueError as exc:
            row["relaxation_error"] = str(exc)
    return row


def part_relaxation(cfg, micros):
    rows = []
    _say(f"[relaxation] {cfg['n']}^3, contrast {cfg['contrast']:g}: homogeneous reference ...")
    rows.append(run_relaxation("homogeneous", 0.0, cfg))
    _say(_row_line(rows[-1]))
    for micro in micros:
        for vf in FRACTIONS[1:]:
            _say(f"[relaxation] {micro} {vf:.0%} ...")
            rows.append(run_relaxation(micro, vf, cfg))
            _say(_row_line(rows[-1]))
    return {"rows": rows, "micros": list(micros)}


def _row_line(r):
    if "t_relax" in r:
        return (f"  {r['micro']} vf {r['vf_voxel']:.3f}: t_relax = {r['t_relax']:.4f} s, tau = {r['tau']:.4f} s, "
                f"P33 {r['s0']:.1f} -> {r['s_inf']:.1f} Pa ({r['wall']:.0f} s, {r['krylov']} Krylov)")
    return f"  {r['micro']} vf {r['vf_voxel']:.3f}: {r.get('error') or r.get('relaxation_error')}"


# ---------------------------------------------------------------------------------------- detFv

def _homogeneous_drift(dt, update):
    import fftmre
    rve = fftmre.RVE.from_phase_map(np.zeros((2, 2, 2), dtype=np.int8))
    matrix, _ = fftmre.paper_materials()
    F, P = [["x", "x", "x"], [0, "x", "x"], [0, 0, 0.95]], [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]
    steps = [fftmre.Step(F=F, P=P, duration=0.1, increments=int(round(0.1 / dt))),
             fftmre.Step(F=F, P=P, duration=2.0, increments=int(round(2.0 / dt)))]
    res = fftmre.solve(rve, [matrix], steps, viscous_update=update)
    out = {"dt": dt, "update": update, "max_det_Fv_error": res.info.get("max_det_Fv_error"),
           "P33_end_ramp": float(res.P[int(round(0.1 / dt))][2, 2]), "P33_final": float(res.P[-1][2, 2])}
    try:  # the time-step bias of the relaxation time (same definition as the relaxation part)
        rx = fftmre.relaxation_time(res.time, np.asarray(res.P)[:, 2, 2], hold_start=0.1)
        out.update(t_relax=rx.t_relax, tau=rx.tau)
    except ValueError as exc:
        out["relaxation_error"] = str(exc)
    return out


def part_detfv(cfg, relaxation_rows=None):
    out = {"homogeneous": [], "rve": {}}
    for dt in cfg["homog_dts"]:
        for upd in ("backward_euler", "exponential"):
            _say(f"[detfv] homogeneous matrix, dt = {dt:g} s, {upd} ...")
            out["homogeneous"].append(_homogeneous_drift(dt, upd))
            _say(f"  max |det Fv - 1| = {out['homogeneous'][-1]['max_det_Fv_error']:.3e}")
    for upd in ("backward_euler", "exponential"):
        _say(f"[detfv] SC 20 % compression relaxation, {upd} ...")
        row = run_relaxation("sc", 0.2, cfg, viscous_update=upd, record_detfv=True)
        out["rve"][upd] = row
        _say(f"  max |det Fv - 1| = {row['max_det_Fv_error']:.3e}; " + _row_line(row).strip())
    return out


# ---------------------------------------------------------------------------------------- report

def _load():
    return load_json(RESULTS)


def _store(data):
    store_json(data, RESULTS)


_table = md_table


def _f(v, fmt):
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)


def trend(rows, micro, key="t_relax"):
    """(monotone increasing in the voxel fraction?, growth at the largest fraction vs the homogeneous cell)."""
    base = next((r for r in rows if r["micro"] == "homogeneous" and key in r), None)
    own = sorted((r for r in rows if r["micro"] == micro and key in r), key=lambda r: r["vf_voxel"])
    if base is None or not own:
        return None, None
    vals = [base[key]] + [r[key] for r in own]
    mono = all(b > a for a, b in zip(vals, vals[1:]))
    return mono, own[-1][key] / base[key] - 1.0


def write_plot(entry):
    rel = entry.get("relaxation")
    if not rel:
        return None
    from fftmre import plots
    rows = rel["rows"]
    base = next((r for r in rows if r["micro"] == "homogeneous"), None)
    fig, axes = plots.figure(1, 2, size=(5.2, 3.9))
    ax = axes[0]
    markers = {"sc": "o", "bcc": "s", "random": "^"}
    for micro in rel["micros"]:
        pts = sorted((r for r in rows if r["micro"] == micro and "t_relax" in r), key=lambda r: r["vf_voxel"])
        if base is None or "t_relax" not in base or not pts:
            continue
        pts = [base] + pts
        x = [100 * r["vf_voxel"] for r in pts]
        line, = ax.plot(x, [100 * (r["tau"] / base["tau"] - 1) for r in pts], marker=markers.get(micro, "o"),
                        label=f"{micro}: tau (fit)")
        ax.plot(x, [100 * (r["t_relax"] / base["t_relax"] - 1) for r in pts], marker=markers.get(micro, "o"),
                ls="--", color=line.get_color(), mfc="none", label=f"{micro}: t_relax (1 %)")
    ax.axhline(40, color="0.5", ls=":", lw=1)
    ax.text(1, 41, "paper: up to ~40 %", fontsize=7, color="0.4")
    ax.axhline(0, color="0.7", lw=0.6)
    ax.set_xlabel("particle volume fraction (voxelised) [%]")
    ax.set_ylabel("change of the relaxation time vs matrix alone [%]")
    title = "Relaxation time vs particle content"
    if base is not None and "tau" in base:
        title += f"\n(matrix alone: tau = {base['tau']:.3f} s, t_relax = {base['t_relax']:.3f} s)"
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(frameon=False, fontsize=7)
    ax = axes[1]
    for r in rows:
        if r["micro"] not in ("homogeneous", rel["micros"][0]):
            continue
        t, s = np.asarray(r["t"]), np.asarray(r["P33"])
        if not r.get("converged") or s.size < 3:
            continue
        sinf = r.get("s_inf", s[-1])
        keep = t >= 0.1 - 1e-12
        ax.plot(t[keep] - 0.1, s[keep] / sinf, marker="o", ms=2,
                label=f"{r['micro']} {100 * r['vf_voxel']:.0f} %")
    ax.set_xlim(-0.02, 1.2)
    ax.set_xlabel("time after the ramp [s]")
    ax.set_ylabel("P33 / P33(steady) [-]")
    ax.set_title("Hold: normalized stress", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(frameon=False, fontsize=7)
    plots.save(fig, PLOT)
    return PLOT


def write_report(data):
    lines = ["# Viscous matrix: cost, relaxation time vs particle content, det Fv drift (issue #4)", "",
             "Generated by `bench/studies/viscous_study.py` from `bench/results/viscous_study.json` (regenerate with "
             "`python -m bench.studies.viscous_study --report-only`). Iteration counts are reproducible; wall times come "
             "from a shared, noisy 2-core machine.", ""]
    for mode in ("quick", "full"):
        if mode not in data:
            continue
        entry = data[mode]
        cfg = entry["config"]
        mach = entry.get("machine", {})
        flag = "" if mode == "full" else " --quick"
        lines += [f"## Mode `{mode}`", "",
                  machine_line(mach), "",
                  f"Common choices: matrix of Table 1 (mu = 1.03 kPa, mu_v = 1.52 kPa, tau_v = 0.22 kPa s, "
                  f"incompressible), particles incompressible with the shear modulus capped at "
                  f"{cfg['contrast']:g} x the matrix's (elastic, non-magnetic: no field in this study), `fe`, "
                  f"tol 1e-8.", ""]
        cost = entry.get("cost")
        if cost:
            rows = []
            for nm, d in cost["cases"].items():
                rows.append([nm, d["newton"], d["krylov"], f"{d['median_wall']:.3f}", f"{d['ms_per_krylov']:.2f}",
                             f"{1e3 * statistics.median(d['return_map']):.1f}",
                             f"{d['share_return_map']:.1%}", f"{1e3 * statistics.median(d['viscous_tangent']):.1f}",
                             f"{d['share_viscous_tangent']:.1%}", f"{d['share_viscous_total']:.1%}",
                             f"{d['P33']:.5g}"])
            lines += ["### 1. Cost of one increment with and without the viscous branch", "",
                      f"Command: `python -m bench.studies.viscous_study{flag} --parts cost`", "",
                      f"SC 20 % (voxel fraction {cost['voxel_fraction']:.4f}), {cfg['cost_n']}^3; one increment "
                      f"F33: 1 -> 0.99 in 0.02 s from rest, lateral faces stress free; one warm-up, then "
                      f"{cost['repeats']} interleaved repeats (medians). The return map is "
                      "`viscous.isochoric_branch` (local Newton for Fv and the algorithmic tangent, once per global "
                      "Newton iteration); 'viscous tangent' is the application of that stored 3x3x3x3 tangent in "
                      "every Krylov iteration when it is a separate call (the unfused operator). In the fused "
                      "`fe` operator it is applied inside the per-voxel pass and cannot be timed apart: the "
                      "column then reads 0 and its cost is part of the Krylov time.", "",
                      _table(["matrix", "Newton", "Krylov", "wall (s)", "ms / Krylov it.", "return map (ms)",
                              "share", "viscous tangent (ms)", "share", "viscous total share", "P33 (Pa)"], rows), "",
                      f"Median time ratio viscous / elastic: {cost['median_ratio']:.2f}; per Krylov iteration "
                      f"{cost['ratio_per_krylov']:.2f}. The iteration counts differ because the branch changes the "
                      "instantaneous matrix stiffness (mu + mu_v = 2.55 kPa instead of 1.03 kPa), so the capped "
                      "particle modulus is a smaller multiple of it. Load average "
                      f"{cost['loadavg'][0]:.1f}-{cost['loadavg'][1]:.1f}.", ""]
        rel = entry.get("relaxation")
        if rel:
            rows_ = rel["rows"]
            base = next((r for r in rows_ if r["micro"] == "homogeneous"), {})
            rows = []
            for r in rows_:
                g1 = (r["t_relax"] / base["t_relax"] - 1.0) if "t_relax" in r and "t_relax" in base else None
                g2 = (r["tau"] / base["tau"] - 1.0) if "tau" in r and "tau" in base else None
                k_ramp = cfg["ramp_increments"]
                rows.append([r["micro"], f"{r['vf_nominal']:.0%}", f"{r['vf_voxel']:.3f}",
                             _f(r["P33"][k_ramp] if len(r["P33"]) > k_ramp else None, ".1f"), _f(r.get("s_inf"), ".1f"),
                             _f((r["s0"] - r["s_inf"]) / r["s_inf"] if "s0" in r else None, ".3f"),
                             _f(r.get("t_relax"), ".4f"), _f(g1, "+.1%"), _f(r.get("tau"), ".4f"), _f(g2, "+.1%"),
                             r["newton"], r["krylov"], f"{r['wall']:.0f}",
                             "ok" if r.get("converged") and "t_relax" in r else
                             (r.get("error") or r.get("relaxation_error", "?"))[:80]])
            rand = f", random = {cfg['random_particles']} particles (seed 0, min gap 0.1 r)"
            lines += ["### 2. Relaxation time versus particle volume fraction", "",
                      f"Command: `python -m bench.studies.viscous_study{flag} --parts relaxation`", "",
                      f"Compression relaxation (paper sec. 4.3): F33 to {1 - cfg['strain']:g} in {cfg['ramp_time']:g} s "
                      f"({cfg['ramp_increments']} increments), lateral faces stress free, hold {cfg['hold_time']:g} s "
                      f"({cfg['hold_increments']} increments growing from {cfg['ramp_time'] / 4:g} s); {cfg['n']}^3 "
                      f"voxels{rand}. t_relax: `fftmre.relaxation_time` definition A (time after the ramp from which "
                      "P33 stays within 1 % of its steady value); tau: its fitted exponential time constant. Growth "
                      "relative to the homogeneous matrix cell (vf = 0). Small-strain reference of the homogeneous "
                      "Maxwell branch at fixed strain: tau_v / (sqrt(2) mu_v) = "
                      f"{0.22e3 / (math.sqrt(2) * 1.52e3):.4f} s.", "",
                      _table(["RVE", "vf", "vf voxel", "P33 end of ramp (Pa)", "P33 steady (Pa)",
                              "(P0 - Pinf) / Pinf (fit)", "t_relax (s)", "growth", "tau (s)", "growth", "Newton", "Krylov",
                              "wall (s)", "status"], rows), "",
                      f"Plot: `bench/results/{os.path.basename(PLOT)}` (left: change of tau and t_relax relative to "
                      "the matrix alone vs voxel fraction; right: normalized P33 during the hold).", "",
                      f"![relaxation](../results/{os.path.basename(PLOT)})", ""]
            verdict = []
            for micro in rel["micros"]:
                m1, g1 = trend(rows_, micro, "t_relax")
                m2, g2 = trend(rows_, micro, "tau")
                if g1 is None:
                    verdict.append(f"- {micro}: no complete series")
                    continue
                verdict.append(f"- {micro}: t_relax {'grows monotonically' if m1 else 'does not grow monotonically'}"
                               f" ({g1:+.1%} at the largest fraction); tau "
                               f"{'grows monotonically' if m2 else 'does not grow monotonically'} ({g2:+.1%}).")
            lines += ["Trend (paper: relaxation time grows with particle content, up to ~40 %, most in SC):", ""]
            lines += verdict + ["", relaxation_verdict(rows_, rel["micros"]), "",
                                "The two measures can disagree: for an exponential approach t_relax = tau ln((P0 - "
                                "Pinf) / (0.01 Pinf)), so t_relax also falls when the relaxing share of the stress, "
                                "(P0 - Pinf) / Pinf in the table, falls with the particle content (the elastic "
                                "particles and the matrix's elastic branch carry a larger part of the load), while "
                                "tau isolates the time scale. The paper's 'x' markers ('stress stabilization') are "
                                "a settling time like t_relax.", ""]
        det = entry.get("detfv")
        if det:
            rows = []
            by = {}
            for r in det["homogeneous"]:
                by.setdefault(r["dt"], {})[r["update"]] = r
            prev = None
            for dt in sorted(by, reverse=True):
                be, ex = by[dt].get("backward_euler"), by[dt].get("exponential")
                order = (math.log(prev / be["max_det_Fv_error"]) / math.log(2.0)
                         if prev and be and be["max_det_Fv_error"] > 0 else None)
                rows.append([f"{dt:g}", _f(be and be["max_det_Fv_error"], ".3e"), _f(order, ".2f"),
                             _f(ex and ex["max_det_Fv_error"], ".1e"),
                             _f(be and be["P33_final"], ".4f"), _f(ex and ex["P33_final"], ".4f"),
                             _f(be and be.get("tau"), ".4f"), _f(ex and ex.get("tau"), ".4f"),
                             _f(be and be.get("t_relax"), ".4f")])
                prev = be["max_det_Fv_error"] if be else None
            lines += ["### 3. det Fv drift: backward Euler vs exponential update", "",
                      f"Command: `python -m bench.studies.viscous_study{flag} --parts detfv`", "",
                      "Homogeneous matrix cell (2^3 voxels, every point identical), F33 to 0.95 in 0.1 s, hold 2 s, "
                      "uniform increments dt; max over points of abs(det Fv - 1) at the end of the run:", "",
                      _table(["dt (s)", "backward Euler", "observed order", "exponential", "P33 final BE (Pa)",
                              "P33 final exp (Pa)", "tau BE (s)", "tau exp (s)", "t_relax BE (s)"], rows), "",
                      "The last three columns show the time-step bias of the measured relaxation time: a first-order "
                      "implicit update relaxes more slowly than the exact flow (factor 1 / (1 + dt / tau) per step "
                      "instead of exp(-dt / tau)), so the graded hold of section 2 (first increment 0.025 s) "
                      "overestimates tau in absolute terms; the bias is the same for every RVE of section 2 (same "
                      "increments), so the comparison between volume fractions is not affected at first order.",
                      ""]
            rv = det.get("rve", {})
            if rv:
                rows = []
                for upd, r in rv.items():
                    hist = r.get("det_Fv_history") or []
                    k_ramp = cfg["ramp_increments"]
                    rows.append([upd, _f(hist[k_ramp - 1] if len(hist) >= k_ramp else None, ".3e"),
                                 _f(r.get("max_det_Fv_error"), ".3e"),
                                 _f(r["P33"][k_ramp] if len(r["P33"]) > k_ramp else None, ".4f"),
                                 _f(r["P33"][-1], ".4f"), _f(r.get("t_relax"), ".4f"), _f(r.get("tau"), ".4f"),
                                 r["newton"], r["krylov"], f"{r['wall']:.0f}"])
                be, ex = rv.get("backward_euler"), rv.get("exponential")
                diff = ""
                if be and ex and len(be["P33"]) == len(ex["P33"]):
                    dP = np.max(np.abs(np.asarray(be["P33"]) - np.asarray(ex["P33"])))
                    diff = (f" Largest difference of the P33 histories between the two updates: {dP:.3g} Pa "
                            f"({dP / max(abs(min(be['P33'])), 1e-30):.2e} of the peak stress).")
                lines += [f"SC 20 % compression relaxation of section 2 ({cfg['n']}^3, graded hold):", "",
                          _table(["update", "max abs(det Fv - 1) end of ramp", "... end of hold",
                                  "P33 end of ramp (Pa)", "P33 final (Pa)", "t_relax (s)", "tau (s)", "Newton",
                                  "Krylov", "wall (s)"], rows), "", diff.strip(), ""]
    with open(REPORT, "w") as fh:
        fh.write("\n".join(lines))
    return REPORT


def relaxation_verdict(rows, micros):
    """One line per measure (tau, t_relax): is the paper's growth with the particle content reproduced?"""
    out = []
    for key, name in (("tau", "fitted time constant tau"), ("t_relax", "1 % settling time t_relax")):
        res = [(m,) + trend(rows, m, key) for m in micros]
        res = [r for r in res if r[2] is not None]
        if not res:
            out.append(f"- {name}: not evaluated (no complete series).")
            continue
        mono = [m for m, ok, g in res if ok]
        growth = max(g for m, ok, g in res)
        detail = ", ".join(f"{m} {g:+.1%}" for m, ok, g in res)
        if len(mono) == len(res) and growth >= 0.2:
            verdict = "**reproduced**: grows monotonically with the particle content in every arrangement"
        elif len(mono) == len(res):
            verdict = ("**reproduced qualitatively**: grows monotonically in every arrangement, but less than "
                       "the paper's ~40 %")
        else:
            verdict = (f"**not reproduced**: monotone growth only in {', '.join(mono) or 'none'} of "
                       f"{', '.join(m for m, ok, g in res)}")
        out.append(f"- {name}: {verdict} (change at the largest fraction vs the matrix alone: {detail}).")
    return "\n".join(out)


# ------------------------------------------------------------------------------------------ main

def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m bench.studies.viscous_study", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes (8^3, contrast 1e2, 6 random particles)")
    ap.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated subset of {','.join(PARTS)}")
    ap.add_argument("--micro", default=",".join(MICROS), help="microstructures of the relaxation part")
    ap.add_argument("--repeats", type=int, default=None, help="interleaved repeats of the cost part")
    ap.add_argument("--report-only", action="store_true", help="rewrite the report and plot from the json")
    args = ap.parse_args(argv)
    data = _load()
    if args.report_only:
        for mode in ("quick", "full"):
            if mode in data:
                write_plot(data[mode])
        _say(f"wrote {write_report(data)}")
        return 0
    mode = "quick" if args.quick else "full"
    cfg = dict(MODES[mode])
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    micros = [m.strip() for m in args.micro.split(",") if m.strip()]
    bad = [p for p in parts if p not in PARTS] + [m for m in micros if m not in MICROS]
    if bad:
        ap.error(f"unknown part(s) or microstructure(s) {bad}")
    os.environ.setdefault("FFTMRE_FFT_PLANNER", "estimate")
    entry = data.setdefault(mode, {})
    entry["config"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.items()}
    entry["machine"] = _machine()
    for part in parts:
        t0 = time.perf_counter()
        if part == "cost":
            entry[part] = part_cost(cfg, args.repeats or cfg["repeats"])
        elif part == "relaxation":
            entry[part] = part_relaxation(cfg, micros)
        else:
            entry[part] = part_detfv(cfg)
        entry[part]["part_time"] = time.perf_counter() - t0
        _store(data)
        if part == "relaxation":
            write_plot(entry)
        write_report(data)
        _say(f"[{part}] done in {entry[part]['part_time']:.0f} s")
    _say(f"wrote {RESULTS}, {REPORT}" + (f" and {PLOT}" if "relaxation" in parts else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
