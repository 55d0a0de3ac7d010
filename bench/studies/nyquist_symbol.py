"""The "fourier" scheme's Nyquist symbol: real on the Nyquist lines (fftmre's) against zero (the
common practice).

docs/physics.md section 8.2: on an even axis the spectral derivative has no imaginary symbol at the
Nyquist frequency. With the symbol zero on the Nyquist line (n_d / 2) e_d a gradient field loses
its layer pattern along e_d and a laminate with an odd number of stiff voxels per period is not
exact; with the real symbol (pi / h_d) e_d there it is. This study measures what the choice does to answers that have no closed form, against a
grid-converged reference, on the grids users run (even ones):

- the uniaxial small-strain response (incompressible neo-Hookean phases): P33 at F33 = 0.995, lateral
  stresses free, one increment, of 10 random spheres (c = 0.2, seed 7, minimum gap 0.3 r) at
  contrast 1e2 and 1e4, and of SC 20 % at 1e2;
- the effective relative permeability (linear particles, chi = 30), <B3> / (mu0 H3), of the same
  random spheres.

The SC sphere is centred in its cell, so its plane averages are symmetric about the cell's middle
and have no Nyquist component: the two symbols give it the same answer (a check). A random map's
plane averages do alternate a little, which is where the two differ.

The reference is the "fe" scheme extrapolated to h = 0 from its two finest grids (first order, as
measured for voxelised spheres in bench/studies/SUBVOXEL_GAPS.md); "fe" itself is listed beside the
two Fourier variants. Grids are even (the Nyquist plane exists); an odd grid has none and the two
variants coincide there.

    NUMBA_NUM_THREADS=1 OMP_NUM_THREADS=1 PYTHONPATH=$PWD python -m bench.studies.nyquist_symbol \
        [--grids 16,24,32,48,64] [--reference 64,96] [--resume]
    python -m bench.studies.nyquist_symbol --report-only

Writes bench/results/nyquist_symbol.json and bench/studies/NYQUIST_SYMBOL.md.
"""
import argparse
import json
import time
from pathlib import Path


import fftmre
from fftmre import Material, Step
from fftmre.discretization.fourier import FourierCollocation

HERE = Path(__file__).resolve().parent
RESULTS = HERE.parent / "results" / "nyquist_symbol.json"
REPORT = HERE / "NYQUIST_SYMBOL.md"
VARIANTS = ("fe", "fourier-real", "fourier-zero")


def _scheme(variant):
    """(discretization name, Nyquist symbol of FourierCollocation) of a variant label."""
    if variant == "fe":
        return "fe", "real"
    return "fourier", variant.split("-")[1]


def _rve(problem, n):
    if problem.startswith("sc"):
        return fftmre.lattice("sc", 0.2, n)
    return fftmre.random_spheres(n, 10, 0.2, min_gap=0.3, seed=7)


def _contrast(problem):
    return {"sc_1e2": 1e2, "random_1e2": 1e2, "random_1e4": 1e4}[problem]


def mechanical(problem, n, variant):
    """P33 (Pa, matrix mu = 1 Pa) at F33 = 0.995 with the lateral stresses free."""
    disc, sym = _scheme(variant)
    FourierCollocation.nyquist_symbol = sym
    try:
        mats = [Material(mu=1.0), Material(mu=_contrast(problem))]
        step = Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.995]],
                    P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]], increments=1)
        t = time.process_time()
        res = fftmre.solve(_rve(problem, n), mats, step, discretization=disc, tol=1e-9, threads=1)
        return {"value": float(res.P[-1][2, 2]), "cpu_s": time.process_time() - t,
                "krylov": int(res.krylov_iterations.sum())}
    finally:
        FourierCollocation.nyquist_symbol = "real"


def permeability(n, variant):
    """<B3> / (mu0 H3) of the random spheres with linear particles (chi = 30) at F = I."""
    disc, sym = _scheme(variant)
    FourierCollocation.nyquist_symbol = sym
    try:
        mats = [Material(mu=1.0), Material(mu=1e2, chi=30.0, mu0_ms=2.5)]
        H = 1e3
        t = time.process_time()
        res = fftmre.solve_magnetic(_rve("random", n), mats, H=[0, 0, H], discretization=disc,
                                    linear=True, tol=1e-11, threads=1)
        return {"value": float(res.B[2] / (fftmre.MU0 * H)), "cpu_s": time.process_time() - t,
                "krylov": int(res.cg)}
    finally:
        FourierCollocation.nyquist_symbol = "real"


PROBLEMS = {
    "random_1e2": ("10 random spheres, c = 0.2, contrast 1e2: P33 (Pa) at F33 = 0.995",
                   lambda n, v: mechanical("random_1e2", n, v)),
    "random_1e4": ("10 random spheres, c = 0.2, contrast 1e4: P33 (Pa) at F33 = 0.995",
                   lambda n, v: mechanical("random_1e4", n, v)),
    "permeability": ("10 random spheres, c = 0.2, chi = 30 (linear): relative permeability <B3> / (mu0 H3)",
                     permeability),
    "sc_1e2": ("SC 20 %, contrast 1e2: P33 (Pa) at F33 = 0.995 (no Nyquist component: a check)",
               lambda n, v: mechanical("sc_1e2", n, v)),
}


# the Fourier scheme at contrast 1e4 needs tens of thousands of Krylov iterations: its grids stop
# here, and its fe reference at 64^3 (96^3 did not finish in 30 min beside another job)
MAX_GRID = {"random_1e4": 32}
MAX_REFERENCE = {"random_1e4": 64}


def _grids(name, grids):
    return [n for n in grids if n <= MAX_GRID.get(name, n)]


def run(grids, reference, rows=()):
    """Solve every (problem, grid, variant) not in ``rows`` yet; the file is rewritten after each one,
    so an interrupted run resumes where it stopped."""
    for v in VARIANTS:  # kernels compiled or loaded before anything is timed
        mechanical("sc_1e2", 8, v)
        permeability(8, v)
    rows = list(rows)
    done = {(r["problem"], r["n"], r["variant"]) for r in rows}
    for name, (_, fn) in PROBLEMS.items():
        mine = _grids(name, grids)
        refs = [n for n in reference if n <= MAX_REFERENCE.get(name, n)]
        for n in sorted(set(mine) | set(refs)):
            variants = VARIANTS if n in mine else ("fe",)
            for v in variants:
                if (name, n, v) in done:
                    continue
                r = fn(n, v)
                rows.append(dict(problem=name, n=n, variant=v, **r))
                RESULTS.write_text(json.dumps({"grids": list(grids), "reference": list(reference), "rows": rows},
                                              indent=1))
                print(f"{name:13s} {n:4d} {v:13s} {r['value']:.9g}  {r['cpu_s']:.1f} s  {r['krylov']} Krylov",
                      flush=True)
    return {"grids": list(grids), "reference": list(reference), "rows": rows}


def _reference(rows, problem):
    """(value, n1, n2): first-order extrapolation to h = 0 of fe from its two finest grids."""
    v = {r["n"]: r["value"] for r in rows if r["problem"] == problem and r["variant"] == "fe"}
    n1, n2 = sorted(v)[-2:]
    # v(h) = v0 + a h  ->  v0 = (n2 v2 - n1 v1) / (n2 - n1)
    return (n2 * v[n2] - n1 * v[n1]) / (n2 - n1), n1, n2


def report(data):
    rows, grids = data["rows"], data["grids"]
    out = ["# The Nyquist symbol of the \"fourier\" scheme: real on the Nyquist lines against zero", "",
           "Generated by `python -m bench.studies.nyquist_symbol` (bench/studies/nyquist_symbol.py; its",
           "docstring gives the problems and the command). One thread; CPU seconds (the machine ran another",
           "job on its second core). Relative error against the reference: \"fe\" extrapolated to h = 0 (first",
           "order) from its two finest grids. `fourier-real` is fftmre's scheme, `fourier-zero` the symbol",
           "zero on the Nyquist lines as well (the scheme before; an odd grid has no Nyquist frequency and the",
           "two coincide there).", ""]
    summary = []
    for name, (label, _) in PROBLEMS.items():
        if sum(r["problem"] == name and r["variant"] == "fe" for r in rows) < 2:
            continue
        v0, n1, n2 = _reference(rows, name)
        out += [f"## {label}", "", f"Reference: {v0:.9g} (fe, {n1}^3 and {n2}^3 extrapolated)", "",
                "| n^3 | " + " | ".join(f"{v} (rel. error)" for v in VARIANTS)
                + " | (real - zero) / reference | abs(error): real / zero |",
                "|---:|" + "---|" * (len(VARIANTS) + 2)]
        for n in _grids(name, grids):
            have = {r["variant"]: r for r in rows if r["problem"] == name and r["n"] == n}
            if any(v not in have for v in VARIANTS):
                continue
            cells, err = [], {}
            for v in VARIANTS:
                r = have[v]
                err[v] = (r["value"] - v0) / v0
                cells.append(f"{r['value']:.7g} ({err[v]:+.2e}), {r['cpu_s']:.1f} s, {r['krylov']} it.")
            ratio = abs(err["fourier-real"]) / abs(err["fourier-zero"]) if err["fourier-zero"] else float("nan")
            summary.append((name, n, ratio))
            out.append(f"| {n} | " + " | ".join(cells)
                       + f" | {err['fourier-real'] - err['fourier-zero']:+.2e} | {ratio:.3f} |")
        out.append("")
    worse = [(p, n, r) for p, n, r in summary if r > 1.0 + 1e-6]  # the SC rows are equal to round-off
    out += ["## Summary", "",
            f"Over {len(summary)} (problem, grid) pairs the real symbol's error is "
            f"{min(r for _, _, r in summary):.2f}-{max(r for _, _, r in summary):.2f}x the zero symbol's; "
            + ("it is larger on " + ", ".join(f"{p} {n}^3 ({r:.2f}x)" for p, n, r in worse) + "."
               if worse else "it is nowhere larger."), ""]
    REPORT.write_text("\n".join(out))
    print("\n".join(out))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grids", default="16,24,32,48,64")
    ap.add_argument("--reference", default="64,96", help="two fe grids for the extrapolated reference")
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--resume", action="store_true", help="keep the rows of the results file and solve the rest")
    args = ap.parse_args(argv)
    if args.report_only:
        data = json.loads(RESULTS.read_text())
    else:
        grids = [int(g) for g in args.grids.split(",")]
        reference = [int(g) for g in args.reference.split(",")]
        if len(reference) != 2:
            raise SystemExit("--reference takes two grids")
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        rows = json.loads(RESULTS.read_text())["rows"] if RESULTS.exists() and args.resume else ()
        data = run(grids, reference, rows)
        RESULTS.write_text(json.dumps(data, indent=1))
    report(data)


if __name__ == "__main__":
    main()
