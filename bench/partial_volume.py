"""Does partial-volume voxelisation buy accuracy per unit of wall time?

    python bench/partial_volume.py --quick        # mechanics n = 8..32 (+ 48, 64, 96 reference), magnetics 8..64 (+ 96..160); 22 min here, mostly the 96^3 references
    python bench/partial_volume.py                # full: mechanics up to 64, references 80..128 (not run yet; expect > 1 h)
    python -m bench.partial_volume --quick        # the same as a module (not in bench/__main__.py EXTRA)

Simple-cubic lattice, continuum volume fraction 0.2, two quantities:

mechanics   effective modulus from 1 % uniaxial compression along a cube axis with stress-free
            lateral faces, mu_eff = P33 / (lambda - lambda^-2) (exact for an incompressible
            neo-Hookean; at 1 % it is the small-strain <100> modulus up to O(strain)), incompressible
            neo-Hookean matrix mu = 1 and particles capped at mu_p = 100 mu (a contrast at which
            the Fourier-discretisation solves take seconds; the paper's 8e7 is out of reach here);
magnetics   effective relative permeability mu_eff / mu0 = <B>_3 / (mu0 H_3), linear, particle
            chi = 30 (the paper's), matrix chi = 0.

Series: ``plain`` (centre-sampled phase map, 2 phases) and ``pv-<rule>`` (interface voxels binned
into ``bins`` extra phases mixed by ``rule``, :meth:`fftmre.microstructure.RVE.with_partial_volume`,
fractions from 4^3 sub-samples). Reference: Richardson extrapolation Q(h) = Q* + C h^p fitted
on three fine grids for every partial-volume rule (plain voxelisation oscillates with n and is not
extrapolable); the reference is the median of the rule extrapolations and the reference
uncertainty half their range. Wall time = voxelisation + solve (set-up, FFT plans and
iterations), one thread, FFTW estimate plans, ``nice``-d on a shared 2-core machine (the load
average is recorded).
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
import warnings

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
RESULTS = os.path.join(HERE, "results", "ensemble_partial_volume.json")

if ROOT not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

VOLUME_FRACTION = 0.2
CONTRAST = 1e2          # particle / matrix shear modulus (capped, see the docstring)
CHI = 30.0              # particle susceptibility (paper)
BINS = 4
SUBVOXEL = 4
RULES = ("reuss", "geometric", "voigt")
TARGETS = (0.05, 0.02, 0.01)

MODES = {
    "quick": dict(mech=[8, 10, 12, 16, 20, 24, 32], mag=[8, 10, 12, 16, 20, 24, 32, 48, 64],
                  mech_ref=[48, 64, 96], mag_ref=[96, 128, 160], tol=1e-6, mag_tol=1e-8),
    "full": dict(mech=[8, 10, 12, 16, 20, 24, 32, 40, 48, 64], mag=[8, 10, 12, 16, 20, 24, 32, 48, 64],
                 mech_ref=[80, 96, 128], mag_ref=[128, 160, 192], tol=1e-6, mag_tol=1e-8),
}


def _series_rve(n, series, contrast=CONTRAST):
    """(rve, materials, voxelisation seconds, {plain count fraction, weighted fraction}) of a series."""
    import fftmre
    from fftmre import Material

    matrix = Material(mu=1.0, name="matrix")
    particle = Material(mu=contrast, chi=CHI, mu0_ms=2.5, name="particle")
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # coarse grids miss 20 %: that is what is being measured
        rve = fftmre.lattice("sc", VOLUME_FRACTION, n)
    if series == "plain":
        return rve, [matrix, particle], time.perf_counter() - t0, rve.volume_fraction
    rule = series.split("-", 1)[1]
    pv = rve.with_partial_volume(bins=BINS, rule=rule, subvoxel=SUBVOXEL)
    return pv.rve, pv.materials(matrix, particle), time.perf_counter() - t0, pv.volume_fraction


def solve_mechanics(n, series, tol, contrast=CONTRAST):
    import fftmre
    from fftmre import Step

    rve, mats, t_vox, c = _series_rve(n, series, contrast)
    free_p = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]
    steps = [Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.99]], P=free_p, duration=1.0, increments=1)]
    t0 = time.perf_counter()
    res = fftmre.solve(rve, mats, steps, discretization="fourier", tol=tol, threads=1)
    wall = time.perf_counter() - t0
    lam = res.F[-1, 2, 2]
    return dict(n=n, series=series, value=float(res.P[-1, 2, 2] / (lam - lam ** -2.0)), solve_s=wall,
                voxelise_s=t_vox, wall_s=wall + t_vox, krylov=int(np.sum(res.krylov_iterations)),
                volume_fraction=c, phases=len(mats))


def solve_magnetics(n, series, tol):
    import fftmre

    rve, mats, t_vox, c = _series_rve(n, series)
    H = 1e3
    t0 = time.perf_counter()
    res = fftmre.solve_magnetic(rve, mats, H=[0.0, 0.0, H], linear=True, discretization="fourier", tol=tol,
                                threads=1)
    wall = time.perf_counter() - t0
    return dict(n=n, series=series, value=float(res.B[2] / (fftmre.MU0 * H)), solve_s=wall, voxelise_s=t_vox,
                wall_s=wall + t_vox, krylov=int(res.cg), volume_fraction=c, phases=len(mats))


def richardson(ns, qs):
    """Q* and p of Q(h) = Q* + C h^p through three (n, Q) points (h = 1/n).

    p from the ratio (Q1 - Q2)/(Q2 - Q3) by bisection on [0.25, 4]; if the three points are not
    monotone (no such p), p = 1 on the two finest.
    """
    h = 1.0 / np.asarray(ns, float)
    q = np.asarray(qs, float)
    d1, d2 = q[0] - q[1], q[1] - q[2]
    p = None
    if d1 * d2 > 0:
        target = d1 / d2

        def g(pp):
            return (h[0] ** pp - h[1] ** pp) / (h[1] ** pp - h[2] ** pp) - target

        lo, hi = 0.25, 4.0
        if g(lo) * g(hi) < 0:
            for _ in range(100):
                mid = 0.5 * (lo + hi)
                if g(lo) * g(mid) <= 0:
                    hi = mid
                else:
                    lo = mid
            p = 0.5 * (lo + hi)
    if p is None:
        p = 1.0
    C = (q[1] - q[2]) / (h[1] ** p - h[2] ** p)
    return float(q[2] - C * h[2] ** p), float(p)


def run_quantity(name, grids, ref_grids, tol, log, contrast=CONTRAST):
    fn = (functools.partial(solve_mechanics, contrast=contrast) if name == "mechanics" else solve_magnetics)
    series = ["plain"] + [f"pv-{r}" for r in RULES]
    runs = []
    for n in grids:
        for s in series:
            runs.append(fn(n, s, tol))
            log(f"{name} n={n} {s}: {runs[-1]['value']:.5f} in {runs[-1]['wall_s']:.2f} s")
    refs = []
    for n in ref_grids:
        for s in series:
            refs.append(fn(n, s, tol))
            log(f"{name} reference n={n} {s}: {refs[-1]['value']:.5f} in {refs[-1]['wall_s']:.1f} s")
    return analyse(dict(runs=runs, reference_runs=refs))


# fitted Richardson orders outside this range mean the three grids are not yet asymptotic for that
# rule (first-order interface errors should give p ~ 1): such extrapolations are shown, not used
P_ACCEPT = (0.75, 3.0)
FLAT = 1e-3


def analyse(q):
    """Reference, errors and costs from the raw runs (recomputed by the report, so a change of the
    analysis needs no rerun).

    Reference = median of the Richardson extrapolations of the partial-volume rules whose fitted
    order lies in P_ACCEPT or whose two finest values differ by < FLAT (all of them if fewer than
    two qualify); its uncertainty = half the range of
    those; ``spread`` = the range of all extrapolations, accepted or not.
    """
    runs, refs = q["runs"], q["reference_runs"]
    ref_grids = sorted({r["n"] for r in refs})
    series = ["plain"] + [f"pv-{r}" for r in RULES]
    extrap = {}
    for s in series[1:]:
        qs = [next(r["value"] for r in refs if r["n"] == n and r["series"] == s) for n in ref_grids]
        v, p = richardson(ref_grids, qs)
        fitted = (qs[0] - qs[1]) * (qs[1] - qs[2]) > 0 and P_ACCEPT[0] <= p <= P_ACCEPT[1] and p != 1.0
        # no order could be fitted but the series has stopped moving (< 0.1 % between the two finest
        # grids): its assumed-p extrapolation is as good a reference as any fitted one
        flat = abs(qs[2] / qs[1] - 1.0) < FLAT
        extrap[s] = dict(value=v, p=p, accepted=bool(fitted or flat), flat=bool(flat))
    vals = [e["value"] for e in extrap.values() if e["accepted"]]
    if len(vals) < 2:
        vals = [e["value"] for e in extrap.values()]
    allv = [e["value"] for e in extrap.values()]
    ref = float(np.median(vals))
    for r in runs + refs:
        r["rel_error"] = (r["value"] - ref) / ref
    return dict(runs=runs, reference_runs=refs, extrapolations=extrap, reference=ref,
                reference_uncertainty=0.5 * (max(vals) - min(vals)), spread=[min(allv), max(allv)],
                cost=cost_for_targets(runs + refs, series))


def cost_for_targets(runs, series):
    """Per series and target: the coarsest n from which |error| stays <= target on every finer grid
    of the study, and the wall time there (a lucky crossing of zero does not count)."""
    out = {}
    for s in series:
        rs = sorted((r for r in runs if r["series"] == s), key=lambda r: r["n"])
        out[s] = {}
        for t in TARGETS:
            hit = None
            for i, r in enumerate(rs):
                if all(abs(x["rel_error"]) <= t for x in rs[i:]):
                    hit = r
                    break
            out[s][f"{t:g}"] = None if hit is None else dict(n=hit["n"], wall_s=hit["wall_s"])
    return out


# ------------------------------------------------------------------------------------------------
# report (rendered into bench/ENSEMBLE.md by bench/ensemble_study.py)
# ------------------------------------------------------------------------------------------------

_LABEL = {"mechanics": ("mu_eff / mu (1 % uniaxial, contrast {contrast:.0e})", "Krylov"),
          "magnetics": ("mu_eff / mu0 (linear, chi = 30)", "CG")}


def _quantity_lines(name, q, contrast=CONTRAST):
    q = analyse(q)
    series = ["plain"] + [f"pv-{r}" for r in RULES]
    label, it = _LABEL[name]
    label = label.format(contrast=contrast)
    ex = "; ".join(f"{s}: {e['value']:.4f} (p = {e['p']:.2f}{', flat' if e.get('flat') else ''}{'' if e['accepted'] else ', not used'})"
                   for s, e in q["extrapolations"].items())
    ref_ns = sorted({r["n"] for r in q["reference_runs"]})
    lines = [f"#### {name}: {label}", "",
             f"Reference {q['reference']:.4f} ± {q['reference_uncertainty']:.4f} (Richardson on n = "
             + ", ".join(map(str, ref_ns)) + f": {ex}; p = 1.00 means no order could be fitted and p = 1 on "
             f"the two finest grids was assumed; flat: the two finest differ by < 0.1 %). The used extrapolations "
             f"differ by {200 * q['reference_uncertainty'] / q['reference']:.1f} % of the reference: errors below "
             "that are not resolved by this reference.", ""]
    head = "| n | " + " | ".join(f"{s}: value | err | wall (s)" for s in series) + " |"
    lines += [head, "|" + "---|" * (1 + 3 * len(series))]
    for n in sorted({r["n"] for r in q["runs"] + q["reference_runs"]}):
        cells = [str(n) + (" (ref)" if n in ref_ns else "")]
        for s in series:
            r = next((x for x in q["runs"] + q["reference_runs"] if x["n"] == n and x["series"] == s), None)
            cells += (["-"] * 3 if r is None else
                      [f"{r['value']:.4f}", f"{100 * r['rel_error']:+.2f} %", f"{r['wall_s']:.2f}"])
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Cost of an answer within a target error (coarsest n from which every finer grid, reference "
                  "grids included, stays within it; wall time of that one solve):", "",
              "| target | " + " | ".join(series) + " |", "|" + "---|" * (1 + len(series))]
    for t in TARGETS:
        cells = []
        for s in series:
            c = q["cost"][s][f"{t:g}"]
            cells.append("not reached" if c is None else f"n = {c['n']}, {c['wall_s']:.2f} s")
        lines.append(f"| {100 * t:g} % | " + " | ".join(cells) + " |")
    lines.append("")
    return lines


def _verdict(name, q):
    """One sentence per quantity derived from the cost table."""
    q = analyse(q)
    best = {}
    for s, per in q["cost"].items():
        for t, c in per.items():
            if c is not None:
                best.setdefault(t, []).append((c["wall_s"], s, c["n"]))
    parts = []
    for t in sorted(best, key=float, reverse=True):
        w, s, n = min(best[t])
        plain = q["cost"]["plain"][t]
        ptxt = "plain never stays within it" if plain is None else (
            f"plain needs n = {plain['n']} ({plain['wall_s']:.2f} s, {plain['wall_s'] / w:.1f}x)")
        parts.append(f"{100 * float(t):g} %: cheapest {s} at n = {n} ({w:.2f} s); {ptxt}")
    return f"{name}: " + "; ".join(parts) + "."


def report_lines(data):
    out = ["## Partial-volume voxelisation: accuracy per unit of wall time", "",
           "Generated by `bench/partial_volume.py` (results `bench/results/ensemble_partial_volume.json`). "
           "Rule (`RVE.with_partial_volume(bins, rule)`, module `fftmre/microstructure/partial_volume.py`): "
           "the sub-voxel particle fraction f of every voxel (4^3 sub-samples) is binned into "
           f"{BINS} equal-width bins of (0, 1); each bin is an extra incompressible neo-Hookean phase whose "
           "mu is the Voigt ((1-f) mu_m + f mu_p), Reuss (harmonic) or geometric (mu_m^(1-f) mu_p^f) mean at "
           "the mean f of its voxels; the same rule mixes the relative permeability 1 + chi. f = 0 and f = 1 "
           "stay matrix and particle. The solver is unchanged (one phase per voxel).", "",
           "Set-up: simple-cubic lattice, continuum c = 0.2, `fourier` discretization, one thread, FFTW "
           "estimate plans; mechanics: incompressible neo-Hookean matrix mu = 1, particles capped at "
           "mu_p = 1e2 mu unless a heading says otherwise (so a 32^3 solve takes seconds), one increment of 1 % uniaxial compression "
           "along a cube axis with stress-free lateral faces, mu_eff = P33 / (lambda - lambda^-2), "
           "tol 1e-6; magnetics: linear, particle chi = 30, H = 1e3 A/m along 3, tol 1e-8. err = value / "
           "reference - 1.", ""]
    for mode in sorted(data, key=lambda m: (not m.startswith("quick"), m)):
        d = data[mode]
        extra = "" if d.get("contrast", CONTRAST) == CONTRAST else f" (mechanics at contrast {d['contrast']:.0e})"
        out += [f"### {mode} mode{extra}", "", f"Command: `{d['command']}`. Machine: {d['machine']}; run {d['date']}; "
                f"load average {d['load_avg'][0]:.1f} at start, {d['load_avg'][1]:.1f} at end; "
                f"{d['wall_time_s'] / 60:.1f} min in all.", ""]
        for name in ("mechanics", "magnetics"):
            if name in d:
                out += _quantity_lines(name, d[name], d.get("contrast", CONTRAST))
        out += ["Verdict (derived from the cost tables):", ""]
        out += [f"- {_verdict(name, d[name])}" for name in ("mechanics", "magnetics") if name in d]
        out += [f"- Caveats: one geometry (SC, c = 0.2), one contrast per quantity (mu_p / mu_m = "
                f"{d.get('contrast', CONTRAST):.0e}, mu_r = 31) and 4 bins; the ranking of the rules can change with "
                "the contrast (the 1e2 and 1e3 sections rank them alike; at the paper's "
                "8e7 a Reuss interface voxel is almost as soft as the matrix/(1-f), which shrinks the particle; "
                "not measured here). Wall times below ~0.1 s are dominated by set-up and timer noise, and the "
                "machine was shared (load average above): solves of equal size and similar iteration counts differ by up to 2x in wall time "
                "(see the reference rows)."]
        for name in ("mechanics", "magnetics"):
            if name not in d:
                continue
            rs = [r for r in d[name]["runs"] + d[name]["reference_runs"] if r["n"] >= 16]
            pl = {r["n"]: r for r in rs if r["series"] == "plain"}
            pv = [r for r in rs if r["series"] != "plain" and r["n"] in pl]
            kr = [r["krylov"] / pl[r["n"]]["krylov"] for r in pv]
            vx = [r["voxelise_s"] / r["solve_s"] for r in pv]
            out.append(f"- {name}, n >= 16: the partial-volume map costs {min(kr):.2f}-{max(kr):.2f}x the "
                       f"{_LABEL[name][1]} iterations of the plain one, and the fraction sampling (4^3 sub-samples per "
                       f"cut voxel) at most {100 * max(vx):.1f} % of the solve time (included in the wall times).")
        for name in ("mechanics", "magnetics"):
            if name not in d:
                continue
            plain = [r for r in d[name]["runs"] if r["series"] == "plain"]
            pv = [r for r in d[name]["runs"] if r["series"] == "pv-geometric"]
            if plain and pv and name == "mechanics":
                e_pl = max(abs(r["volume_fraction"] / VOLUME_FRACTION - 1) for r in plain)
                e_pv = max(abs(r["volume_fraction"] / VOLUME_FRACTION - 1) for r in pv)
                out.append(f"- volume fraction over n = {plain[0]['n']}..{plain[-1]['n']}: plain voxel count "
                           f"off by up to {100 * e_pl:.1f} %, fraction-weighted partial volume by up to "
                           f"{100 * e_pv:.2f} %.")
        out.append("")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--parts", default="mechanics,magnetics")
    ap.add_argument("--contrast", type=float, default=CONTRAST, help="mechanics particle/matrix mu (default 1e2)")
    ap.add_argument("--mech-ref", default=None, help="comma list of mechanics reference grids (default per mode)")
    args = ap.parse_args(argv)
    os.environ.setdefault("FFTMRE_FFT_PLANNER", "estimate")
    from bench.core import _machine

    mode = "quick" if args.quick else "full"
    cfg = dict(MODES[mode])
    if args.mech_ref:
        cfg["mech_ref"] = [int(v) for v in args.mech_ref.split(",")]
    key = mode if args.contrast == CONTRAST else f"{mode}_contrast{args.contrast:g}"

    def log(msg):
        print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)

    data = {}
    if os.path.exists(RESULTS):
        with open(RESULTS) as fh:
            data = json.load(fh)
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    entry = dict(command="python bench/partial_volume.py" + (" --quick" if args.quick else "")
                 + ("" if args.parts == ap.get_default("parts") else f" --parts {args.parts}")
                 + ("" if args.contrast == CONTRAST else f" --contrast {args.contrast:g}")
                 + ("" if not args.mech_ref else f" --mech-ref {args.mech_ref}"),
                 machine=_machine(), date=time.strftime("%Y-%m-%d %H:%M"), config=cfg, bins=BINS,
                 subvoxel=SUBVOXEL, contrast=args.contrast, chi=CHI)
    for part in [p.strip() for p in args.parts.split(",") if p.strip()]:
        if part == "mechanics":
            entry["mechanics"] = run_quantity("mechanics", cfg["mech"], cfg["mech_ref"], cfg["tol"], log,
                                              contrast=args.contrast)
        elif part == "magnetics":
            entry["magnetics"] = run_quantity("magnetics", cfg["mag"], cfg["mag_ref"], cfg["mag_tol"], log)
        else:
            ap.error(f"unknown part {part!r}")
    entry["wall_time_s"] = time.perf_counter() - t0
    entry["load_avg"] = [load0, os.getloadavg()[0]]
    data[key] = {**data.get(key, {}), **entry}
    os.makedirs(os.path.dirname(RESULTS), exist_ok=True)
    with open(RESULTS, "w") as fh:
        json.dump(data, fh, indent=1)
    from bench import ensemble_study

    ensemble_study.main(["--report-only"])
    log(f"done in {entry['wall_time_s']:.0f} s; wrote {RESULTS} and bench/ENSEMBLE.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
