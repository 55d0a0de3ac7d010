"""Monte-Carlo ensemble study: scatter between random RVEs and ensemble throughput.

    python bench/ensemble_study.py --quick --parts scatter,resolution   # 24^3, 8 realisations (~10 min)
    python bench/ensemble_study.py --quick --parts throughput           # 64^3, 1 and 2 processes
    python bench/ensemble_study.py                # full mode (32^3, 20 % compression; about an hour)
    python bench/ensemble_study.py --report-only  # rewrite bench/ENSEMBLE.md from the JSON

Parts
-----
scatter     coefficient of variation (std / |mean| over realisations) of the final uniaxial nominal
            stress P33, and of the magnetization at a fixed field (solve_magnetic on the undeformed
            RVE), versus particles per RVE (5, 10, 20, 40) at a fixed volume fraction, with
            the number of realisations (and wall time) a 1 % 95 %-confidence interval of the mean
            would need; the mean small-strain shear modulus against mu (1 - c)^(-5/2)
            (Lopez-Pamies, Goudarzi & Danas 2013, rigid particles in an incompressible
            neo-Hookean matrix).
resolution  the same at 20 particles versus voxels per axis; the same seeds at every n, so the
            paired difference to the finest grid is the discretisation bias.
throughput  realisations per hour of fftmre.ensemble at 64^3 with 1 and 2 processes (one
            small-strain increment), with and without process start-up; set-up and FFT planning
            time per realisation reported apart.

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
    # quick: 24^3 gives 40 particles 5 voxels across (20 particles 6.4), where 12^3 (the first
    # version of this study) gave 2.5 and the voxelised particles touched; the Fourier
    # discretization (about 10-20x cheaper than fe at this size), 5 % compression; the resolution
    # rows reuse the 24^3 ensemble of the scatter rows (same seeds, same file)
    "quick": dict(n=24, particles=[5, 10, 20, 40], realisations=8, volume_fraction=0.2, contrast=1e2,
                  discretization="fourier", tol=1e-5, final_stretch=0.95, increments=1,
                  resolutions=[16, 24, 32], throughput_n=64, throughput_realisations=2),
    # full: 20 % compression at 32^3; estimated ~5600 CPU s (~50 min on 2 idle cores) from the quick
    # timings, not run yet
    "full": dict(n=32, particles=[5, 10, 20, 40], realisations=10, volume_fraction=0.2, contrast=1e2,
                 discretization="fourier", tol=1e-5, final_stretch=0.8, increments=4,
                 resolutions=[16, 24, 32], throughput_n=64, throughput_realisations=4,
                 # one realisation at 32^3 took 27-389 s on the loaded machine, one ran > 45 min: a
                 # realisation over the budget is recorded as failed (reason wall_time) and counted
                 max_wall_time=900.0),
}

# magnetization of every realisation: solve_magnetic on the undeformed RVE with the paper's
# particle (chi = 30, mu0 ms = 2.5 T) at mu0 H = 0.25 T, where the composite magnetization is
# 30-40 % of its saturation c ms (inside the particles, near the poles, the nonlinear range matters)
MAG_H = 2.0e5  # A/m
MAG_TOL = 1e-6

MAX_N = 256  # largest cubic grid a 24 GB machine holds for a mechanics solve (~1.2 kB per voxel)

SMALL_STRETCH = 0.99  # first step: 1 % compression, where the small-strain modulus is read


def throughput_steps():
    """The throughput load: one small-strain increment (F33 = 0.99, lateral faces stress free)."""
    return uniaxial_steps(0.99, 1)[:1]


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


def materials(contrast, pv=None, chi=0.0):
    """[matrix, particle] (plain), or the partial-volume list [matrix, particle, mixed bins...]."""
    from fftmre import Material

    mats = [Material(mu=MU, name="matrix"),
            Material(mu=contrast * MU, name="particle", **(dict(chi=chi, mu0_ms=2.5) if chi else {}))]
    if pv is None:
        return mats
    from fftmre.microstructure import PartialVolume

    # "midpoint" bins: the mixed materials depend on bins and rule only, so one list serves every
    # realisation of the ensemble (fftmre.ensemble takes one materials list)
    edges = np.linspace(0.0, 1.0, PV_BINS + 1)
    frac = np.concatenate([[0.0, 1.0], 0.5 * (edges[:-1] + edges[1:])])
    stub = PartialVolume(rve=None, fractions=None, bins=PV_BINS, rule=pv, bin_edges=edges, phase_fraction=frac,
                         counts=None)
    return stub.materials(*mats)


PV_BINS = 4  # interface bins of the partial-volume rows (bench/partial_volume.py uses the same)


def partial_volume_spheres(n, particles, volume_fraction, seed, rule="reuss"):
    """random_spheres re-voxelised with partial-volume interface phases (midpoint bins).

    Module level so that fftmre.ensemble can pickle it to the worker processes.
    """
    import fftmre

    rve = fftmre.random_spheres(n, particles, volume_fraction, seed=seed)
    return rve.with_partial_volume(bins=PV_BINS, rule=rule, fraction="midpoint").rve


def run_ensemble(cfg, n, particles, realisations, h5_dir, tag, workers=None, base_seed=0, fresh=False,
                 steps=None, pv=None):
    """One ensemble through fftmre.ensemble.

    Returns (EnsembleResult, wall time s, load averages at start and end, realisations run now);
    the others were found in the HDF5 file (resume) unless ``fresh`` deletes it first.
    """
    import fftmre
    from fftmre.ensemble import default_seeds, ensemble

    gen = (functools.partial(fftmre.random_spheres, n, particles, cfg["volume_fraction"]) if pv is None else
           functools.partial(partial_volume_spheres, n, particles, cfg["volume_fraction"], rule=pv))
    out = os.path.join(h5_dir, f"{tag}.h5")
    if fresh and os.path.exists(out):
        os.remove(out)
    ran = []
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    steps = steps or uniaxial_steps(cfg["final_stretch"], cfg["increments"])
    res = ensemble(gen, materials(cfg["contrast"], pv), steps,
                   seeds=default_seeds(realisations, base_seed=base_seed), out=out, workers=workers,
                   solve_options=dict(discretization=cfg["discretization"], tol=cfg["tol"],
                                      **({"max_wall_time": cfg["max_wall_time"]} if cfg.get("max_wall_time") else {})),
                   on_result=ran.append)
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


def geometry_diagnostics(res, n, particles, volume_fraction, pv=None):
    """Smallest surface gap in voxels and voxel clusters per realisation (regenerated from the seed).

    random_spheres keeps a surface gap of 0.1 r, which is below one voxel on coarse grids: there
    the centre-sampled spheres touch through voxel faces and act as one larger particle.
    """
    import fftmre

    gaps, clusters, mags = [], [], []
    pm = materials(1e2, pv, chi=30.0)
    fracs = []
    for r in res.realisations:
        rve = fftmre.random_spheres(n, particles, volume_fraction, seed=r.seed)
        if pv is not None:
            pvol = rve.with_partial_volume(bins=PV_BINS, rule=pv, fraction="midpoint")
            fracs.append(pvol.volume_fraction)
            mag_rve = pvol.rve
        else:
            fracs.append(rve.volume_fraction)
            mag_rve = rve
        # magnetization m3 = b3 / mu0 - h3 (undeformed: B3 / mu0 - H3), solved here in the driver:
        # it is cheap next to the mechanics (see the wall-time column)
        t0 = time.perf_counter()
        mr = fftmre.solve_magnetic(mag_rve, pm, H=[0.0, 0.0, MAG_H], discretization="fourier", tol=MAG_TOL, threads=1)
        mags.append((float(mr.b[2] / fftmre.MU0 - mr.h[2]), time.perf_counter() - t0, bool(mr.converged)))
        c = rve.centres / np.asarray(rve.size)
        d = c[:, None, :] - c[None, :, :]
        d -= np.round(d)
        dist = np.sqrt((d ** 2).sum(-1)) * rve.size[0]
        np.fill_diagonal(dist, np.inf)
        need = rve.radii[:, None] + rve.radii[None, :]
        gaps.append(float((dist - need).min() / rve.voxel_size[0]) if particles > 1 else math.nan)
        clusters.append(periodic_clusters(rve.phase))
    return gaps, clusters, mags, fracs


def summarise(res, wall, loads, ran, n, particles, volume_fraction, pv=None):
    """Scatter statistics of one ensemble (stresses in units of the matrix mu)."""
    gaps, clusters, mags, fracs = geometry_diagnostics(res, n, particles, volume_fraction, pv)
    m3 = np.array([m for m, _, ok in mags if ok])
    row = {"n": n, "particles": particles, "partial_volume": pv, "realisations": len(res), "converged": int(res.converged.sum()),
           "failures": [list(f[:3]) for f in res.failures], "wall_time_s": wall, "load_avg": list(loads),
           "ran_now": ran, "min_gap_voxels": float(np.nanmin(gaps)) if particles > 1 else None,
           "clusters_mean": float(np.mean(clusters)),
           "P33_final_by_seed": {str(r.seed): float(r.histories["P"][-1, 2, 2]) for r in res.realisations
                                 if r.converged},
           "clusters_by_seed": {str(r.seed): k for r, k in zip(res.realisations, clusters)},
           "M3_by_seed": {str(r.seed): m[0] for r, m in zip(res.realisations, mags)},
           "M3_over_H_mean": float(m3.mean() / MAG_H) if len(m3) else None,
           "cv_M3": float(m3.std(ddof=1) / abs(m3.mean())) if len(m3) > 1 else None,
           "magnetic_wall_per_realisation_s": float(np.mean([t for _, t, _ in mags])),
           "magnetic_converged": int(sum(ok for _, _, ok in mags))}
    if row["cv_M3"] is not None:
        k1 = math.ceil((1.96 * row["cv_M3"] / 0.01) ** 2)
        row["realisations_for_1pct_M3"] = k1
        row["cpu_hours_for_1pct_M3"] = k1 * row["magnetic_wall_per_realisation_s"] / 3600.0
    if row["converged"] == 0:
        return row
    P = res.histories["P"]
    F = res.histories["F"]
    p33 = P[:, -1, 2, 2]
    # plain: the voxel count; partial volume: the fraction-weighted volume (the ensemble's own
    # count of non-zero voxels would count every interface voxel as particle)
    c = np.array(fracs)[res.converged]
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
                                             f"n{cfg['n']}_p{p}")
        rows.append(_keep_timing(summarise(res, wall, loads, ran, cfg["n"], p, cfg["volume_fraction"]), previous))
        log(f"scatter n={cfg['n']} particles={p}: cv {rows[-1].get('cv_P33_final')}, {wall:.1f} s ({ran} run now)")
    return rows


def part_resolution(cfg, h5_dir, log, previous=()):
    rows = []
    for n in cfg["resolutions"]:
        res, wall, loads, ran = run_ensemble(cfg, n, 20, cfg["realisations"], h5_dir, f"n{n}_p20")
        rows.append(_keep_timing(summarise(res, wall, loads, ran, n, 20, cfg["volume_fraction"]), previous))
        log(f"resolution n={n}: cv {rows[-1].get('cv_P33_final')}, {wall:.1f} s ({ran} run now)")
    return rows


def fresh_process_startup():
    """Seconds for a fresh Python process to import fftmre and solve an 8^3 cell once.

    That is what every worker pays before its first realisation: interpreter start, imports and
    loading the cached numba kernels (cache=True, so no compilation once the cache is warm).
    """
    import subprocess

    code = ("import os, time; t = time.perf_counter(); import fftmre; "
            "from bench.ensemble_study import materials, throughput_steps; "
            "fftmre.solve(fftmre.lattice('sc', 0.2, 8), materials(1e2), throughput_steps(), "
            "discretization='fourier', threads=1); print(time.perf_counter() - t)")
    env = dict(os.environ, OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE", NUMBA_NUM_THREADS="1")
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    return time.perf_counter() - t0, float(out.stdout.strip().splitlines()[-1])


def part_pv_resolution(cfg, h5_dir, log, previous=()):
    """The resolution rows again with partial-volume voxelisation (Reuss rule, 4 midpoint bins)."""
    rows = []
    for n in cfg["resolutions"]:
        res, wall, loads, ran = run_ensemble(cfg, n, 20, cfg["realisations"], h5_dir, f"pvreuss_n{n}_p20", pv="reuss")
        rows.append(_keep_timing(summarise(res, wall, loads, ran, n, 20, cfg["volume_fraction"], pv="reuss"),
                                 previous))
        log(f"partial-volume resolution n={n}: cv {rows[-1].get('cv_P33_final')}, {wall:.1f} s ({ran} run now)")
    return rows


def part_throughput(cfg, h5_dir, log, previous=()):
    """Realisations per hour through fftmre.ensemble (local pool, 1 thread per process).

    Load: one small-strain increment (throughput_steps); every process count gets
    ``throughput_realisations`` realisations per process, so the two rows do the same work per
    process. Never resumed: a timing of realisations loaded from a file would be meaningless.
    """
    rows = []
    m = cfg["throughput_realisations"]
    startup_total, startup_inside = fresh_process_startup()
    for workers in (1, 2):
        k = m * workers
        res, wall, loads, _ = run_ensemble(cfg, cfg["throughput_n"], 20, k, h5_dir,
                                           f"throughput_n{cfg['throughput_n']}_w{workers}", workers=workers,
                                           base_seed=1 + workers, fresh=True, steps=throughput_steps())
        runs = [r.run for r in res.realisations]
        per = float(np.mean([r.get("wall_time", math.nan) for r in runs]))
        setup = float(np.mean([r.get("setup_time", math.nan) for r in runs]))
        plan = float(np.mean([r.get("plan_time", math.nan) for r in runs]))
        rows.append({"n": cfg["throughput_n"], "particles": 20, "processes": workers, "realisations": k,
                     "converged": int(res.converged.sum()), "wall_time_s": wall,
                     "realisations_per_hour": 3600.0 * k / wall,
                     "solve_time_per_realisation_s": per, "setup_time_per_realisation_s": setup,
                     "plan_time_per_realisation_s": plan,
                     "steady_realisations_per_hour": 3600.0 * workers / per,
                     "krylov_per_realisation": float(res.histories["krylov_iterations"].sum(axis=1).mean()),
                     "startup_fresh_process_s": startup_total, "startup_import_and_first_solve_s": startup_inside,
                     "load_avg": list(loads)})
        log(f"throughput n={cfg['throughput_n']} processes={workers}: {rows[-1]['realisations_per_hour']:.0f} /h "
            f"({per:.1f} s per realisation)")
    return rows


# ------------------------------------------------------------------------------------------------
# report
# ------------------------------------------------------------------------------------------------

def _f(v, fmt="{:.3g}"):
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


def _scatter_table(rows, key):
    head = (f"| {key} | realisations (converged) | achieved c | P33 at end / mu, mean | std | cv | 95 % CI of mean | "
            "mu_eff / mu (1 % strain) | mu (1-c)^-5/2 / mu | wall per realisation (s) | Krylov per realisation | "
            "realisations for 1 % | CPU h for 1 % | M3 / H, mean | cv M3 | realisations for 1 % (M3) | "
            "magnetic wall per realisation (s) | min gap (voxels) | voxel clusters (mean) | load avg |")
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
            _f(r.get("cpu_hours_for_1pct"), "{:.2g}"), _f(r.get("M3_over_H_mean"), "{:.4f}"),
            _f(None if r.get("cv_M3") is None else 100 * r["cv_M3"], "{:.2f} %"),
            _f(r.get("realisations_for_1pct_M3"), "{:d}"), _f(r.get("magnetic_wall_per_realisation_s"), "{:.2f}"),
            _f(r.get("min_gap_voxels"), "{:.2f}"),
            _f(r.get("clusters_mean"), "{:.1f}"), "/".join(f"{v:.1f}" for v in r["load_avg"]),
        ]) + " |")
        if r["failures"]:
            lines.append(f"|  | failures: {r['failures']} |" + " |" * (head.count("|") - 3))
    return lines


def _bias_notes(res_rows, what):
    """Paired (same seeds) relative difference of P33 and M3 to the finest grid of ``res_rows``."""
    notes = []
    if len(res_rows) < 2:
        return notes
    fine = res_rows[-1]
    for key, label in (("P33_final_by_seed", "final P33"), ("M3_by_seed", "M3")):
        parts = []
        for r in res_rows[:-1]:
            common = [s for s in r.get(key, {}) if s in fine.get(key, {})]
            if len(common) < 2:
                continue
            rel = np.array([r[key][s] / fine[key][s] - 1.0 for s in common])
            parts.append(f"n = {r['n']}: {100 * rel.mean():+.2f} % ± "
                         f"{100 * rel.std(ddof=1) / np.sqrt(len(rel)):.2f} %")
        if parts:
            notes.append(f"Resolution bias of the {label}, {what} (paired over the same seeds, relative to "
                         f"n = {fine['n']}, mean ± standard error): " + "; ".join(parts) + ". The same centres are "
                         "voxelised at every n, so this difference is the discretisation error alone, free of the "
                         "scatter.")
    return notes


def _order_fit(rows, key="P33_final_by_seed"):
    """Observed order p and constant a of Q(n) = Q* (1 + a n^-p) from the three finest grids, paired by seed.

    The differences to the finest grid, d_i = <Q_i / Q_f - 1> over common seeds, fix p through
    d_1 / d_2 = (n_1^-p - n_f^-p) / (n_2^-p - n_f^-p) (bisection) and then a. Returns None when the
    differences do not shrink monotonically (no asymptotic range yet).
    """
    if len(rows) < 3:
        return None
    r1, r2, rf = rows[-3], rows[-2], rows[-1]
    d = []
    for r in (r1, r2):
        common = [s for s in r.get(key, {}) if s in rf.get(key, {})]
        if len(common) < 2:
            return None
        d.append(float(np.mean([r[key][s] / rf[key][s] - 1.0 for s in common])))
    n1, n2, nf = r1["n"], r2["n"], rf["n"]
    if d[0] * d[1] <= 0 or abs(d[0]) <= abs(d[1]):
        return None
    ratio = d[0] / d[1]

    def g(p):
        return (n1 ** -p - nf ** -p) / (n2 ** -p - nf ** -p) - ratio

    lo, hi = 0.05, 6.0
    if g(lo) * g(hi) > 0:
        return None
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if g(lo) * g(mid) > 0 else (lo, mid)
    p = 0.5 * (lo + hi)
    a = d[1] / (n2 ** -p - nf ** -p)
    return {"p": p, "a": a, "grids": (n1, n2, nf), "d": d, "error_finest": a * nf ** -p}


def _one_percent_notes(d):
    """Grid and realisations for a 1 % answer: 0.5 % discretisation bias (fitted order) + 0.5 % CI half-width."""
    notes = []
    for part, what in (("resolution", "plain"), ("pv_resolution", "partial-volume")):
        rows = sorted(d.get(part, []), key=lambda r: r["n"])
        fit = _order_fit(rows)
        if fit is None:
            if len(rows) >= 3:
                notes.append(f"Voxels for a given accuracy ({what} voxelisation, 20 particles, final P33): the paired "
                             f"differences to n = {rows[-1]['n']} on n = {', '.join(str(r['n']) for r in rows[:-1])} "
                             "fit no positive order of convergence (they do not shrink like a power of 1/n: voxel "
                             "bridges between close particles open and close with n), so no grid is predicted.")
            continue
        rf = rows[-1]
        if fit["p"] < 0.8:
            notes.append(
                f"Voxels for a 1 % answer, fitted ({what} voxelisation, 20 particles, final P33): the paired "
                f"differences to n = {rf['n']} ({100 * fit['d'][0]:+.2f} % at n = {fit['grids'][0]}, "
                f"{100 * fit['d'][1]:+.2f} % at n = {fit['grids'][1]}) give an observed order p = {fit['p']:.2f}, "
                "below the first order of a stair-cased interface: these grids are not in the asymptotic range "
                "(voxel bridges between close particles open and close as n changes), so no grid for 1 % is "
                "predicted from them.")
            continue
        walls = [(r["n"], r["wall_per_realisation_s"]) for r in rows if r.get("wall_per_realisation_s")]
        beta = (np.polyfit(np.log([w[0] for w in walls]), np.log([w[1] for w in walls]), 1)[0]
                if len(walls) >= 2 else 3.0)
        cv = rf.get("cv_P33_final")

        def grid_for(tb):  # smallest FFT-friendly grid whose fitted discretisation error is <= tb
            n_t = (abs(fit["a"]) / tb) ** (1.0 / fit["p"])
            n_t = int(math.ceil(min(max(n_t, 8.0), 1e4) / 8.0) * 8)
            return n_t, rf["wall_per_realisation_s"] * (n_t / rf["n"]) ** beta

        n1, w1 = grid_for(0.01)
        text = (f"Voxels for a given accuracy, fitted ({what} voxelisation, 20 particles, final P33): the paired "
                f"differences to n = {rf['n']} ({100 * fit['d'][0]:+.2f} % at n = {fit['grids'][0]}, "
                f"{100 * fit['d'][1]:+.2f} % at n = {fit['grids'][1]}) give an observed order p = {fit['p']:.2f} and "
                f"an error of {100 * fit['error_finest']:+.2f} % at n = {rf['n']}; the discretisation error alone "
                f"falls to 1 % at n = {n1} (grids rounded up to a multiple of 8). The wall time per realisation "
                f"grows like n^{beta:.2f} over the grids measured (this machine, 1 thread, loaded).")
        for total in (0.05, 0.01):  # half of the budget to the bias, half to the 95 % CI half-width
            n_t, w_t = grid_for(total / 2)
            k = int(math.ceil((1.96 * cv / (total / 2)) ** 2)) if cv else None
            text += (f" A {100 * total:g} % answer ({100 * total / 2:g} % bias + {100 * total / 2:g} % statistics) "
                     f"needs n = {n_t} (~{w_t:.0f} s per realisation)"
                     + (f" and {max(k, 2)} realisations at cv = {100 * cv:.1f} %: ~{max(k, 2) * w_t / 3600:.2g} CPU h"
                        if k else "")
                     + (f" (n = {n_t} is beyond the ~{MAX_N}^3 that 24 GB hold at ~1.2 kB per voxel)"
                        if n_t > MAX_N else "") + ".")
        notes.append(text + " Predicted from the fit, not measured beyond the finest grid.")
    return notes


def _extrapolation_notes(d):
    """First-order (p = 1) Richardson estimate of the means from the two finest grids of both voxelisations.

    Plain voxelisation converges from above and partial volume (Reuss) from below in this study, so
    the two extrapolations bracket-check each other; their difference is the honest uncertainty.
    """
    rows = {part: sorted(d.get(part, []), key=lambda r: r["n"]) for part in ("resolution", "pv_resolution")}
    if any(len(v) < 2 for v in rows.values()):
        return []
    out, est = [], {}
    for key, label in (("mu_eff_mean", "mu_eff / mu"), ("P33_final_mean", "final P33 / mu"),
                       ("M3_over_H_mean", "M3 / H")):
        parts = []
        for part, what in (("resolution", "plain"), ("pv_resolution", "partial volume")):
            a, b = rows[part][-2], rows[part][-1]
            if a.get(key) is None or b.get(key) is None:
                continue
            # Q(h) = Q* + C h: Q* = (n_b Q_b - n_a Q_a) / (n_b - n_a)
            q = (b["n"] * b[key] - a["n"] * a[key]) / (b["n"] - a["n"])
            est.setdefault(key, []).append(q)
            parts.append(f"{what} {a[key]:.4f} (n = {a['n']}) -> {b[key]:.4f} (n = {b['n']}) -> {q:.4f}")
        if len(est.get(key, [])) == 2:
            lo, hi = sorted(est[key])
            parts.append(f"the two extrapolations differ by {100 * (hi - lo) / abs(0.5 * (hi + lo)):.1f} %")
        out.append(f"Continuum estimate of the mean {label} (20 particles, p = 1 Richardson on the two finest grids): "
                   + "; ".join(parts) + ".")
    if len(est.get("mu_eff_mean", [])) == 2:
        c = d["config"]["volume_fraction"]
        lp = MU * (1.0 - c) ** -2.5
        lo, hi = sorted(est["mu_eff_mean"])
        out.append(f"Against mu (1-c)^-5/2 = {lp:.3f} at the continuum c = {c}: the extrapolated mean small-strain "
                   f"modulus lies in [{lo:.3f}, {hi:.3f}] ({100 * (lo / lp - 1):+.1f} % .. {100 * (hi / lp - 1):+.1f} %); "
                   "the excess of the raw plain-voxel values in the scatter table over the estimate is mostly "
                   "voxelisation error.")
    pl = {r["n"]: r for r in rows["resolution"]}
    cmp = [f"n = {r['n']}: {100 * pl[r['n']]['cv_P33_final']:.1f} % plain vs {100 * r['cv_P33_final']:.1f} % "
           f"partial volume (M3: {100 * pl[r['n']]['cv_M3']:.1f} % vs {100 * r['cv_M3']:.1f} %)"
           for r in rows["pv_resolution"] if r["n"] in pl and r.get("cv_P33_final") and pl[r["n"]].get("cv_P33_final")
           and r.get("cv_M3") and pl[r["n"]].get("cv_M3")]
    if cmp:
        out.append("Scatter (cv of the final P33) of the same arrangements, plain vs partial-volume voxelisation: "
                   + "; ".join(cmp) + ". The extra plain-voxel scatter is consistent with voxel bridges between "
                   "close particles (the outliers above), which interface phases make softer; this was not isolated.")
    return out


def _auto_notes(d):
    notes = []
    rows = list(d.get("scatter", [])) + list(d.get("resolution", [])) + list(d.get("pv_resolution", []))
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
        ratio = tp[2]["realisations_per_hour"] / tp[1]["realisations_per_hour"]
        notes.append(f"Throughput with 2 processes is {ratio:.2f}x that with 1 (ideal 2x) at load average "
                     f"{tp[2]['load_avg'][0]:.1f} / {tp[1]['load_avg'][0]:.1f} on 2 cores; the solve time of one "
                     f"realisation went from {tp[1]['solve_time_per_realisation_s']:.0f} s to "
                     f"{tp[2]['solve_time_per_realisation_s']:.0f} s"
                     + (" (the two processes compete for memory bandwidth and for cores used by other work)"
                        if tp[2]["solve_time_per_realisation_s"] > 1.2 * tp[1]["solve_time_per_realisation_s"] else ""))
        if all(tp[k].get("krylov_per_realisation") for k in (1, 2)):
            it1 = tp[1]["solve_time_per_realisation_s"] / tp[1]["krylov_per_realisation"]
            it2 = tp[2]["solve_time_per_realisation_s"] / tp[2]["krylov_per_realisation"]
            notes[-1] += (f"; per Krylov iteration {1e3 * it1:.0f} ms with 1 process and {1e3 * it2:.0f} ms with 2 "
                          f"({it2 / it1:.2f}x): iterations per second of 2 processes together = "
                          f"{2 * it1 / it2:.2f}x those of 1, seed-independent; with the load average above the "
                          "core count, the second process found no idle core (an idle-machine scaling was not "
                          "measured)")
        notes[-1] += "."
    for part, what in (("resolution", "plain voxelisation"), ("pv_resolution", "partial volume")):
        notes += _bias_notes(sorted(d.get(part, []), key=lambda r: r["n"]), what)
    notes += _extrapolation_notes(d)
    notes += _one_percent_notes(d)
    sc = [r for r in d.get("scatter", []) if r.get("mu_eff_mean") is not None]
    if sc:
        notes.append("Mean small-strain modulus against mu (1-c)^-5/2 (rigid particles, Lopez-Pamies et al. 2013): "
                     + "; ".join(f"{r['particles']} particles {r['mu_eff_mean']:.3f} vs {r['mu_lopez_pamies']:.3f} "
                                 f"({100 * (r['mu_eff_mean'] / r['mu_lopez_pamies'] - 1):+.1f} %)" for r in sc)
                     + f". Finite contrast ({d['config']['contrast']:.0e}) alone would put the FFT result below the "
                       f"rigid estimate; an excess of these raw n = {d['config']['n']} values measures the "
                       "coarse voxelisation (stair-cased, face-touching particles stiffen; in the partial-volume study "
                       "below plain voxelisation of the SC lattice overestimates the modulus by several % at 24-32 "
                       "voxels per cell); see the extrapolated comparison above.")
        best = [(r.get("cpu_hours_for_1pct"), r["particles"]) for r in sc if r.get("cpu_hours_for_1pct") is not None]
        bestm = [(r.get("cpu_hours_for_1pct_M3"), r["particles"]) for r in sc
                 if r.get("cpu_hours_for_1pct_M3") is not None]
        if best and bestm:
            b, bm = min(best), min(bestm)
            rb = next(r for r in sc if r["particles"] == b[1])
            rm = next(r for r in sc if r["particles"] == bm[1])
            notes.append(f"A 1 % (95 % CI half-width) answer for the mean stress is cheapest with {b[1]} particles: "
                         f"{rb['realisations_for_1pct']} realisations of {rb['n']}^3 voxels, {b[0]:.2g} CPU h; for the "
                         f"magnetization with {bm[1]} particles: {rm['realisations_for_1pct_M3']} realisations, "
                         f"{bm[0]:.2g} CPU h (statistical error only; the resolution bias above adds to it).")
    for part, what in (("resolution", "plain"), ("pv_resolution", "partial-volume")):
        rr = sorted(d.get(part, []), key=lambda r: r["n"])
        if len(rr) >= 2 and rr[-1].get("P33_final_mean") and rr[-2].get("P33_final_mean"):
            step = rr[-2]["P33_final_mean"] / rr[-1]["P33_final_mean"] - 1.0
            notes.append(f"Voxels for a 1 % answer ({what} voxelisation, 20 particles): the mean final P33 still moves "
                         f"by {100 * step:+.2f} % from n = {rr[-2]['n']} to n = {rr[-1]['n']} "
                         + ("(more than 1 %: the finest grid here does not yet give a 1 % answer, whatever the "
                            "number of realisations)" if abs(step) > 0.01 else
                            "(within 1 %, though a single step does not prove convergence)")
                         + f"; one realisation at n = {rr[-1]['n']} costs {rr[-1]['wall_per_realisation_s']:.0f} s "
                           f"and {rr[-1].get('realisations_for_1pct', '-')} of them give a 1 % CI there.")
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
                f"{c['contrast']:.0e} (these are the statistics of a {c['contrast']:.0e}-contrast composite: at 20 % "
                "compression such a cap puts the SC 20 % stress 74 % below the 8e7 one, at 5 % far less; "
                "REPORT.md, cap sections; 8e7 ensembles at 32^3 do not fit this machine's hours); "
                f"`{c['discretization']}` "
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
                "particles touch). Magnetization: M3 = b3 / mu0 - h3 of the undeformed RVE from "
                f"`solve_magnetic` at H = ({MAG_H:.0e} A/m along 3) with particles chi = 30, mu0 ms = 2.5 T (the "
                "paper's; M3 is then 30-40 % of the composite saturation c ms), Fourier discretization, tol "
                f"{MAG_TOL:g}, in the driver process; cv M3 and realisations for 1 % (M3) as for P33, the CPU h for "
                "it counts the magnetic solves only.", ""]
        if d.get("scatter"):
            out += [f"### Scatter versus particles per RVE ({c['n']}^3 voxels)", ""]
            out += _scatter_table(d["scatter"], "particles") + [""]
        if d.get("resolution"):
            out += ["### Scatter versus resolution (20 particles)", ""]
            out += _scatter_table(d["resolution"], "n") + [""]
        if d.get("pv_resolution"):
            out += ["### Scatter versus resolution, partial-volume voxelisation (20 particles, Reuss, "
                    f"{PV_BINS} midpoint bins)", "",
                    "Same seeds and load as the table above; interface voxels are mixed phases "
                    "(`RVE.with_partial_volume(bins=4, rule='reuss', fraction='midpoint')`, see the partial-volume "
                    "section); achieved c is the fraction-weighted volume; min gap and voxel clusters refer to the "
                    "plain map of the same centres.", ""]
            out += _scatter_table(d["pv_resolution"], "n") + [""]
        if d.get("throughput"):
            out += [f"### Throughput ({c['throughput_n']}^3 voxels, 20 particles, fftmre.ensemble local pool)", "",
                    "| processes | realisations | wall (s, incl. start-up) | realisations / hour (incl. start-up) | "
                    "realisations / hour (steady) | wall per realisation (s) | of which set-up (s) | of which FFT "
                    "plans (s) | Krylov per realisation | fresh-process start-up (s) | load avg |",
                    "|---|---|---|---|---|---|---|---|---|---|---|"]
            for r in d["throughput"]:
                out.append(f"| {r['processes']} | {r['realisations']} ({r['converged']} converged) | "
                           f"{r['wall_time_s']:.1f} | {r['realisations_per_hour']:.0f} | "
                           f"{_f(r.get('steady_realisations_per_hour'), '{:.0f}')} | "
                           f"{r['solve_time_per_realisation_s']:.1f} | "
                           f"{_f(r.get('setup_time_per_realisation_s'), '{:.2f}')} | "
                           f"{_f(r.get('plan_time_per_realisation_s'), '{:.3f}')} | "
                           f"{_f(r.get('krylov_per_realisation'), '{:.0f}')} | "
                           f"{_f(r.get('startup_fresh_process_s'), '{:.1f}')} | "
                           + "/".join(f"{v:.1f}" for v in r["load_avg"]) + " |")
            out += ["", "Load of a throughput realisation: one increment of 1 % uniaxial compression (F33 = 0.99, "
                    "lateral faces stress free), 20 particles at c = 0.2, contrast capped as above; steady = "
                    "3600 x processes / wall per realisation (start-up excluded); set-up = grid, FFTW plans "
                    "(estimate planner) and material model before the first increment; fresh-process start-up = "
                    "a new interpreter importing fftmre, loading the cached numba kernels and solving one 8^3 "
                    "increment (what each worker pays once). Environment per worker: fftmre.ensemble gives each "
                    "1 FFT/numba thread and OMP/OpenBLAS/MKL threads = 1; this script adds OMP_WAIT_POLICY = "
                    "PASSIVE. The two rows use different seeds (the Krylov column differs), so compare the time per "
                    "Krylov iteration in the observations."]
            out.append("")
        notes = _auto_notes(d)
        if notes:
            out += ["Observations (derived from the data above):", ""] + [f"- {n}" for n in notes] + [""]
    pv_json = os.path.join(HERE, "results", "ensemble_partial_volume.json")
    if os.path.exists(pv_json):
        from bench import partial_volume

        with open(pv_json) as fh:
            out += partial_volume.report_lines(json.load(fh))
    with open(REPORT, "w") as fh:
        fh.write("\n".join(out))



def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small grids and few realisations")
    ap.add_argument("--parts", default="scatter,resolution,pv_resolution,throughput", help="comma list of parts to run")
    ap.add_argument("--h5-dir", default=None, help="keep the ensemble HDF5 files here (a rerun resumes them)")
    ap.add_argument("--report-only", action="store_true", help="rewrite ENSEMBLE.md from the JSON")
    ap.add_argument("--resolutions", default=None,
                    help="comma list of grids for the resolution parts instead of the mode's (rows of other grids "
                         "already in the JSON are kept)")
    ap.add_argument("--realisations", type=int, default=None,
                    help="realisations per ensemble instead of the mode's (the first seeds are the same for any "
                         "count, so a rerun with --h5-dir reuses finished ones)")
    args = ap.parse_args(argv)

    data = {}
    if os.path.exists(RESULTS):
        with open(RESULTS) as fh:
            data = json.load(fh)
    if args.report_only:
        write_report(data)
        return 0

    os.environ.setdefault("FFTMRE_FFT_PLANNER", "estimate")
    # worker processes inherit it: idle OpenMP threads sleep instead of spinning on a shared machine
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import fftmre

    mode = "quick" if args.quick else "full"
    cfg = dict(MODES[mode])
    if args.realisations:
        cfg["realisations"] = int(args.realisations)
    if args.resolutions:
        cfg["resolutions"] = [int(v) for v in args.resolutions.split(",") if v.strip()]
    h5_dir = args.h5_dir or tempfile.mkdtemp(prefix="fftmre-ensemble-")
    os.makedirs(h5_dir, exist_ok=True)

    def log(msg):
        print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)

    command = ("python bench/ensemble_study.py" + (" --quick" if args.quick else "")
               + ("" if args.parts == ap.get_default("parts") else f" --parts {args.parts}")
               + (f" --resolutions {args.resolutions}" if args.resolutions else "")
               + (f" --realisations {args.realisations}" if args.realisations else "")
               + (f" --h5-dir {args.h5_dir}" if args.h5_dir else ""))
    entry = {"commands": {**data.get(mode, {}).get("commands", {}),
                          **{p.strip(): command for p in args.parts.split(",") if p.strip()}},
             "machine": _machine(), "fftmre_version": fftmre.__version__, "date": time.strftime("%Y-%m-%d %H:%M"),
             "config": cfg, "h5_dir": h5_dir}
    cpu0 = time.process_time()
    t0 = time.perf_counter()
    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    funcs = {"scatter": part_scatter, "resolution": part_resolution, "pv_resolution": part_pv_resolution,
             "throughput": part_throughput}
    for p in parts:
        if p not in funcs:
            ap.error(f"unknown part {p!r}; choose from {sorted(funcs)}")
        previous = list(data.get(mode, {}).get(p, [])) + (list(entry.get("scatter", [])) if p == "resolution" else [])
        entry[p] = funcs[p](cfg, h5_dir, log, previous)
        if p in ("resolution", "pv_resolution"):  # keep the grids this run did not touch
            done = {r["n"] for r in entry[p]}
            entry[p] = sorted(entry[p] + [r for r in data.get(mode, {}).get(p, []) if r["n"] not in done],
                              key=lambda r: r["n"])
    entry["wall_time_s"] = time.perf_counter() - t0
    # the solves run in child processes: count their CPU time too
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    entry["cpu_time_s"] = time.process_time() - cpu0 + ru.ru_utime + ru.ru_stime
    if os.path.exists(RESULTS):  # another run of this script may have stored its parts meanwhile
        with open(RESULTS) as fh:
            data = json.load(fh)
    entry["commands"] = {**data.get(mode, {}).get("commands", {}), **entry["commands"]}
    data[mode] = {**data.get(mode, {}), **entry}
    os.makedirs(os.path.dirname(RESULTS), exist_ok=True)
    with open(RESULTS, "w") as fh:
        json.dump(data, fh, indent=1)
    write_report(data)
    log(f"done in {entry['wall_time_s']:.0f} s wall, {entry['cpu_time_s']:.0f} s CPU; wrote {RESULTS} and {REPORT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
