"""The paper's Monte-Carlo study at Table 1's materials: random 20-sphere RVEs (c = 0.2, minimum
surface gap 0.1 r), real contrast, viscous matrix, saturating particles, under the paper's loads.

    python -m bench.studies.paper_ensemble run --load compression --n 32 --workers 1
    python -m bench.studies.paper_ensemble run --load magnetostriction --n 32 --workers 1
    python -m bench.studies.paper_ensemble run --load compression --n 64 --workers 1      # 8 realisations
    python -m bench.studies.paper_ensemble sensitivity --n 32
    python -m bench.studies.paper_ensemble report

``run`` solves the ready-made ensemble scene (``fftmre.scenes.random_ensemble`` or
``random_magnetostriction_ensemble``, ``full=True``: the same 16 seeds and spheres in both) into
bench/results/paper_ensemble/<load>_<n>.h5 through ``Scene.run_ensemble``. Rerunning resumes: the
realisations stored are not recomputed, and one that was running continues from its checkpoint
(<file>.checkpoints/, written every 300 s), so a 64^3 realisation of several hours may span runs. The scene's defaults apply, so at 32^3 and 64^3 the gaps
under two voxels get partial-volume voxels (``voxelisation = "auto"``).

``sensitivity``: how the statistics move with the gap treatment, on the same 16 seeds at a light
load: P33 at 2 % compression in one increment (elastic matrix, real contrast) and m3 under a mean
induction of 15 mT at F = I (the magnetic problem alone), for the minimum gap 0.1 r and one voxel,
each centre-sampled and partial volume (bench/results/paper_ensemble/sensitivity_<n>.json).

``report`` reads every such file and writes bench/studies/PAPER_ENSEMBLE.md and its band plots
(bench/figures/paper_ensemble_*.png): per quantity at the end of the load and at the increment of
its largest cv, mean, std, cv with a 95 % CI of the mean, the realisations a +-1 % CI needs, the
paper's scatter beside it, and the cost (CPU and wall seconds per realisation, realisations per hour
on this machine's two cores, CPU hours of the study and on N cluster cores).
"""
from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "bench" / "results" / "paper_ensemble"
REPORT = ROOT / "bench" / "studies" / "PAPER_ENSEMBLE.md"
FIGURES = ROOT / "bench" / "figures"
LOADS = ("compression", "magnetostriction")
#: the paper's section 4.1 statement on the scatter between random realisations
PAPER_SCATTER = {"compression": ("P33", "~5 % in the stress-strain curves"),
                 "magnetostriction": ("m3", "< 10 % in the magnetization profiles")}


def study_size(n):
    """Realisations of the study at n^3: the first 16 seeds at 32^3 and below, 8 above (their cost
    is 8-10x a 32^3 one)."""
    return 16 if n <= 32 else 8


def scene(load, n, realisations=None):
    from fftmre import scenes

    make = scenes.random_ensemble if load == "compression" else scenes.random_magnetostriction_ensemble
    return make(full=True, n=n, realisations=realisations)


def path_of(load, n):
    return RESULTS / f"{load}_{n}.h5"


def _sensitivity_variants(n):
    """(label, min_gap in r, voxelisation) of the gap-treatment study at n^3."""
    r = (3.0 * 0.2 / (4.0 * math.pi * 20)) ** (1.0 / 3.0)
    one_voxel = (1.0 / n) / r
    return [("0.1 r, partial volume (default)", 0.1, "partial_volume"), ("0.1 r, centre-sampled", 0.1, "centre"),
            (f"one voxel ({one_voxel:.2f} r), partial volume", one_voxel, "partial_volume"),
            (f"one voxel ({one_voxel:.2f} r), centre-sampled", one_voxel, "centre")]


def cmd_sensitivity(args):
    import json
    import warnings

    import fftmre
    from fftmre.ensemble import default_seeds
    from fftmre.microstructure import AUTO_PARTIAL_VOLUME, partial_volume

    mu0 = 4e-7 * math.pi
    matrix, particle = fftmre.paper_materials()[:2]
    elastic = matrix.with_(mu_v=0.0)
    step = fftmre.Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.98]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                       increments=1)
    out = RESULTS / f"sensitivity_{args.n}.json"
    rows = json.loads(out.read_text()) if out.exists() else []
    done = {(r["variant"], r["seed"]) for r in rows}
    RESULTS.mkdir(parents=True, exist_ok=True)
    for label, gap, vox in _sensitivity_variants(args.n):
        for seed in default_seeds(args.realisations):
            if (label, seed) in done:
                continue
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                rve = fftmre.random_spheres(args.n, 20, 0.2, min_gap=gap, seed=seed)
                mech, mag = [elastic, particle.with_(chi=0.0)], [matrix, particle]
                if vox == "partial_volume":
                    pv = partial_volume(rve, **AUTO_PARTIAL_VOLUME)
                    top = int(pv.rve.phase.max()) + 1
                    rve, mech, mag = pv.rve, pv.materials(*mech)[:top], pv.materials(*mag)[:top]
                c0 = time.process_time()
                row = dict(variant=label, seed=seed, n=args.n, min_gap=gap, voxelisation=vox)
                try:
                    res = fftmre.solve(rve, mech, step, threads=1, max_wall_time=args.cap)
                    row.update(converged=True, P33=float(res.P[-1][2, 2]), newton=int(sum(res.newton_iterations)),
                               krylov=int(sum(res.krylov_iterations)))
                except fftmre.ConvergenceError as err:
                    row.update(converged=False, reason=str(err.reason))
                row["cpu_mech"] = time.process_time() - c0
                c0 = time.process_time()
                m = fftmre.solve_magnetic(rve, mag, B=[0.0, 0.0, 15e-3], threads=1)
                row.update(m3=float(m.B[2] / mu0 - m.H[2]), cpu_mag=time.process_time() - c0)
            rows.append(row)
            out.write_text(json.dumps(rows, indent=1))
            print(f"{label}, seed {seed}: P33 {row.get('P33')} ({row.get('newton')} / {row.get('krylov')}, "
                  f"{row['cpu_mech']:.0f} s), m3 {row['m3']:.1f} A/m", flush=True)
    return 0


def _sensitivity_table(n):
    import json

    from fftmre.ensemble import realisations_for, statistics

    path = RESULTS / f"sensitivity_{n}.json"
    if not path.exists():
        return []
    rows = json.loads(path.read_text())
    lines = [f"### How the statistics move with the gap treatment ({n}^3, light loads)", "",
             "The same seeds, drawn with the paper's minimum gap 0.1 r and with a gap of one voxel, each "
             "solved centre-sampled and partial volume: P33 at 2 % compression in one increment (elastic "
             "matrix, 7.94e7) and m3 under a mean induction b3 = 15 mT at F = I (`fftmre.solve_magnetic`, "
             "Table 1's particles). Command: `python -m bench.studies.paper_ensemble sensitivity --n "
             f"{n}` (rows in bench/results/paper_ensemble/sensitivity_{n}.json).", "",
             "| draw, voxels | realisations (converged) | P33 mean (Pa) | cv | 95 % CI (+- of the mean) | "
             "K for +-1 % | m3 mean (A/m) | cv | K for +-1 % | CPU s per realisation (mech + mag) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for label, _, _ in _sensitivity_variants(n):
        rs = [r for r in rows if r["variant"] == label]
        if not rs:
            continue
        good = [r for r in rs if r["converged"]]
        cells = [label, f"{len(rs)} ({len(good)})"]
        for key in ("P33", "m3"):
            x = np.array([r[key] for r in (good if key == "P33" else rs)])
            if len(x) < 2:
                cells += ["-"] * (4 if key == "P33" else 3)
                continue
            mean, std, ci = statistics(x)
            cv = float(std / abs(mean))
            half = float(0.5 * (ci[1] - ci[0]) / abs(mean))
            k1 = realisations_for(cv)
            cells += [f"{float(mean):.5g}", f"{100 * cv:.2f} %"] + ([f"{100 * half:.2f} %"] if key == "P33" else []) \
                + [str(k1)]
        cpu = np.mean([r["cpu_mech"] + r["cpu_mag"] for r in rs])
        cells.append(f"{cpu:.0f}")
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    return lines


def cmd_run(args):
    RESULTS.mkdir(parents=True, exist_ok=True)
    sc = scene(args.load, args.n, args.realisations or study_size(args.n)).validate()
    out = path_of(args.load, args.n)
    t0 = time.perf_counter()
    res = sc.run_ensemble(str(out), workers=args.workers, threads_per_worker=1)
    print(f"{out}: {int(res.converged.sum())} of {len(res)} converged, {time.perf_counter() - t0:.0f} s")
    return 0


# ------------------------------------------------------------------------------------------ report

def _quantities(load):
    # (label, history, index, unit, scale, shown unit)
    if load == "compression":
        return [("P33", "P_mech", (2, 2), "Pa", 1.0, "Pa"), ("F11", "F", (0, 0), "", 1.0, "")]
    return [("m3", "m", (2,), "A/m", 1e-3, "kA/m"), ("F33", "F", (2, 2), "", 1.0, ""),
            ("F11", "F", (0, 0), "", 1.0, "")]


def _stack(res, name, idx):
    if name == "P_mech" and name not in res.histories:
        name = "P"
    h = res.histories[name]
    return h[(slice(None), slice(None)) + idx]


def _row(stack, k, deviation):
    """Statistics at increment k; for stretches (deviation) of F - 1, the quantity that scatters."""
    from fftmre.ensemble import realisations_for, statistics

    x = stack[:, k] - (1.0 if deviation else 0.0)
    mean, std, ci = statistics(x)
    mean, std = float(mean), float(std)
    cv = std / abs(mean) if mean else math.nan
    lo, hi = (float(v) for v in ci)
    half = 0.5 * (hi - lo) / abs(mean) if mean else math.nan
    k1 = realisations_for(cv) if math.isfinite(cv) else math.nan
    return dict(mean=mean, std=std, cv=cv, ci_rel=half, k1=k1, spread=(float(x.min()), float(x.max())))


def _cost(res):
    cpu = [r.run.get("cpu_time") for r in res.realisations if r.converged and r.run.get("cpu_time")]
    wall = [r.run.get("wall_time") for r in res.realisations if r.converged and r.run.get("wall_time")]
    newton = [int(np.sum(r.histories["newton_iterations"])) for r in res.realisations
              if r.converged and "newton_iterations" in r.histories]
    krylov = [int(np.sum(r.histories["krylov_iterations"])) for r in res.realisations
              if r.converged and "krylov_iterations" in r.histories]
    return dict(cpu=cpu, wall=wall, newton=newton, krylov=krylov)


def _cost_lines(res, n):
    """The cost paragraph: CPU and wall s per converged realisation, throughput, the study's total."""
    c = _cost(res)
    if not c["cpu"]:
        return []
    cpu, wall = np.array(c["cpu"]), np.array(c["wall"])
    per_h = 2 * 3600.0 / cpu.mean()
    k = study_size(n)
    total = k * cpu.mean() / 3600.0
    return [f"Cost per converged realisation: {cpu.mean():.0f} s CPU mean ({cpu.min():.0f} .. "
            f"{cpu.max():.0f}), {wall.mean():.0f} s wall mean; Newton {np.mean(c['newton']):.0f}, "
            f"Krylov {np.mean(c['krylov']):.0f} per realisation (mean). "
            f"Realisations per hour on 2 cores (one per core): {per_h:.2f}. "
            f"The study's {k} realisations: {total:.2f} CPU h, "
            f"{total / 2:.2f} h on this machine; on N cluster cores, one realisation per core: "
            f"{cpu.mean() / 3600.0:.2f} h x ceil({k} / N) ({k} cores: {cpu.mean() / 60:.0f} min).", ""]


def _band_plot(res, load, n, q, x, xlabel):
    import matplotlib

    matplotlib.use("Agg")
    from fftmre import plots

    label, name, idx, unit, scale, shown = q
    s = _stack(res, name, idx)
    fig = plots.ensemble_band(x, s, label=f"mean {label}", band="std", scale=scale, every=True, xlabel=xlabel,
                              ylabel=f"{label}" + (f" ({shown})" if shown else ""))
    fig.axes[0].set_title(f"{load}, {n}^3, {s.shape[0]} realisations (mean +- std)", fontsize=9)
    out = FIGURES / f"paper_ensemble_{load}_{n}_{label}.png"
    plots.save(fig, out)
    return out


def cmd_report(args):
    from fftmre.ensemble import EnsembleResult, running_checkpoints

    files = sorted(RESULTS.glob("*.h5"))
    lines = ["# The paper's Monte-Carlo study at Table 1's materials", "",
             "Random RVEs of 20 spheres, c = 0.2, minimum surface gap 0.1 r, particles at Table 1's modulus "
             "(contrast 7.94e7), viscous matrix, saturating particles: the scenes `random_ensemble_full` "
             "(uniaxial compression to F33 = 0.8 at 0.1 /s, eq. 34, 40 increments) and "
             "`random_magnetostriction_ensemble_full` (stress free, b3 ramped to 15 mT in 0.15 s and held "
             "15 s, eq. 35) of `fftmre.scenes`, the same 16 seeds in both. Default options: the gaps "
             "(0.43 voxel at 32^3, 0.86 at 64^3) are under two voxels, so the voxels cut by particle surfaces "
             "are partial-volume phases (rve `voxelisation = \"auto\"`: 4 Reuss bins, "
             "bench/studies/SUBVOXEL_GAPS.md section 5 for what that costs and buys in accuracy).", "",
             "Commands (one thread per realisation, `NUMBA_NUM_THREADS=1`):", "",
             "    python -m bench.studies.paper_ensemble run --load compression --n 32 --workers 1",
             "    python -m bench.studies.paper_ensemble run --load magnetostriction --n 32 --workers 1",
             "    python -m bench.studies.paper_ensemble run --load compression --n 64 --workers 1   # 8 realisations",
             "    python -m bench.studies.paper_ensemble run --load magnetostriction --n 64 --workers 1",
             "    python -m bench.studies.paper_ensemble report", "",
             "A run resumes from its file (bench/results/paper_ensemble/<load>_<n>.h5): the realisations "
             "stored are kept, and one that was running continues from its checkpoint (`<file>.checkpoints/`, "
             "written every 300 s of its solve; listed below as running). `fftmre info FILE` prints the same "
             "statistics at the last increment.", "",
             "The realisations stored so far were solved before 2bf858a, with the larger augmentation on the few "
             "matrix voxels whose pressure the rigid bodies drop (0-10 a draw); solved again with them released, the "
             "draw with 10 moves by 0.13 % in P33 (bench/studies/LOCKED_PENALTY.md), far inside the scatter below.", "",
             f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, shared with "
             "other jobs (CPU seconds are the measure; wall times are upper bounds).", ""]
    for n in sorted({int(p.stem.split("_")[1]) for p in RESULTS.glob("sensitivity_*.json")}):
        lines += _sensitivity_table(n)
    if not files:
        lines.append("No ensemble file yet.")
    for f in files:
        load, n = f.stem.rsplit("_", 1)
        n = int(n)
        res = EnsembleResult.from_file(str(f))
        k_good = int(res.converged.sum())
        lines += [f"## {load}, {n}^3", "",
                  f"{len(res)} realisation(s) stored of the study's {study_size(n)}, {k_good} converged"
                  + (": " + "; ".join(f"seed {s} {st} ({r})" for s, st, r, _ in res.failures) if res.failures else "")
                  + "."]
        running = running_checkpoints(f)
        if running:
            lines[-1] += " Running or interrupted, continued by the next run: " + "; ".join(
                f"seed {s} after increment {k} ({w:.0f} s in)" for s, k, w in running) + "."
        lines.append("")
        if k_good < 2:
            lines += ["Fewer than two converged realisations: no statistics yet.", ""] + _cost_lines(res, n)
            continue
        t = res.histories["time"][0]
        if load == "compression":
            x, xlabel = res.histories["F"][0, :, 2, 2], "F33"
        else:
            x, xlabel = t, "t (s)"
        lines += ["| quantity | at | mean | std | cv | 95 % CI of the mean (+- of it) | K for +-1 % | min .. max | "
                  "(max - min) / mean | paper |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        figs = []
        for q in _quantities(load):
            label, name, idx, unit, scale, shown = q
            s = _stack(res, name, idx)
            dev = name == "F"
            cvs = []
            for k in range(1, s.shape[1]):
                r = _row(s, k, dev)
                cvs.append(r["cv"] if math.isfinite(r["cv"]) else -1)
            k_max = 1 + int(np.argmax(cvs))
            what = f"{label} - 1" if dev else label
            paper = PAPER_SCATTER[load][1] if PAPER_SCATTER[load][0] == label else ""
            for k, tag in ((s.shape[1] - 1, "end"), (k_max, "largest cv")):
                if tag == "largest cv" and k == s.shape[1] - 1:
                    continue
                r = _row(s, k, dev)
                where = f"{tag}, {xlabel} = {x[k]:.4g}"
                u = f" {shown}" if shown else ""
                k1 = r["k1"] if isinstance(r["k1"], int) else "-"
                lines.append(f"| {what} | {where} | {r['mean'] * scale:.5g}{u} | {r['std'] * scale:.3g} | "
                             f"{100 * r['cv']:.2f} % | {100 * r['ci_rel']:.2f} % | {k1} | "
                             f"{r['spread'][0] * scale:.4g} .. {r['spread'][1] * scale:.4g} | "
                             f"{100 * (r['spread'][1] - r['spread'][0]) / abs(r['mean']):.1f} % | {paper} |")
            figs.append(_band_plot(res, load, n, q, x, xlabel))
        lines += ["", "K for +-1 %: realisations for a 95 % CI of the mean within +-1 % of it at that cv "
                  "(`fftmre.ensemble.realisations_for`). For stretches the scatter is that of F - 1, "
                  "the deformation itself.", ""] + _cost_lines(res, n)
        for p in figs:
            lines.append(f"![{p.stem}](../figures/{p.name})")
        lines.append("")
    REPORT.write_text("\n".join(lines))
    print(f"wrote {REPORT}")
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m bench.studies.paper_ensemble", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--load", choices=LOADS, required=True)
    r.add_argument("--n", type=int, default=32)
    r.add_argument("--workers", type=int, default=1)
    r.add_argument("--realisations", type=int, default=None)
    sn = sub.add_parser("sensitivity")
    sn.add_argument("--n", type=int, default=32)
    sn.add_argument("--realisations", type=int, default=16)
    sn.add_argument("--cap", type=float, default=1800.0)
    sub.add_parser("report")
    args = ap.parse_args(argv)
    return {"run": cmd_run, "sensitivity": cmd_sensitivity, "report": cmd_report}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
