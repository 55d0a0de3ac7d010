"""Collect bench/results/*.json into bench/REPORT.md with plots in bench/figures/ (issue #8 items 1, 6).

    python -m bench.report            # quick-mode results (falls back to whatever mode exists)
    python -m bench.report --mode full

Reads accuracy.json, goose.json, timing.json (this suite) and core.json, magnetic.json when present.
Nothing is re-run: the report states the command behind every table.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS_DIR = os.path.join(HERE, "results")
FIGURES = os.path.join(HERE, "figures")
REPORT = os.path.join(HERE, "REPORT.md")
TARGET_RATIO, TARGET_BYTES, TARGET_PERM = 1.5, 1536.0, 0.01
COLORS = {"fe": "tab:blue", "fourier": "tab:orange"}


def _load(name):
    p = os.path.join(RESULTS_DIR, name)
    if os.path.exists(p):
        with open(p) as fh:
            return json.load(fh)
    return {}


def _mode(data, mode):
    if mode in data:
        return data[mode]
    for m in ("quick", "full"):
        if m in data:
            return data[m]
    return {}


def _f(x, fmt=".3g", none="-"):
    if x is None:
        return none
    try:
        if isinstance(x, float) and not math.isfinite(x):
            return str(x)
        return format(x, fmt)
    except (TypeError, ValueError):
        return str(x)


def _table(header, rows):
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return out


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, name):
    os.makedirs(FIGURES, exist_ok=True)
    path = os.path.join(FIGURES, name)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt
    plt.close(fig)
    return f"figures/{name}"


# ----------------------------------------------------------------------------------------------
# resolution studies
# ----------------------------------------------------------------------------------------------

STUDIES = [("permeability", "SC permeability mu_eff (20 %, mu_p = 31)", "mu_eff_c02", "mu_eff"),
           ("modulus", "SC effective modulus E/(3 mu_m) (contrast 1e2)", "value_c02", "value"),
           ("magnetostriction", "magnetostriction stretch F33 - 1 at 15 mT (contrast 1e2)", "value_c02", "value")]


def _rows_ok(series, key):
    return [r for r in series["rows"] if r.get(key) is not None and r.get("err_rel") is not None
            and not r.get("sensitivity_case")]


def _solve_time(r):
    return r.get("solve_time") if r.get("solve_time") is not None else r.get("wall")


def _needed_n(series, tol=0.01):
    """Smallest measured n with |err| <= tol, else the n predicted by the fit C n^-p (marked)."""
    rows = sorted(_rows_ok(series, "err_rel"), key=lambda r: r["n"])
    for r in rows:
        if abs(r["err_rel"]) <= tol and all(abs(q["err_rel"]) <= tol for q in rows if q["n"] >= r["n"]):
            return r["n"], "measured", r
    ex = series.get("extrapolation")
    if not ex or not rows:
        return None, "no data", None
    p = ex["fitted_order"] if 0.5 <= ex["fitted_order"] <= 2.5 else 1.0
    # |err(n)| ~ |err(n_max)| (n_max / n)^p
    last = rows[-1]
    n_need = last["n"] * (abs(last["err_rel"]) / tol) ** (1.0 / p)
    return int(math.ceil(n_need)), f"predicted (order {p:.2f} from n = {last['n']})", None


def _time_at(series, n):
    """Solve time at n: measured, else extrapolated with t ~ N^a fitted on the series (a from n >= 24)."""
    import numpy as np
    rows = sorted([r for r in series["rows"] if not r.get("sensitivity_case") and _solve_time(r)], key=lambda r: r["n"])
    for r in rows:
        if r["n"] == n:
            return _solve_time(r), "measured"
    big = [r for r in rows if r["n"] >= 16]
    if len(big) < 2:
        big = rows[-3:]
    if len(big) < 2:
        return None, ""
    x = np.log([r["n"] ** 3 for r in big])
    y = np.log([_solve_time(r) for r in big])
    a, b = np.polyfit(x, y, 1)
    a = max(a, 1.0)
    t = _solve_time(big[-1]) * (n ** 3 / big[-1]["n"] ** 3) ** a
    return float(t), f"extrapolated, t ~ N^{a:.2f}"


def report_resolution(acc, L, figs):
    plt = _plt()
    fig_all, axes_all = plt.subplots(1, 3, figsize=(14, 4.2))
    fig_n, axes_n = plt.subplots(1, 3, figsize=(14, 4.2))
    recs = []
    for k, (part, title, key, raw_key) in enumerate(STUDIES):
        sec = acc.get(part)
        ax, axn = axes_all[k], axes_n[k]
        ax.set_title(title, fontsize=9)
        axn.set_title(title, fontsize=9)
        if not sec:
            continue
        L += [f"### {title}", "", f"Command: `{sec.get('command')}`. {sec.get('problem', '')}.", ""]
        rows_tab = []
        for s in sec["series"]:
            d = s["disc"]
            ok = _rows_ok(s, "err_rel")
            if ok:
                ax.loglog([_solve_time(r) for r in ok], [abs(r["err_rel"]) for r in ok], "o-", color=COLORS.get(d),
                          label=d)
                for r in ok:
                    ax.annotate(str(r["n"]), (_solve_time(r), abs(r["err_rel"])), fontsize=7)
                axn.loglog([r["n"] for r in ok], [abs(r["err_rel"]) for r in ok], "o-", color=COLORS.get(d), label=d)
            for r in s["rows"]:
                if r.get("sensitivity_case"):
                    continue
                rows_tab.append([d, f"{r['n']}^3", _f(r.get("c_vox"), ".4f"), _f(r.get(raw_key), ".6g"),
                                 _f(r.get(key), ".6g"), _f(r.get("err_rel"), "+.2e"),
                                 _f(r.get("cg", r.get("krylov")), "d") if r.get("cg", r.get("krylov")) is not None else "-",
                                 _f(r.get("setup_time"), ".2f"), _f(_solve_time(r), ".2f"), _f(r.get("threads"), "")])
        L += _table(["disc.", "grid", "c_vox", "raw value", "value at c = 0.2", "rel. error vs reference",
                     "Krylov", "set-up (s)", "solve (s)", "threads"], rows_tab)
        L.append("")
        for s in sec["series"]:
            ex = s.get("extrapolation")
            if not ex:
                L.append(f"- {s['disc']}: too few converged grids for a reference ({s.get('status')}).")
                continue
            extra = ""
            if part == "permeability":
                extra = (f"; Rayleigh at c = 0.2: {sec['rayleigh_02']:.5f}, reference - Rayleigh = "
                         f"{100 * s['ref_vs_rayleigh']:+.2f} %")
            if s.get("sensitivity_dvalue_dc") is not None:
                extra += f"; c-correction slope d(value)/dc = {s['sensitivity_dvalue_dc']:.4g} (measured at " \
                         f"n = {s['sensitivity_case']['n']}, c = {s['sensitivity_case']['c_vox']:.4f})"
            loc = ", ".join(_f(o, ".2f") for o in s.get("local_orders", []))
            own = s.get("extrapolation_own") or {}
            L.append(f"- {s['disc']}: reference {s['reference']:.6g} ({ex['reference_kind']}; joint order-1 fit "
                     f"{ex['ref_order1']:.6g}; this scheme alone: {_f(own.get('reference'), '.6g')}){extra}. "
                     f"Observed order (least-squares slope of log|error| vs log n): "
                     f"**{_f(s.get('observed_order'), '.2f')}**; local orders {loc}.")
            if any(o is not None and o < 0 for o in s.get("local_orders", [])):
                L.append(f"  - **{s['disc']}: the error is not monotone in n on these grids** (a negative local order): "
                         "the grids are not in the asymptotic range (the voxelised geometry, not only its volume "
                         "fraction, changes from grid to grid), so the reference and the orders above are rough.")
            rough = any(o is not None and o < 0 for o in s.get("local_orders", []))
            for tol in (0.01, 0.05):
                n_need, how, _ = _needed_n(s, tol)
                if rough:
                    how += "; rough: error not monotone in n"
                if n_need is not None:
                    t, thow = _time_at(s, n_need)
                    recs.append((title, s["disc"], n_need, how, t, thow, tol))
        L.append("")
        if part == "permeability":
            ax.axhline(TARGET_PERM, color="gray", ls=":", lw=1)
            axn.axhline(TARGET_PERM, color="gray", ls=":", lw=1)
        for a in (ax, axn):
            a.grid(True, which="both", alpha=0.3)
            a.legend(fontsize=8)
            a.set_ylabel("|relative error|")
        ax.set_xlabel("solve time (s)")
        axn.set_xlabel("n (voxels per edge)")
        nn = [r["n"] for s in sec["series"] for r in _rows_ok(s, "err_rel")]
        if nn:
            import numpy as np
            x = np.array([min(nn), max(nn)], float)
            e0 = max(abs(r["err_rel"]) for s in sec["series"] for r in _rows_ok(s, "err_rel"))
            axn.loglog(x, e0 * (x / x[0]) ** -1.0, "k--", lw=0.8, label="order 1")
            axn.legend(fontsize=8)
    figs["error_vs_time"] = _save(fig_all, "error_vs_time.png")
    figs["error_vs_n"] = _save(fig_n, "error_vs_n.png")
    return recs


# ----------------------------------------------------------------------------------------------
# tolerance, time step, cap
# ----------------------------------------------------------------------------------------------

def report_tolerance(acc, L, figs):
    sec = acc.get("tolerance")
    if not sec:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    L += ["### Newton and Krylov tolerances", "", f"Command: `{sec['command']}`. {sec['problem']}.", ""]
    rows = []
    best = {}
    for s in sec["series"]:
        ok = [r for r in s["rows"] if r["kind"] != "reference" and r.get("err_rel") is not None]
        ax = axes[0] if s["kind"] == "newton" else axes[1]
        if ok:
            ax.loglog([r["solve_time"] for r in ok], [max(r["err_rel"], 1e-16) for r in ok], "o-",
                      color=COLORS.get(s["disc"]), label=s["disc"])
            for r in ok:
                ax.annotate(f"{r['value']:.0e}", (r["solve_time"], max(r["err_rel"], 1e-16)), fontsize=7)
        for r in s["rows"]:
            rows.append([s["kind"], s["disc"], _f(r["value"], ".0e"), "yes" if r["converged"] else "**no**",
                         r.get("newton"), r.get("krylov"), _f(r.get("solve_time"), ".2f"), _f(r.get("err_rel"), ".1e")])
        if s["kind"] == "newton":
            good = [r for r in ok if r["err_rel"] <= 1e-3]
            if good:
                best[s["disc"]] = max(good, key=lambda r: r["value"])
    axes[0].set_title("Newton tolerance tol (label), P33 error", fontsize=9)
    axes[1].set_title("Krylov forcing cap krylov_tol_max (label), tol = 1e-8", fontsize=9)
    for a in axes:
        a.set_xlabel("solve time (s)")
        a.set_ylabel("|P33 - P33_ref| / |P33_ref|")
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=8)
    figs["tolerance"] = _save(fig, "tolerance.png")
    L += _table(["sweep", "disc.", "value", "converged", "Newton", "Krylov", "solve (s)", "P33 rel. error"], rows)
    L.append("")
    if best:
        L.append("Loosest Newton tolerance with a P33 error <= 1e-3 (a tenth of the 1 % budget): " +
                 "; ".join(f"{d}: tol = {r['value']:.0e} ({r['err_rel']:.1e})" for d, r in best.items()) + ".")
        L.append("")
    return best


def report_timestep(acc, L, figs):
    sec = acc.get("timestep")
    if not sec:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    L += ["### Time step (ramp and hold, viscous matrix)", "", f"Command: `{sec['command']}`. {sec['problem']}.", ""]
    rows = []
    dt_rec = {}
    for s in sec["series"]:
        ok = [r for r in s["rows"] if r.get("err_rel") is not None]
        fit = ok[:-1]  # the finest run is part of the reference
        if fit:
            ax.loglog([r["dt_hold"] for r in fit], [r["err_rel"] for r in fit], "o-", label=s["method"])
            # 1 % error: err = C dt (first order)
            C = fit[-1]["err_rel"] / fit[-1]["dt_hold"]
            dt_rec[s["method"]] = (0.01 / C, s.get("observed_order"))
        for r in s["rows"]:
            rows.append([s["method"], r["factor"], _f(r["dt_ramp"], ".4g"), _f(r["dt_hold"], ".4g"),
                         "yes" if r["converged"] else "**no**", r.get("newton"), r.get("krylov"),
                         _f(r.get("solve_time"), ".2f"), _f(r.get("time_per_increment"), ".3f"),
                         _f(r.get("err_rel"), ".2e") if r is not s["rows"][-1] else "(reference)"])
        L.append(f"- {s['method']}: observed order in dt **{_f(s.get('observed_order'), '.2f')}** (local "
                 f"{', '.join(_f(o, '.2f') for o in s.get('local_orders', []))}).")
    L.append("")
    if ok:
        import numpy as np
        x = np.array([min(r["dt_hold"] for s in sec["series"] for r in s["rows"]),
                      max(r["dt_hold"] for s in sec["series"] for r in s["rows"])])
        e0 = max(r["err_rel"] for s in sec["series"] for r in s["rows"] if r.get("err_rel") is not None)
        ax.loglog(x, e0 * x / x[-1], "k--", lw=0.8, label="order 1")
    ax.set_xlabel("dt of the hold (s) (ramp dt = dt/...; same increments ratio)")
    ax.set_ylabel("max_t |P33 - P33_ref| / max |P33_ref|")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    figs["timestep"] = _save(fig, "timestep.png")
    L += _table(["update", "x increments", "dt ramp (s)", "dt hold (s)", "converged", "Newton", "Krylov",
                 "solve (s)", "s / increment", "P33 error"], rows)
    L.append("")
    return dt_rec


def report_cap(acc, L, figs, key="cap", title="Particle stiffness cap"):
    sec = acc.get(key)
    if not sec:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    L += [f"### {title}", "", f"Command: `{sec['command']}`. {sec['problem']}.", ""]
    rows = []
    rec = {}
    for s in sec["series"]:
        lab = f"{s['disc']}/{s['incompressibility']}"
        ok = [r for r in s["rows"] if r.get("err_rel") is not None and r["contrast"] != s.get("reference_contrast")]
        if ok:
            axes[0].loglog([r["contrast"] for r in ok], [max(abs(r["err_rel"]), 1e-12) for r in ok], "o-", label=lab)
        conv = [r for r in s["rows"] if r["converged"]]
        if conv:
            axes[1].loglog([r["contrast"] for r in conv], [r["solve_time"] for r in conv], "o-", label=lab)
        for r in s["rows"]:
            rows.append([lab, f"{r['contrast']:.0e}", "yes" if r["converged"] else "**no**", r.get("newton"),
                         r.get("krylov"), _f(r.get("solve_time"), ".1f"), _f(r.get("P33"), ".6g"),
                         _f(r.get("err_rel"), "+.2e"), _f(r.get("max_J_error"), ".1e")])
        for c in s.get("not_run", []):
            rows.append([lab, f"{c:.0e}", "not run (series stopped or capped)", "", "", "", "", "", ""])
        good = [r for r in ok if abs(r["err_rel"]) <= 0.01]
        if good:
            rec[lab] = min(good, key=lambda r: r["contrast"])
        if s.get("status") != "ok":
            L.append(f"- {lab}: {s['status']}")
    axes[0].axhline(0.01, color="gray", ls=":", lw=1)
    axes[0].set_ylabel("|P33(cap) / P33(8e7) - 1|")
    axes[1].set_ylabel("solve time (s)")
    for a in axes:
        a.set_xlabel("particle / matrix modulus")
        a.grid(True, which="both", alpha=0.3)
        a.legend(fontsize=8)
    figs[key] = _save(fig, f"{key}.png")
    L += _table(["series", "contrast", "converged", "Newton", "Krylov", "solve (s)", "P33 (Pa)", "error vs 8e7",
                 "max abs(J-1)"], rows)
    L.append("")
    L += _log_growth(sec)
    return rec


def _log_growth(sec):
    """Krylov iterations versus log10(contrast): the added iterations per decade, and the smallest
    a + b log10(c) (b: the largest per-decade growth from 1e3 up) that bounds every converged count."""
    import math
    L = []
    for s in sec["series"]:
        conv = sorted((r for r in s["rows"] if r["converged"] and r.get("krylov")), key=lambda r: r["contrast"])
        if len(conv) < 3:
            continue
        lc = [math.log10(r["contrast"]) for r in conv]
        k = [r["krylov"] for r in conv]
        per = [(k[i + 1] - k[i]) / (lc[i + 1] - lc[i]) for i in range(len(k) - 1)]
        hi = [p for p, x in zip(per, lc) if x >= 3.0 - 1e-9]
        if not hi:
            continue
        b = max(hi)
        a = max(ki - b * x for ki, x in zip(k, lc))
        L.append(f"- {s['disc']}/{s['incompressibility']}: Krylov iterations added per decade of contrast "
                 + ", ".join(f"{p:+.0f}" for p in per)
                 + f"; every converged count is within {a:.0f} + {b:.0f} log10(contrast) (logarithmic growth"
                 + (")" if conv[-1]["contrast"] >= 8e7 else "; the series did not reach 8e7)"))
    return L + ([""] if L else [])


# ----------------------------------------------------------------------------------------------
# goose
# ----------------------------------------------------------------------------------------------

def report_goose(g, L):
    if not g:
        return None
    L += ["## Shared comparison problem (de Geus et al.: GooseFFT / muSpectre)", "",
          "32^3 grid, 9^3-voxel cubic inclusion at a corner, Saint-Venant-Kirchhoff phases (matrix K = 0.833, "
          "mu = 0.386; inclusion 10x both), Fbar = I + F12 e1 (x) e2 with every component prescribed, one increment, "
          "Newton tol 1e-5. Published <P>_12 = 1.12770 (32^3, even-grid variant). `fourier` collocation is the "
          "discretization of GooseFFT; `fe` (voxel trilinear elements) is a different discretization, so its "
          "<P>_12 differs by discretization error, not by solver error.", ""]
    ref = g.get("reference")
    if ref:
        L += [f"Command: `{ref['command']}` (a vectorised numpy transcription of GooseFFT's even-grid Newton-CG, "
              "run here).", ""]
        rows = [[_f(r["F12"], ".2f"), r.get("nyquist", "vector"), _f(r["P12"], ".8f"),
                 _f(r["P12"] - ref["published_P12"], "+.1e") if r["F12"] == 1.0 and r.get("nyquist", "vector") == "vector"
                 else "-", r["newton"], r["cg_matvecs"], _f(r["wall"], ".1f"), _f(r["detF_min"], ".3f"),
                 r["inverted_points"]] for r in ref["rows"]]
        L += _table(["F12", "Nyquist treatment", "<P>_12", "vs published", "Newton", "CG mat-vecs", "wall (s)",
                     "min det F", "points with det F <= 0"], rows)
        L += ["", "Nyquist `vector`: GooseFFT's even-grid projection (a frequency with any Nyquist component is "
              "dropped); `axis`: only the Nyquist component of the wave vector is zeroed, which is what fftmre's "
              "`fourier` symbols do. The published value is reproduced by the first; the second is the exact "
              "discrete problem fftmre's `fourier` solves.", ""]
    ff = g.get("fftmre")
    refP = {r["F12"]: r["P12"] for r in (ref or {}).get("rows", []) if r.get("nyquist", "vector") == "vector"}
    refA = {r["F12"]: r["P12"] for r in (ref or {}).get("rows", []) if r.get("nyquist") == "axis"}
    if ff:
        L += [f"Command: `{ff['command']}`.", ""]
        rows = []
        for r in ff["rows"]:
            rp = refP.get(r["F12_target"])
            ra = refA.get(r["F12_target"])
            rows.append([r["disc"], r["threads_requested"], _f(r["F12_target"], ".2f"), r["increments"],
                         "yes" if r["converged"] else "**no**", _f(r.get("P12"), ".8f"),
                         _f((r["P12"] - rp) / rp, "+.1e") if r.get("P12") is not None and rp else "-",
                         _f((r["P12"] - ra) / ra, "+.1e") if r.get("P12") is not None and ra else "-",
                         r["newton"], r["krylov"], _f(r.get("setup_time"), ".2f"), _f(r.get("plan_time"), ".3f"),
                         _f(r.get("solve_time"), ".1f"), _f(r.get("J_min"), ".3f"),
                         (r.get("error") or "")[:140].replace("|", "/")])
        notes = ["A failed one-increment run records no Newton/Krylov counts (the increment was not accepted). "
                 "fftmre's line search rejects inverted points (det F <= 0) only where some phase's energy is "
                 "undefined there (neo-Hookean, viscous, magnetic); Saint-Venant-Kirchhoff is defined for any F, "
                 "and the GooseFFT solution at F12 = 1 has such points (min J in the table). `fourier` solves "
                 "the discrete problem of the GooseFFT scheme with fftmre's axis Nyquist treatment: compare it "
                 "with the axis column."]
        L += _table(["disc.", "threads", "F12", "increments", "converged", "<P>_12", "vs GooseFFT (vector)",
                     "vs GooseFFT scheme, axis Nyquist", "Newton",
                     "Krylov", "set-up (s)", "FFT plans (s)", "solve (s)", "min J", "failure"], rows)
        L += [""] + notes + [""]
    pe = g.get("peers")
    if pe:
        L += ["### Peers side by side (one run)", "",
              f"Command: `{pe['command']}` (muSpectre from `pip install muspectre` in the interpreter "
              "$FFTMRE_MUSPECTRE_PYTHON names). F12 = 1 in one increment, every code on one thread, one after "
              "the other in the same run; the inclusion is scaled with the grid (9 n / 32 voxels). Time = set-up + "
              "solve (wall, and CPU of the solving process). GooseFFT: the numpy transcription of its even-grid "
              "Newton-CG above (CG tol 1e-8). muSpectre: Newton-CG (CG tol 1e-8, Newton tol 1e-5 on |dF|/|Delta F| "
              "or the stress divergence) with the `averaged_upwind` gradient stencil, because its Fourier "
              "derivative accepts odd grids only; MaterialLinearElastic1 under finite strain is Saint-Venant-"
              "Kirchhoff. So muSpectre's <P>_12 carries its stencil's discretization error, as fftmre's `fe` does.",
              ""]
        rows = []
        for n in sorted({r["n"] for r in pe["rows"]}):
            sub = [r for r in pe["rows"] if r["n"] == n]
            ref = next((r for r in sub if r["code"].startswith("GooseFFT")), None)
            mus = next((r for r in sub if r["code"].startswith("muSpectre")), None)
            for r in sub:
                rows.append([f"{n}^3", r["code"], r["disc"], _f(r.get("P12"), ".6f"), r.get("newton"),
                             r.get("cg_matvecs"), _f(r["wall"], ".1f"), _f(r.get("cpu"), ".1f"),
                             _f(r["wall"] / ref["wall"], ".3f") if ref else "-",
                             _f(r["wall"] / mus["wall"], ".3f") if mus else "-"])
        L += _table(["grid", "code", "discretization", "<P>_12", "Newton", "CG / Krylov mat-vecs", "wall (s)",
                     "CPU (s)", "wall / GooseFFT", "wall / muSpectre"], rows)
        L += [""] + [f"Note: {x}" for x in pe.get("notes", [])] + ([""] if pe.get("notes") else [])
    return True


# ----------------------------------------------------------------------------------------------
# timing
# ----------------------------------------------------------------------------------------------

CATS = ["fft", "grad_div", "constitutive", "return_map", "magnetic_kernels", "precond_kernels",
        "krylov_vector_work", "operator_glue", "newton_glue", "io", "setup_and_loop_rest"]


def report_timing(t, core, L, figs):
    out = {}
    if not t:
        return out
    plt = _plt()
    sp = t.get("split")
    if sp:
        L += ["### Where the time goes (one instrumented increment)", "", f"Command: `{sp['command']}`. "
              f"{sp['problem']}. Exclusive wall time per category (nested calls subtracted), share of the whole "
              "solve call; set-up time (grid, FFT plans, model, first evaluate) shown apart.", ""]
        rows = []
        good = [r for r in sp["rows"] if "split" in r]
        for r in sp["rows"]:
            if "split" not in r:
                rows.append([f"{r['n']}^3", r["disc"], r["physics"], "error: " + r.get("error", "")[:100]] + [""] * (len(CATS) + 3))
                continue
            tot = r["total"]
            rows.append([f"{r['n']}^3", r["disc"], r["physics"], _f(tot, ".2f"), _f(r["setup_time"], ".2f"),
                         r["newton"], r["krylov"]] +
                        [f"{100 * r['split'].get(c, 0.0) / tot:.0f} %" for c in CATS])
        L += _table(["grid", "disc.", "physics", "solve call (s)", "set-up (s)", "Newton", "Krylov"] +
                    ["FFT", "grad/div", "constitutive", "return map", "magnetic", "precond.", "Krylov vectors",
                     "operator glue", "Newton glue", "I/O", "set-up + rest"], rows)
        L.append("")
        if good:
            fig, ax = plt.subplots(figsize=(9, 0.6 * len(good) + 1.5))
            left = [0.0] * len(good)
            labels = [f"{r['n']}^3 {r['disc']} {r['physics']}" for r in good]
            for i, c in enumerate(CATS):
                w = [100 * r["split"].get(c, 0.0) / r["total"] for r in good]
                ax.barh(labels, w, left=left, label=c, color=plt.cm.tab20(i / 20 * 1.8 % 1.0))
                left = [a + b for a, b in zip(left, w)]
            ax.set_xlabel("% of the solve call")
            ax.legend(fontsize=7, ncol=4, loc="lower center", bbox_to_anchor=(0.5, 1.0))
            figs["split"] = _save(fig, "time_split.png")
    ra = t.get("ratio")
    if ra:
        L += ["### Time per Krylov iteration over the FFT floor", "", f"Command: `{ra['command']}` "
              "(bench/core.py's iteration_case: MINRES rtol 0, SC 20 %, contrast 1e3; t_it = steady-state time per "
              "iteration, from the first to the last operator call of one MINRES call, so without the per-call "
              "set-up that a solve of hundreds of iterations amortizes; FFT floor = the same FFT calls alone on "
              "aligned buffers, as many as those iterations made; median of 3 interleaved rounds; CPU: the same "
              "ratio in process CPU time, which other jobs on the shared machine inflate less; largest share: "
              "of one instrumented MINRES call, its set-up included, which counts as vector work).", ""]
        rows = []
        for r in ra["rows"]:
            if "error" in r:
                rows.append([f"{r['n']}^3", r["discretization"], "error", r["error"][:120], "", "", "", ""])
                continue
            s = r["split"]
            tot = r["t_iteration_instrumented"]
            top = max(((k, v) for k, v in s.items() if k not in ("operator_glue", "minres_updates")), key=lambda kv: kv[1])
            met = "-" if r["n"] < 64 else ("yes" if r["ratio"] <= TARGET_RATIO else "**no**")
            rows.append([f"{r['n']}^3", r["discretization"], f"{r['fft_threads']}/{r['numba_threads']}",
                         _f(r.get("loadavg", [None])[0], ".1f"),
                         _f(1e3 * r["t_iteration"], ".1f"), _f(1e3 * r["t_fft_floor"], ".1f"), _f(r["ratio"], ".2f"),
                         _f(r.get("ratio_cpu"), ".2f"), met,
                         f"{top[0]} {100 * top[1] / tot:.0f} %", _f(r["plan_time"], ".2f")])
            if r["n"] >= 64:
                out.setdefault("ratio", []).append(r)
        L += _table(["grid", "disc.", "threads FFT/numba", "load avg", "t_it (ms)", "FFT floor (ms)", "ratio",
                     "ratio (CPU)", "<= 1.5 met", "largest share", "FFT plan (s)"], rows)
        L += ["", "- fe: an iteration needs only the 6 transforms of the preconditioner (3 displacement components "
              "forward and back); its operator is the Q1 element loop (gradient, tangent and divergence at 8 points "
              "per voxel, recomputed from the nodal displacement, no stored per-point state), which is "
              "arithmetic-bound and costs about 10x those 6 transforms. The 1.5x target is a target for the "
              "FFT-bound scheme (fourier: 30 transforms per iteration); fe trades it for contrast-independent "
              "iteration counts (REPORT: cap sweeps; bench/CORE.md).", ""]
    sc = t.get("scaling")
    if sc:
        import numpy as np
        L += ["### Scaling of the time per increment with n and threads", "", f"Command: `{sc['command']}`. "
              f"{sc['problem']}.", ""]
        rows = []
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for disc in ("fe", "fourier"):
            for th in sorted({r.get("threads_requested") for r in sc["rows"] if r.get("disc") == disc and "n" in r},
                             key=lambda x: x or 0):
                rr = sorted([r for r in sc["rows"] if r.get("disc") == disc and r.get("threads_requested") == th
                             and "n" in r and r.get("converged")], key=lambda r: r["n"])
                if not rr:
                    continue
                N = np.array([r["n"] ** 3 for r in rr], float)
                tk = np.array([r["t_krylov"] for r in rr])
                ti = np.array([r["time_per_increment"] for r in rr])
                axes[0].loglog(N, ti, "o-", label=f"{disc} {th} thr")
                axes[1].loglog(N, tk, "o-", label=f"{disc} {th} thr")
                big = N >= 32 ** 3
                a = float(np.polyfit(np.log(N[big]), np.log(tk[big]), 1)[0]) if big.sum() >= 2 else None
                for r in rr:
                    rows.append([disc, th, f"{r['n']}^3", r["newton"], r["krylov"], _f(r["setup_time"], ".2f"),
                                 _f(r["time_per_increment"], ".2f"), _f(1e3 * r["t_krylov"], ".2f"),
                                 _f(r.get("threads"), "")])
                rows.append([disc, th, "fit", "", "", "", "", f"t/Krylov ~ N^{_f(a, '.2f')} (n >= 32)", ""])
                out.setdefault("scaling", {})[(disc, th)] = {r["n"]: r for r in rr}
        N = np.array([16 ** 3, 128 ** 3], float)
        for ax in axes:
            ax.set_xlabel("N = n^3 voxels")
            ax.grid(True, which="both", alpha=0.3)
        axes[1].loglog(N, 2e-7 * N * np.log(N) / np.log(N[0]), "k--", lw=0.8, label="N log N")
        axes[0].set_ylabel("s per increment")
        axes[1].set_ylabel("s per Krylov iteration")
        for ax in axes:
            ax.legend(fontsize=7)
        figs["scaling"] = _save(fig, "scaling.png")
        L += _table(["disc.", "threads", "grid", "Newton", "Krylov", "set-up (s)", "s / increment", "ms / Krylov",
                     "threads used"], rows)
        L.append("")
        # 1 vs 2 threads
        sp2 = []
        for disc in ("fe", "fourier"):
            a = out.get("scaling", {}).get((disc, 1), {})
            b = out.get("scaling", {}).get((disc, 2), {})
            for n in sorted(set(a) & set(b)):
                sp2.append(f"{disc} {n}^3: {a[n]['t_krylov'] / b[n]['t_krylov']:.2f}x")
        if sp2:
            L += ["Speed-up of 2 threads over 1 (time per Krylov iteration, same run): " + "; ".join(sp2) + ".", ""]
    bl = t.get("blas")
    if bl:
        L += ["### numpy's OpenBLAS threads", "", f"Command: `{bl['command']}`. The same increment with "
              "OPENBLAS_NUM_THREADS=1 and with OpenBLAS's default (all cores); fftmre's threads at their defaults.", ""]
        rows = [[r["blas_setting"], r["disc"], f"{r['n']}^3", r["krylov"], _f(r["time_per_increment"], ".2f"),
                 _f(1e3 * r["t_krylov"], ".2f")] for r in bl["rows"]]
        L += _table(["OpenBLAS", "disc.", "grid", "Krylov", "s / increment", "ms / Krylov"], rows)
        ratios = []
        for r in bl["rows"]:
            if r["blas_setting"].startswith("default"):
                o = next((q for q in bl["rows"] if q["disc"] == r["disc"] and q["n"] == r["n"]
                          and q["blas_setting"].startswith("single")), None)
                if o:
                    ratios.append(f"{r['disc']} {r['n']}^3 {r['t_krylov'] / o['t_krylov']:.1f}x")
        L += ["", "Default-threaded OpenBLAS over single-threaded (time per Krylov iteration): " + "; ".join(ratios)
              + ". Every other benchmark of this suite runs single-threaded OpenBLAS.", ""]
    me = t.get("memory")
    if me:
        L += ["### Memory per voxel", "", f"Command: `{me['command']}`. Peak RSS (getrusage) of a bounded solve (one "
              "Newton iteration, 20 Krylov iterations) minus the RSS before it, fresh process per case after a "
              "tiny warm-up solve; tracemalloc counts numpy/pyFFTW arrays.", ""]
        rows = []
        for r in me["rows"]:
            if "error" in r:
                rows.append([f"{r['n']}^3", r["disc"], r["physics"], "error", r["error"][:100], ""])
                continue
            rows.append([f"{r['n']}^3", r["disc"], r["physics"], _f(r["bytes_per_voxel_rss"], ".0f"),
                         _f(r["bytes_per_voxel_tracemalloc"], ".0f"),
                         "yes" if r["physics"] == "coupled" and r["bytes_per_voxel_rss"] <= TARGET_BYTES else
                         ("**no**" if r["physics"] == "coupled" else "-")])
            if r["physics"] == "coupled":
                out.setdefault("memory", []).append(r)
        L += _table(["grid", "disc.", "physics", "bytes/voxel (RSS)", "bytes/voxel (tracemalloc)",
                     "<= 1.5 kB target (fully coupled viscous)"], rows)
        L += ["", "physics: mechanics = incompressible elastic; magnetics = + field (b = 15 mT); viscous = + the "
              "paper's Maxwell branch; coupled = magnetics + viscous (the fully coupled viscous problem).", ""]
    co = t.get("compile")
    if co:
        L += ["### Compile time and set-up", "", f"Command: `{co['command']}`. A 8^3 solve run twice in one process; "
              "`empty`: NUMBA_CACHE_DIR is a fresh directory (true numba compile), `warm`: the normal on-disk cache.",
              ""]
        rows = [[r["disc"], r.get("cache"), _f(r.get("mechanics_first"), ".2f"), _f(r.get("mechanics_second"), ".2f"),
                 _f(r.get("mechanics_compile"), ".2f"), _f(r.get("coupled_first"), ".2f"),
                 _f(r.get("coupled_second"), ".2f"), _f(r.get("coupled_compile"), ".2f"),
                 _f(r.get("mechanics_first_plan"), ".3f")] for r in co["rows"] if "error" not in r]
        L += _table(["disc.", "numba cache", "mechanics 1st (s)", "2nd (s)", "compile (s)", "coupled viscous 1st (s)",
                     "2nd (s)", "compile (s)", "FFT plan 1st (s)"], rows)
        L.append("")
    return out


# ----------------------------------------------------------------------------------------------
# main
# ----------------------------------------------------------------------------------------------

README = os.path.join(os.path.dirname(HERE), "README.md")
_MARK = ("<!-- recommended settings: generated by python -m bench.report -->", "<!-- end of recommended settings -->")


def _readme_settings(rows, mode):
    """Put the short table of recommended settings into the README, between its two markers."""
    if not rows or not os.path.exists(README):
        return
    with open(README) as fh:
        text = fh.read()
    i, j = text.find(_MARK[0]), text.find(_MARK[1])
    if i < 0 or j < i:
        return
    short = [[r[0], r[1], r[2], r[3], r[5].split(" (")[0], r[6]] for r in rows]
    block = [_MARK[0], "", f"Recommended settings (from [bench/REPORT.md](bench/REPORT.md), {mode} mode; the grid is the "
             "smallest whose error against the converged reference stays within the bound on every finer grid):", ""]
    block += _table(["accuracy", "on", "scheme", "use", "tolerance", "it costs (2 cores)"], short)
    text = text[:i] + "\n".join(block) + "\n\n" + text[j:]
    with open(README, "w") as fh:
        fh.write(text)


def suite_section(run, results=None):
    """What the last ``python -m bench`` run of this mode did, part by part (bench/results/suite.json),
    and which parts were rerun since with their own command (their stored elapsed time differs)."""
    if not run or not run.get("parts"):
        return []
    rerun = []
    for p in run["parts"]:
        cur = ((results or {}).get(p["bench"]) or {}).get(p["part"]) or {}
        if p["status"].startswith("run") and cur.get("elapsed") is not None and abs(cur["elapsed"] - p["elapsed"]) > 1.0:
            rerun.append(f"{p['bench']}/{p['part']} ({cur['elapsed']:.0f} s, `{cur.get('command')}`)")
    skipped = [f"{p['bench']}/{p['part']}" for p in run["parts"] if not p["status"].startswith("run")]
    cut = [f"{p['bench']}/{p['part']}" for p in run["parts"] if p["status"].startswith("run,")]
    total = run.get("elapsed")
    L = [f"Last suite run (`python -m bench{' --quick' if run.get('mode') == 'quick' else ''}`): "
         f"started {run.get('started')}, budget {run.get('budget', 0):.0f} s, "
         + (f"took {total:.0f} s ({total / 60:.1f} min); " if total is not None else "did not finish; ")
         + ("every part ran." if not skipped else
            f"skipped for the budget (their tables below are from an earlier run): {', '.join(skipped)}.")
         + (f" Cut short at the budget (some cases killed, listed in their tables): {', '.join(cut)}." if cut else "")
         + " Time per part (s): "
         + ", ".join(f"{p['bench']}/{p['part']} {p['elapsed']:.0f}" for p in run["parts"] if p["status"] == "run")
         + "."
         + (" Rerun since with changed settings (tables below from the rerun; with them the suite takes about the same time): " + "; ".join(rerun) + "."
            if rerun else ""), ""]
    return L


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m bench.report", description=__doc__)
    ap.add_argument("--mode", default="quick", choices=["quick", "full"])
    args = ap.parse_args(argv)
    acc_all, goose_all, tim_all = _load("accuracy.json"), _load("goose.json"), _load("timing.json")
    acc, goose, tim = _mode(acc_all, args.mode), _mode(goose_all, args.mode), _mode(tim_all, args.mode)
    core = _mode(_load("core.json"), args.mode)
    m = (acc_all.get("machine") or tim_all.get("machine") or {}).get(args.mode, {})
    figs = {}
    body = []
    recs = report_resolution(acc, body, figs) if acc else []
    best_tol = report_tolerance(acc, body, figs) if acc else None
    dt_rec = report_timestep(acc, body, figs) if acc else None
    cap_rec = report_cap(acc, body, figs) if acc else None
    if acc:
        report_cap(acc, body, figs, key="cap_large", title="Particle stiffness cap at 20 % compression")
    gbody = []
    report_goose(goose, gbody)
    tbody = []
    tout = report_timing(tim, core, tbody, figs)
    # the memory target is judged on the largest grid measured (fixed costs weigh less per voxel):
    # bench/CORE.md's memory part runs 64^3 and 128^3, this suite's 32^3
    # (the memory part is documented with --quick: its rows are taken from that mode when it has them)
    core_all = _load("core.json")
    mem = (core_all.get("quick") or {}).get("memory") or (core or {}).get("memory") or {}
    cm = [r for r in mem.get("rows", []) if r.get("physics") == "coupled" and "bytes_per_voxel_rss" in r]
    if cm:
        # per discretization its largest grid measured
        nmax = {d: max(r["n"] for r in cm if r["discretization"] == d) for d in {r["discretization"] for r in cm}}
        tout["memory"] = [dict(r, disc=r["discretization"]) for r in cm if r["n"] == nmax[r["discretization"]]]
        tbody += [f"Memory of the fully coupled viscous problem (bench/CORE.md, "
                  f"`{mem.get('command', 'python -m bench core --parts memory')}`): "
                  + "; ".join(f"{r['disc']} {r['bytes_per_voxel_rss']:.0f} B/voxel at {r['n']}^3"
                              for r in tout["memory"])
                  + "; where the bytes are: bench/CORE.md, every array: bench/studies/MEMORY.md.", ""]

    L = ["# fftmre: what accuracy costs in time", "",
         "Generated by `python -m bench.report` from bench/results/{accuracy,goose,timing}.json "
         f"({args.mode} mode). The whole suite and this report: `python -m bench --quick` (about half an hour on "
         "2 cores) or `python -m bench` (full mode, within a one-hour budget); one benchmark: "
         "`python -m bench.accuracy --quick`, `python -m bench.goose --quick`, "
         "`python -m bench.timing --quick` (drop `--quick` for the full mode). The machine is a shared, noisy "
         "2-core box: compare ratios measured within one run, not absolute times. Workers run with "
         "OPENBLAS_NUM_THREADS=1 (see the OpenBLAS section: the default is several times slower here). "
         "Solve times exclude set-up (grid, FFT plans, first evaluate), which is listed apart; numba compile "
         "time is measured separately (last section).", ""]
    if m:
        L += [f"Machine: {m.get('cpu', '?')}, {m.get('cores', '?')} cores; Python {m.get('python')}, numpy "
              f"{m.get('numpy')}, numba {m.get('numba')}; fftmre commit {m.get('commit')}"
              f"{' (fftmre/ has uncommitted changes)' if m.get('fftmre_dirty') else ''}; last run {m.get('date')}.", ""]
    L += suite_section(_load("suite.json").get(args.mode),
                       {"accuracy": acc, "goose": goose, "timing": tim})
    # targets
    L += ["## Targets (reported, not asserted)", ""]
    tr = []
    for r in tout.get("ratio", []):
        tr.append([f"time per Krylov iteration <= 1.5x FFT floor ({r['n']}^3, {r['discretization']}, "
                   f"{r['numba_threads']} thread(s))",
                   f"{r['ratio']:.2f}x", "met" if r["ratio"] <= TARGET_RATIO else "**not met**"])
    for r in tout.get("memory", []):
        tr.append([f"memory <= 1.5 kB/voxel, fully coupled viscous ({r['n']}^3, {r['disc']})",
                   f"{r['bytes_per_voxel_rss']:.0f} B/voxel", "met" if r["bytes_per_voxel_rss"] <= TARGET_BYTES
                   else "**not met**"])
    perm = acc.get("permeability")
    if perm:
        for s in perm["series"]:
            ok = _rows_ok(s, "err_rel")
            within = [r for r in ok if r["n"] <= 64]
            if within:
                r64 = max(within, key=lambda r: r["n"])
                n_need, how, _ = _needed_n(s)
                met = abs(r64["err_rel"]) <= TARGET_PERM
                tr.append([f"1 % error on the SC permeability at 20 % with n <= 64 ({s['disc']})",
                           f"{100 * abs(r64['err_rel']):.2f} % at n = {r64['n']} (vs the joint Richardson reference; "
                           f"{100 * abs(r64['err_rel_chi']):.1f} % of chi_eff); 1 % needs n = {n_need} ({how})",
                           "met" if met else "**not met**"])
    L += _table(["target", "measured", "status"], tr) + [""]
    if perm and perm.get("joint_extrapolation"):
        # the reference is an extrapolation: say how much the verdict depends on it
        jx = perm["joint_extrapolation"]
        alt = []
        free = jx.get("reference_free_order")
        for s in perm["series"]:
            within = [r for r in _rows_ok(s, "err_rel") if r["n"] <= 64]
            if within:
                r64 = max(within, key=lambda r: r["n"])
                v = r64["value_c02"]
                alt.append(f"{s['disc']} {100 * abs(v / perm['rayleigh_02'] - 1):.2f} % against Rayleigh's formula "
                           f"({perm['rayleigh_02']:.5f})"
                           + (f" and {100 * abs(v / free - 1):.2f} % against the free-order fit ({free:.5f})"
                              if free is not None else ""))
        if alt and free is not None:
            L += [f"- The permeability reference {jx['reference']:.5f} is the joint Richardson extrapolation at "
                  f"first order, the order of a voxelised interface (grids {jx['grids'][0]}); it agrees with "
                  f"Rayleigh's SC formula (dipole + octupole; the next term moves it by < 1e-4 at c = 0.2, tests/test_magnetostatics.py) to "
                  f"{100 * abs(jx['reference'] / perm['rayleigh_02'] - 1):.2f} %, and the errors against it fall at "
                  f"the local orders listed above. A fit with free orders ({', '.join(f'{p:.2f}' for p in jx['fitted_orders'])}) "
                  f"gives {free:.5f}, {100 * abs(free / perm['rayleigh_02'] - 1):.2f} % below Rayleigh. At n = 64 "
                  "the error is " + "; ".join(alt) + ".", ""]
    # recommended settings
    L += ["## Recommended settings", "",
          "For 1 % (and 5 %) accuracy on each quantity: the smallest grid whose error (against the joint "
          "Richardson reference of both schemes) stays within the bound on every finer grid measured (measured, or predicted from the fitted order when no measured grid "
          "reaches it), the loosest Newton tolerance that adds <= 0.1 % (tolerance sweep), and the solve time "
          "per increment at that grid (measured, or extrapolated from the series with its fitted N-exponent). "
          "Grids from 32^3 ran on 2 threads (fftmre's default), smaller ones on 1; on this loaded shared machine "
          "2 threads were slower than 1 at every size measured (scaling section), so these costs are upper bounds.",
          ""]
    rows = []
    for title, disc, n_need, how, t, thow, acc_tol in recs:
        tol = best_tol.get(disc) if best_tol else None
        if title.startswith("SC permeability"):
            tol = {"value": 1e-4, "note": "solve_magnetic; <B> error <= 3 tol^2, MAGNETIC.md section 5"}
        reach = n_need <= 128
        rows.append([f"{100 * acc_tol:.0f} %", title, disc, f"n = {n_need}" if reach else f"n > 128 (about {n_need})",
                     how, (f"tol = {tol['value']:.0e}" + (f" ({tol['note']})" if tol.get("note") else "")) if tol
                     else "tol = 1e-8",
                     (f"{t:.3g} s per increment ({thow})" if t is not None and reach else
                      "out of reach on this machine" if not reach else "-")])
    L += _table(["accuracy", "on", "scheme", "use", "grid from", "tolerance", "it costs (2 cores)"], rows)
    _readme_settings(rows, args.mode)
    extra = []
    if dt_rec:
        for meth, (dt, p) in dt_rec.items():
            extra.append(f"- Viscous ramp-and-hold ({meth}): 1 % max error in P33(t) needs dt <= {dt:.3g} s in the hold "
                         f"(first order, observed {_f(p, '.2f')}; relaxation time 0.1 s).")
    if cap_rec:
        for lab, r in cap_rec.items():
            extra.append(f"- Particle stiffness cap ({lab}, 2 % compression): {r['contrast']:.0e} x the matrix modulus is "
                         f"within 1 % of the 8e7 answer ({100 * r['err_rel']:+.2f} %), solve {r['solve_time']:.1f} s.")
    if extra:
        L += [""] + extra
    L += ["", "Key plot (error versus solve time, one point per grid, labels = n):", "",
          f"![error vs time]({figs.get('error_vs_time')})" if figs.get("error_vs_time") else "", ""]
    L += ["## Accuracy versus wall time", "", f"![error vs n]({figs.get('error_vs_n')})" if figs.get("error_vs_n") else "",
          ""] + body
    for k in ("tolerance", "timestep", "cap", "cap_large"):
        if figs.get(k):
            L += [f"![{k}]({figs[k]})", ""]
    L += gbody
    L += ["## Where the time goes, scaling, memory, compile time", ""] + tbody
    for k in ("split", "scaling"):
        if figs.get(k):
            L += [f"![{k}]({figs[k]})", ""]
    with open(REPORT, "w") as fh:
        fh.write("\n".join(L) + "\n")
    print(f"wrote {REPORT} and {len(figs)} figures in {FIGURES}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
