"""Monte-Carlo ensemble study: scatter between random RVEs and ensemble throughput.

    python bench/ensemble_study.py --quick        # small grids, few realisations (a few CPU minutes)
    python bench/ensemble_study.py                # full mode (hours on 2 cores)
    python bench/ensemble_study.py --report-only  # rewrite bench/ENSEMBLE.md from the JSON

Parts
-----
scatter     coefficient of variation (std / |mean| over realisations) of the final uniaxial nominal
            stress P33 versus particles per RVE (5, 10, 20, 40) at a fixed volume fraction, with
            the number of realisations (and wall time) a 1 % 95 %-confidence interval of the mean
            would need; the mean small-strain shear modulus against mu (1 - c)^(-5/2)
            (Lopez-Pamies, Goudarzi & Danas 2013, rigid particles in an incompressible
            neo-Hookean matrix).
resolution  the same at 20 particles versus voxels per axis (full mode only).
throughput  realisations per hour of fftmre.ensemble on this machine with 1 and 2 processes,
            process start-up included.

Every ensemble goes through :func:`fftmre.ensemble.ensemble` (local process pool) and is written
to an HDF5 file (a temporary folder unless ``--h5-dir`` is given; with it, a rerun resumes).
The machine is shared with other work: the load average is recorded next to every timing.
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import os
import resource
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS = os.path.join(HERE, "results", "ensemble.json")
REPORT = os.path.join(HERE, "ENSEMBLE.md")

if ROOT not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402
from bench.core import _machine

MU = 1.0  # matrix shear modulus (Pa); the study is linear in it

MODES = {
    # quick: a coarse grid that still gives 40 particles > 2 voxels across (2.5 at 12^3), the
    # Fourier discretization (about 10x cheaper than fe at this size), 5 % compression
    "quick": dict(n=12, particles=[5, 10, 20, 40], realisations=8, volume_fraction=0.2, contrast=1e2,
                  discretization="fourier", tol=1e-5, final_stretch=0.95, increments=1,
                  resolutions=[], throughput_n=12, throughput_realisations=4),
    "full": dict(n=32, particles=[5, 10, 20, 40], realisations=16, volume_fraction=0.2, contrast=1e2,
                 discretization="fe", tol=1e-6, final_stretch=0.8, increments=4,
                 resolutions=[16, 24, 32], throughput_n=64, throughput_realisations=4),
}

SMALL_STRETCH = 0.99  # first step: 1 % compression, where the small-strain modulus is read


def uniaxial_steps(final_stretch, increments):
    """Uniaxial compression along 3: F33 prescribed, lateral faces stress free, rotations fixed.

    Step 1 goes to F33 = 0.99 in one increment (small-strain modulus), step 2 to ``final_stretch``.
    Durations are irrelevant (no viscous branch) but keep t = 1 s at the end.
    """
    from fftmre import Step

    free_p = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]
    return [Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, SMALL_STRETCH]], P=free_p, duration=0.05, increments=1),
            Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, final_stretch]], P=free_p, duration=0.95,
                 increments=increments)]


def materials(contrast):
    from fftmre import Material

    return [Material(mu=MU, name="matrix"), Material(mu=contrast * MU, name="particle")]


def run_ensemble(cfg, n, particles, realisations, h5_dir, tag, workers=None, base_seed=0, fresh=False):
    """One ensemble through fftmre.ensemble.

    Returns (EnsembleResult, wall time s, load averages at start and end, realisations run now);
    the others were found in the HDF5 file (resume) unless ``fresh`` deletes it first.
    """
    import fftmre
    from fftmre.ensemble import default_seeds, ensemble

    gen = functools.partial(fftmre.random_spheres, n, particles, cfg["volume_fraction"])
    out = os.path.join(h5_dir, f"{tag}.h5")
    if fresh and os.path.exists(out):
        os.remove(out)
    ran = []
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    res = ensemble(gen, materials(cfg["contrast"]), uniaxial_steps(cfg["final_stretch"], cfg["increments"]),
                   seeds=default_seeds(realisations, base_seed=base_seed), out=out, workers=workers,
                   solve_options=dict(discretization=cfg["discretization"], tol=cfg["tol"]), on_result=ran.append)
    wall = time.perf_counter() - t0
    return res, wall, (load0, os.getloadavg()[0]), len(ran)


def periodic_clusters(phase):
    """Number of face-connected particle clusters of a periodic phase map (phase != 0)."""
    from scipy import ndimage

    lab, n = ndimage.label(phase != 0)
    parent = np.arange(n + 1)

    def root(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for ax in range(3):  # clusters touching across a periodic face are one
        a, b = np.take(lab, 0, axis=ax).ravel(), np.take(lab, -1, axis=ax).ravel()
        for x, y in set(zip(a[(a > 0) & (b > 0)].tolist(), b[(a > 0) & (b > 0)].tolist())):
            parent[root(x)] = root(y)
    return len({root(i) for i in range(1, n + 1)})


def geometry_diagnostics(res, n, particles, volume_fraction):
    """Smallest surface gap in voxels and voxel clusters per realisation (regenerated from the seed).

    random_spheres keeps a surface gap of 0.1 r, which is below one voxel on coarse grids: there
    the centre-sampled spheres touch through voxel faces and act as one larger particle.
    """
    import fftmre

    gaps, clusters = [], []
    for r in res.realisations:
        rve = fftmre.random_spheres(n, particles, volume_fraction, seed=r.seed)
        c = rve.centres / np.asarray(rve.size)
        d = c[:, None, :] - c[None, :, :]
        d -= np.round(d)
        dist = np.sqrt((d ** 2).sum(-1)) * rve.size[0]
        np.fill_diagonal(dist, np.inf)
        need = rve.radii[:, None] + rve.radii[None, :]
        gaps.append(float((dist - need).min() / rve.voxel_size[0]) if particles > 1 else math.nan)
        clusters.append(periodic_clusters(rve.phase))
    return gaps, clusters


def summarise(res, wall, loads, ran, n, particles, volume_fraction):
    """Scatter statistics of one ensemble (stresses in units of the matrix mu)."""
    gaps, clusters = geometry_diagnostics(res, n, particles, volume_fraction)
    row = {"n": n, "particles": particles, "realisations": len(res), "converged": int(res.converged.sum()),
           "failures": [list(f[:3]) for f in res.failures], "wall_time_s": wall, "load_avg": list(loads),
           "ran_now": ran, "min_gap_voxels": float(np.nanmin(gaps)) if particles > 1 else None,
           "clusters_mean": float(np.mean(clusters)),
           "P33_final_by_seed": {str(r.seed): float(r.histories["P"][-1, 2, 2]) for r in res.realisations
                                 if r.converged},
           "clusters_by_seed": {str(r.seed): k for r, k in zip(res.realisations, clusters)}}
    if row["converged"] == 0:
        return row
    P = res.histories["P"]
    F = res.histories["F"]
    p33 = P[:, -1, 2, 2]
    c = res.volume_fraction[res.converged]
    lam1 = F[:, 1, 2, 2]
    # incompressible neo-Hookean under uniaxial stress: P33 = mu (lambda - lambda^-2)
    mu_eff = P[:, 1, 2, 2] / (lam1 - lam1 ** -2.0)
    per = [r.run.get("wall_time", math.nan) for r in res.realisations if r.converged]
    kry = res.histories["krylov_iterations"].sum(axis=1)
    row.update({
        "volume_fraction_mean": float(c.mean()), "volume_fraction_std": float(c.std(ddof=1)) if len(c) > 1 else None,
        "P33_final_mean": float(p33.mean()),
        "P33_final_std": float(p33.std(ddof=1)) if len(p33) > 1 else None,
        "P33_final_ci95": [float(v) for v in res.ci95["P"][:, -1, 2, 2]],
        "cv_P33_final": res.cv("P", (2, 2), -1) if len(p33) > 1 else None,
        "mu_eff_mean": float(mu_eff.mean()), "mu_eff_std": float(mu_eff.std(ddof=1)) if len(mu_eff) > 1 else None,
        "mu_lopez_pamies": float(MU * (1.0 - c.mean()) ** -2.5),
        "wall_per_realisation_s": float(np.mean(per)), "krylov_per_realisation": float(kry.mean()),
        "representative_seed": res.representative_seed,
    })
    if row["cv_P33_final"] is not None:
        # K with a 95 % interval half-width of 1 % of the mean: t K^-1/2 cv = 0.01, t ~ 1.96
        k1 = math.ceil((1.96 * row["cv_P33_final"] / 0.01) ** 2)
        row["realisations_for_1pct"] = k1
        row["cpu_hours_for_1pct"] = k1 * row["wall_per_realisation_s"] / 3600.0
    return row


def _keep_timing(row, previous):
    """A fully resumed ensemble ran nothing now: keep the timing of the run that computed it."""
    old = next((r for r in previous if r["n"] == row["n"] and r["particles"] == row["particles"]), None)
    if row["ran_now"] == 0 and old is not None:
        for k in ("wall_time_s", "load_avg"):
            row[k] = old[k]
        row["ran_now"] = old.get("ran_now", row["realisations"])
    return row


def part_scatter(cfg, h5_dir, log, previous=()):
    rows = []
    for p in cfg["particles"]:
        res, wall, loads, ran = run_ensemble(cfg, cfg["n"], p, cfg["realisations"], h5_dir,
                                             f"scatter_n{cfg['n']}_p{p}")
        rows.append(_keep_timing(summarise(res, wall, loads, ran, cfg["n"], p, cfg["volume_fraction"]), previous))
        log(f"scatter n={cfg['n']} particles={p}: cv {rows[-1].get('cv_P33_final')}, {wall:.1f} s ({ran} run now)")
    return rows


def part_resolution(cfg, h5_dir, log, previous=()):
    rows = []
    for n in cfg["resolutions"]:
        res, wall, loads, ran = run_ensemble(cfg, n, 20, cfg["realisations"], h5_dir, f"resolution_n{n}_p20")
        rows.append(_keep_timing(summarise(res, wall, loads, ran, n, 20, cfg["volume_fraction"]), previous))
        log(f"resolution n={n}: cv {rows[-1].get('cv_P33_final')}, {wall:.1f} s ({ran} run now)")
    return rows


def part_throughput(cfg, h5_dir, log, previous=()):
    rows = []
    m = cfg["throughput_realisations"]
    for workers in (1, 2):
        # never resumed: a timing of realisations loaded from a file would be meaningless
        res, wall, loads, _ = run_ensemble(cfg, cfg["throughput_n"], 20, m, h5_dir,
                                           f"throughput_n{cfg['throughput_n']}_w{workers}", workers=workers,
                                           base_seed=1 + workers, fresh=True)
        rows.append({"n": cfg["throughput_n"], "particles": 20, "processes": workers, "realisations": m,
                     "converged": int(res.converged.sum()), "wall_time_s": wall,
                     "realisations_per_hour": 3600.0 * m / wall,
                     "solve_time_per_realisation_s": float(np.mean([r.run.get("wall_time", math.nan)
                                                                     for r in res.realisations])),
                     "load_avg": list(loads)})
        log(f"throughput n={cfg['throughput_n']} processes={workers}: {rows[-1]['realisations_per_hour']:.0f} /h")
    return rows


# ------------------------------------------------------------------------------------------------
# report
# ------------------------------------------------------------------------------------------------

def _f(v, fmt="{:.3g}"):
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


def _scatter_table(rows, key):
    head = (f"| {key} | realisations (converged) | achieved c | P33 at end / mu, mean | std | cv | 95 % CI of mean | "
            "mu_eff / mu (1 % strain) | mu (1-c)^-5/2 / mu | wall per realisation (s) | Krylov per realisation | "
            "realisations for 1 % | CPU h for 1 % | min gap (voxels) | voxel clusters (mean) | load avg |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        ci = r.get("P33_final_ci95")
        lines.append("| " + " | ".join([
            str(r[key]), f"{r['realisations']} ({r['converged']})", _f(r.get("volume_fraction_mean"), "{:.4f}"),
            _f(r.get("P33_final_mean"), "{:.4f}"), _f(r.get("P33_final_std"), "{:.2g}"),
            _f(None if r.get("cv_P33_final") is None else 100 * r["cv_P33_final"], "{:.2f} %"),
            "-" if not ci else f"[{ci[0]:.4f}, {ci[1]:.4f}]",
            _f(r.get("mu_eff_mean"), "{:.3f}") + ("" if r.get("mu_eff_std") is None else f" ± {r['mu_eff_std']:.3f}"),
            _f(r.get("mu_lopez_pamies"), "{:.3f}"), _f(r.get("wall_per_realisation_s"), "{:.1f}"),
            _f(r.get("krylov_per_realisation"), "{:.0f}"), _f(r.get("realisations_for_1pct"), "{:d}"),
            _f(r.get("cpu_hours_for_1pct"), "{:.2g}"), _f(r.get("min_gap_voxels"), "{:.2f}"),
            _f(r.get("clusters_mean"), "{:.1f}"), "/".join(f"{v:.1f}" for v in r["load_avg"]),
        ]) + " |")
        if r["failures"]:
            lines.append(f"|  | failures: {r['failures']} |" + " |" * (head.count("|") - 3))
    return lines


def _auto_notes(d):
    notes = []
    rows = list(d.get("scatter", [])) + list(d.get("resolution", []))
    for r in rows:
        by_seed = r.get("P33_final_by_seed", {})
        if len(by_seed) < 4:
            continue
        v = np.array(list(by_seed.values()))
        med = np.median(v)
        mad = 1.4826 * np.median(np.abs(v - med))
        out = [(s, x) for s, x in by_seed.items() if mad > 0 and abs(x - med) > 3 * mad]
        if out:
            rest = np.array([x for s, x in by_seed.items() if s not in dict(out)])
            desc = ", ".join(f"seed {s}: P33 {x:.3f} ({r['clusters_by_seed'][s]} voxel clusters)" for s, x in out)
            notes.append(f"n = {r['n']}, {r['particles']} particles: outliers (> 3 scaled MAD from the median "
                         f"{med:.3f}): {desc}; without them cv = {100 * rest.std(ddof=1) / abs(rest.mean()):.2f} % "
                         f"over {len(rest)}.")
    coarse = [r for r in rows if r.get("min_gap_voxels") is not None and r["min_gap_voxels"] < 1.0]
    if coarse:
        notes.append("The prescribed surface gap (0.1 r) is below one voxel in "
                     + ", ".join(f"n = {r['n']} / {r['particles']} particles (min {r['min_gap_voxels']:.2f})"
                                 for r in coarse)
                     + ": centre-sampled particles there touch through voxel faces and stiffen as one larger "
                       "cluster, so at these grids the scatter and the excess of mu_eff over mu (1-c)^-5/2 "
                       "measure the voxelisation as much as the arrangement.")
    tp = {r["processes"]: r for r in d.get("throughput", [])}
    if 1 in tp and 2 in tp:
        notes.append(f"Throughput with 2 processes is {tp[2]['realisations_per_hour'] / tp[1]['realisations_per_hour']:.2f}x "
                     f"that with 1 at load average {tp[2]['load_avg'][0]:.1f} on 2 cores: on a loaded machine a second "
                     "process gains nothing; ideal scaling would be 2x.")
    return notes


def write_report(data):
    out = ["# Monte-Carlo ensembles: scatter between random RVEs and throughput", "",
           "Generated by `bench/ensemble_study.py` from `bench/results/ensemble.json` (rewrite with "
           "`python bench/ensemble_study.py --report-only`). The machine is shared (2 cores) and was loaded by other "
           "work: wall times and rates are upper bounds on the cost; the load average at start/end of each ensemble "
           "is given.", ""]
    for mode in ("quick", "full"):
        if mode not in data:
            continue
        d = data[mode]
        c = d["config"]
        out += [f"## {mode} mode", "",
                "Commands: " + "; ".join(f"{k}: `{v}`" for k, v in d["commands"].items())
                + f". Machine: {d['machine']}; fftmre {d['fftmre_version']}; run {d['date']}.", "",
                f"Choices: random sequential addition, volume fraction {c['volume_fraction']}, min gap 0.1 r; "
                f"incompressible neo-Hookean matrix mu = 1 Pa and particles capped at a contrast of "
                f"{c['contrast']:.0e} (the paper's 8e7 is out of reach, see CORE.md); `{c['discretization']}` "
                f"discretization, tol {c['tol']:g}, FFTW estimate plans, 1 thread per process; uniaxial compression "
                f"along 3 with stress-free lateral faces: F33 = {SMALL_STRETCH} in 1 increment, then "
                f"{c['final_stretch']} in {c['increments']}; {c['realisations']} realisations per row (seeds "
                "`default_seeds(K)`, the same for every row).", "",
                "Columns: cv = std / |mean| over realisations of the final P33 (std with ddof = 1); 95 % CI from "
                "Student t; mu_eff from the first increment as P33 / (lambda - lambda^-2) (incompressible "
                "neo-Hookean under uniaxial stress); mu (1-c)^-5/2 with c the mean achieved voxel fraction "
                "(rigid particles, so it should lie above a finite-contrast result); realisations for 1 % = "
                "(1.96 cv / 0.01)^2, CPU h for 1 % = that times the solve time of one realisation; min gap = "
                "smallest particle surface gap over the ensemble in voxels; voxel clusters = face-connected "
                "particle clusters of the periodic phase map (equal to the particle count when no voxelised "
                "particles touch).", ""]
        if d.get("scatter"):
            out += [f"### Scatter versus particles per RVE ({c['n']}^3 voxels)", ""]
            out += _scatter_table(d["scatter"], "particles") + [""]
        if d.get("resolution"):
            out += ["### Scatter versus resolution (20 particles)", ""]
            out += _scatter_table(d["resolution"], "n") + [""]
        if d.get("throughput"):
            out += [f"### Throughput ({c['throughput_n']}^3 voxels, 20 particles, fftmre.ensemble local pool)", "",
                    "| processes | realisations | wall (s, incl. start-up) | realisations / hour | solve time per "
                    "realisation (s) | load avg |", "|---|---|---|---|---|---|"]
            for r in d["throughput"]:
                out.append(f"| {r['processes']} | {r['realisations']} ({r['converged']} converged) | "
                           f"{r['wall_time_s']:.1f} | {r['realisations_per_hour']:.0f} | "
                           f"{r['solve_time_per_realisation_s']:.1f} | "
                           + "/".join(f"{v:.1f}" for v in r["load_avg"]) + " |")
            out.append("")
        notes = _auto_notes(d)
        if notes:
            out += ["Observations (derived from the data above):", ""] + [f"- {n}" for n in notes] + [""]
    with open(REPORT, "w") as fh:
        fh.write("\n".join(out))



def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small grids and few realisations")
    ap.add_argument("--parts", default="scatter,resolution,throughput", help="comma list of parts to run")
    ap.add_argument("--h5-dir", default=None, help="keep the ensemble HDF5 files here (a rerun resumes them)")
    ap.add_argument("--report-only", action="store_true", help="rewrite ENSEMBLE.md from the JSON")
    args = ap.parse_args(argv)

    data = {}
    if os.path.exists(RESULTS):
        with open(RESULTS) as fh:
            data = json.load(fh)
    if args.report_only:
        write_report(data)
        return 0

    os.environ.setdefault("FFTMRE_FFT_PLANNER", "estimate")
    import fftmre

    mode = "quick" if args.quick else "full"
    cfg = MODES[mode]
    h5_dir = args.h5_dir or tempfile.mkdtemp(prefix="fftmre-ensemble-")
    os.makedirs(h5_dir, exist_ok=True)

    def log(msg):
        print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)

    command = ("python bench/ensemble_study.py" + (" --quick" if args.quick else "")
               + ("" if args.parts == ap.get_default("parts") else f" --parts {args.parts}")
               + (f" --h5-dir {args.h5_dir}" if args.h5_dir else ""))
    entry = {"commands": {**data.get(mode, {}).get("commands", {}),
                          **{p.strip(): command for p in args.parts.split(",") if p.strip()}},
             "machine": _machine(), "fftmre_version": fftmre.__version__, "date": time.strftime("%Y-%m-%d %H:%M"),
             "config": cfg, "h5_dir": h5_dir}
    cpu0 = time.process_time()
    t0 = time.perf_counter()
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    funcs = {"scatter": part_scatter, "resolution": part_resolution, "throughput": part_throughput}
    for p in parts:
        if p not in funcs:
            ap.error(f"unknown part {p!r}; choose from {sorted(funcs)}")
        entry[p] = funcs[p](cfg, h5_dir, log, data.get(mode, {}).get(p, []))
    entry["wall_time_s"] = time.perf_counter() - t0
    # the solves run in child processes: count their CPU time too
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    entry["cpu_time_s"] = time.process_time() - cpu0 + ru.ru_utime + ru.ru_stime
    data[mode] = {**data.get(mode, {}), **entry}
    os.makedirs(os.path.dirname(RESULTS), exist_ok=True)
    with open(RESULTS, "w") as fh:
        json.dump(data, fh, indent=1)
    write_report(data)
    log(f"done in {entry['wall_time_s']:.0f} s wall, {entry['cpu_time_s']:.0f} s CPU; wrote {RESULTS} and {REPORT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
