"""The paper's random RVE (20 spheres, c = 0.2, minimum surface gap 0.1 r) on the voxel grid, and
its solves with rigid particles.

    python -m bench.studies.subvoxel_gaps counts --grids 16,32,64 --seeds 1,2,3
    python -m bench.studies.subvoxel_gaps compare --grids 12,16 --contrasts 1e4,1e6
    python -m bench.studies.subvoxel_gaps bench --grid 32 --F33 0.98 --increments 1
    python -m bench.studies.subvoxel_gaps magnetic --grids 16,32,64,96 --b 0.015,0.05

``counts``: at 0.1 r the closest gaps are 0.43 voxel at 32^3 and 0.86 at 64^3, so the voxelised
particles touch. Per draw: the face-connected stiff regions (fewer than 20: particles whose voxels
share a face), the nodes shared by two regions and the sharing pairs (voxels touching along an edge
or at a corner), the matrix voxels whose 8 nodes all lie on particles ("locked": no node of their
own), how many of those touch two different regions, and after joining the regions that share a
node (the rigid bodies' clusters) how many bodies remain and how many locked voxels still lie
between two bodies (their pressures are dropped from the rigid space).

``compare``: a random draw whose gaps are 1-2 voxels (5 spheres, c = 0.2, seeds picked so that
the full system converges), 2 % compression in one increment at a moderate contrast: the stress
of the full system against the rigid particles, and the same particle centres at two grids.

``bench``: the paper's RVE (seed 1) at 8e7, uniaxial compression: Newton, Krylov, CPU s, P33; with
``--partial-volume reuss`` on the partial-volume voxelisation of the same spheres. The spheres are
the same at every grid (random_spheres places them in the continuum), so a ladder of grids is a
resolution study (SUBVOXEL_GAPS.md section 5):

    python -m bench.studies.subvoxel_gaps bench --grid 128 --F33 0.98 --increments 1 --cap 3600
    python -m bench.studies.subvoxel_gaps bench --grid 64 --F33 0.98 --increments 1 --partial-volume reuss

One thread (NUMBA_NUM_THREADS=1, threads=1); results are appended to bench/results/subvoxel_gaps.json.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings

import numpy as np

RESULTS = os.path.join(os.path.dirname(__file__), "..", "results", "subvoxel_gaps.json")
PAPER = dict(particles=20, volume_fraction=0.2, min_gap=0.1)


def draw(n, seed, particles=20, volume_fraction=0.2, min_gap=0.1, centres=None):
    """A random_spheres draw on n^3 (or, given ``centres`` and ``radii`` of another draw, the same
    spheres voxelised on n^3)."""
    import fftmre
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if centres is None:
            return fftmre.random_spheres(n, particles, volume_fraction, min_gap=min_gap, seed=seed)
        from fftmre.microstructure.voxelize import voxelize_spheres
        from fftmre.microstructure.rve import RVE
        c, r = centres
        phase = voxelize_spheres((n, n, n), np.ones(3), c, r)
        return RVE(phase=phase, size=np.ones(3), centres=c, radii=r, info={})


def counts(rve):
    """The contact census of a voxelised RVE (see the module docstring): a dict of ints."""
    from fftmre.discretization.fe import corner_sum
    from fftmre.discretization.fe.clusters import RigidClusters
    phase = np.asarray(rve.phase)
    shape = phase.shape
    mod = np.where(phase > 0, 1e8, 1.0)
    out = {"grid": shape[0], "particles": int(len(rve.radii))}
    for key, merge in (("face", False), ("bodies", True)):
        rc = RigidClusters(mod, np.ones(3), merge_shared=merge)
        label = np.full(phase.size, -1)
        multi = np.zeros(phase.size, bool)
        for k, (flat, _) in enumerate(rc.clusters):
            multi[flat] |= label[flat] >= 0
            label[flat] = k
        lab = label.reshape(shape)
        on = corner_sum(lab >= 0) == 8
        locked = on & (phase == 0)
        same = lab.copy()
        for o in ((a, b, c) for a in (0, 1) for b in (0, 1) for c in (0, 1)):
            same = np.where(np.roll(lab, tuple(-v for v in o), axis=(0, 1, 2)) == same, same, -2)
        between = locked & ((same < 0) | corner_sum(multi.reshape(shape)).astype(bool))
        out[key] = {"clusters": len(rc), "percolating": rc.percolating, "locked": int(locked.sum()),
                    "locked_between": int(between.sum())}
        if merge:  # the pressures RigidBodies drops (RigidBodies.between)
            from fftmre.discretization.fe.rigid_bodies import locking_voxels
            out[key]["dropped_pressures"] = int(locking_voxels(lab >= 0, same >= 0).sum())
        if not merge:
            out["shared_nodes"], out["sharing_pairs"] = rc.shared_nodes, rc.merged_pairs
        else:
            out["merged"] = rc.merged
    from bench.cases import min_surface_gap
    out["min_gap_voxels"] = float(min_surface_gap(rve))
    return out


def _save(rows, kind):
    try:
        with open(RESULTS) as f:
            data = json.load(f)
    except (OSError, ValueError):
        data = {}
    data.setdefault(kind, []).extend(rows)
    with open(RESULTS, "w") as f:
        json.dump(data, f, indent=1)


def cmd_counts(a):
    rows = []
    for n in a.grids:
        for seed in a.seeds:
            c = counts(draw(n, seed))
            c["seed"] = seed
            rows.append(c)
            f, b = c["face"], c["bodies"]
            print(f"{n}^3 seed {seed}: gap {c['min_gap_voxels']:.2f} vox; {f['clusters']} face regions of 20, "
                  f"{c['shared_nodes']} shared nodes in {c['sharing_pairs']} pairs, {f['locked']} locked voxels "
                  f"({f['locked_between']} on two regions); joined: {b['clusters']} bodies, "
                  f"{b['locked_between']} locked voxels between two bodies, {b['percolating']} percolating, "
                  f"{b['dropped_pressures']} pressures dropped",
                  flush=True)
    _save(rows, "counts")


def _uniaxial(F33, increments):
    from fftmre import Step
    return Step(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, F33]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]],
                increments=increments)


def _materials(contrast):
    import fftmre
    matrix = fftmre.paper_materials()[0].with_(mu_v=0.0)
    return [matrix, fftmre.Material(mu=float(contrast) * matrix.mu)]


def solve(rve, contrast, mode, F33=0.98, increments=1, cap=900.0, partial_volume=None):
    """One solve of ``rve`` (one thread): the iteration counts, times, P33 and F11, the rigid bodies'
    info; ``mode`` "full" (rigid_particles=False), "rigid" (True) or "default". ``partial_volume``: a
    rule of :meth:`fftmre.RVE.with_partial_volume` ("reuss", "voigt", ...; 4 bins, midpoint
    fractions): the interface voxels become mixed phases of the same spheres."""
    import fftmre
    kw = {} if mode == "default" else {"rigid_particles": mode == "rigid"}
    materials = _materials(contrast)
    if partial_volume:
        pv = rve.with_partial_volume(bins=4, rule=partial_volume, fraction="midpoint")
        rve, materials = pv.rve, pv.materials(*materials)
    t0, c0 = time.perf_counter(), time.process_time()
    row = {"grid": int(np.asarray(rve.phase).shape[0]), "contrast": float(contrast), "mode": mode, "F33": F33,
           "increments": increments, "partial_volume": partial_volume}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = fftmre.solve(rve, materials, _uniaxial(F33, increments), threads=1,
                               max_wall_time=cap, **kw)
        row["converged"] = True
    except fftmre.ConvergenceError as err:
        res = err.result
        row["converged"] = False
        row["stop"] = {"reason": str(err.reason), "cause": res.info.get("stop", {}).get("cause"),
                       "message": str(err)[:400]}
    row.update(wall=time.perf_counter() - t0, cpu=time.process_time() - c0)
    newton, krylov = res.newton_iterations[1:], res.krylov_iterations[1:]
    row.update(rigid=res.info["rigid_particles"], rigid_bodies=res.info.get("rigid_bodies"),
               newton=int(np.sum(newton)), krylov=int(np.sum(krylov)),
               krylov_per_newton=float(np.sum(krylov) / max(np.sum(newton), 1)),
               increments_done=len(res.P) - 1, cutbacks=int(np.sum(res.cutbacks)),
               F33_reached=float(res.F[-1][2, 2]),
               P33=float(res.P[-1][2, 2]) if len(res.P) > 1 else None,
               F11=float(res.F[-1][0, 0]) if len(res.F) > 1 else None)
    return row


def cmd_compare(a):
    """The full system against the rigid particles on a 5-sphere draw with ~1-voxel gaps at the
    first grid, the same spheres on the second."""
    rows = []
    base = draw(a.grids[0], a.seed, particles=5, min_gap=a.min_gap)
    for n in a.grids:
        rve = base if n == a.grids[0] else draw(n, None, centres=(base.centres, base.radii))
        census = counts(rve)
        for contrast in a.contrasts:
            pair = {m: solve(rve, contrast, m) for m in ("full", "rigid")}
            for m, r in pair.items():
                r.update(seed=a.seed, min_gap=a.min_gap, census=census)
                rows.append(r)
            f, r = pair["full"], pair["rigid"]
            d = (r["P33"] - f["P33"]) / abs(f["P33"]) if f["converged"] and r["converged"] else float("nan")
            print(f"{n}^3 gap {census['min_gap_voxels']:.2f} vox, {contrast:.0e}: full {f['newton']} Newton "
                  f"{f['krylov']} Krylov P33 {f['P33']:.6e}; rigid {r['rigid_bodies']} {r['newton']} Newton "
                  f"{r['krylov']} Krylov P33 {r['P33']:.6e}; dP33/P33 {d:+.2e}", flush=True)
    _save(rows, "compare")


def cmd_bench(a):
    rve = draw(a.grid, a.seed)
    r = solve(rve, a.contrast, a.mode, a.F33, a.increments, cap=a.cap, partial_volume=a.partial_volume)
    r.update(seed=a.seed, census=counts(rve))
    print(f"{a.grid}^3 seed {a.seed} {a.contrast:.3g} F33 {a.F33} in {a.increments}"
          f"{', partial volume ' + a.partial_volume if a.partial_volume else ''}: {r['mode']} (rigid "
          f"{r['rigid']}, {r['rigid_bodies']}) converged {r['converged']}: {r['newton']} Newton, {r['krylov']} "
          f"Krylov ({r['krylov_per_newton']:.0f}/Newton), {r['wall']:.0f} s wall, {r['cpu']:.0f} s CPU, "
          f"{r['increments_done']} increments done ({r['cutbacks']} cutbacks, F33 {r['F33_reached']:.4f}), P33 {r['P33']}"
          + (f"; stop: {r['stop']['cause']} ({r['stop']['reason']}): {r['stop']['message']}" if "stop" in r else ""),
          flush=True)
    _save([r], "bench")


def cmd_magnetic(a):
    """The magnetization of the same spheres, centre-sampled and partial volume (4 Reuss bins, midpoint
    fractions: a scene's default), under a prescribed mean induction b3 at F = I (the magnetic
    problem alone, Table 1's particles: chi = 30, mu0 ms = 2.5 T)."""
    import fftmre
    mu0 = 4e-7 * np.pi
    matrix, particle = fftmre.paper_materials()[:2]
    base = draw(a.grids[0], a.seed)
    rows = []
    for n in a.grids:
        rve = base if n == a.grids[0] else draw(n, None, centres=(base.centres, base.radii))
        for pv_rule in (None, "reuss"):
            if pv_rule:
                pv = rve.with_partial_volume(bins=4, rule=pv_rule, fraction="midpoint")
                r, mats = pv.rve, pv.materials(matrix, particle)[:int(pv.rve.phase.max()) + 1]
            else:
                r, mats = rve, [matrix, particle]
            for b in a.b:
                c0 = time.process_time()
                res = fftmre.solve_magnetic(r, mats, B=[0.0, 0.0, b], threads=1)
                m3 = float(res.B[2] / mu0 - res.H[2])
                row = dict(grid=n, seed=a.seed, partial_volume=pv_rule, b3=b, converged=bool(res.converged),
                           H3=float(res.H[2]), m3=m3, newton=int(res.newton), cg=int(res.cg),
                           cpu=time.process_time() - c0, gap_voxels=counts(rve)["min_gap_voxels"])
                rows.append(row)
                print(f"{n}^3 {'partial volume ' + pv_rule if pv_rule else 'centre-sampled'} b3 = {b * 1e3:g} mT: "
                      f"m3 = {m3:.6g} A/m (mu0 m3 = {mu0 * m3 * 1e3:.4f} mT), {row['newton']} Newton / {row['cg']} CG, "
                      f"{row['cpu']:.1f} s CPU", flush=True)
    _save(rows, "magnetic")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("counts")
    p.add_argument("--grids", default="16,32,64")
    p.add_argument("--seeds", default="1,2,3")
    p = sub.add_parser("compare")
    p.add_argument("--grids", default="12,16")
    p.add_argument("--contrasts", default="1e4,1e6")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--min-gap", type=float, default=0.37)
    p = sub.add_parser("bench")
    p.add_argument("--grid", type=int, default=32)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--contrast", type=float, default=7.94e7)
    p.add_argument("--mode", default="default")
    p.add_argument("--F33", type=float, default=0.98)
    p.add_argument("--increments", type=int, default=1)
    p.add_argument("--cap", type=float, default=900.0)
    p.add_argument("--partial-volume", default=None, help="partial-volume rule of the interface voxels (e.g. reuss)")
    p = sub.add_parser("magnetic")
    p.add_argument("--grids", default="16,32,64")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--b", default="0.015,0.05", help="mean induction b3 (T), comma separated")
    a = ap.parse_args(argv)
    if a.cmd == "magnetic":
        a.grids = [int(v) for v in a.grids.split(",")]
        a.b = [float(v) for v in a.b.split(",")]
        cmd_magnetic(a)
    if a.cmd == "compare":
        a.grids = [int(v) for v in a.grids.split(",")]
        a.contrasts = [float(v) for v in a.contrasts.split(",")]
        cmd_compare(a)
    if a.cmd == "bench":
        cmd_bench(a)
    if a.cmd == "counts":
        a.grids = [int(v) for v in a.grids.split(",")]
        a.seeds = [int(v) for v in a.seeds.split(",")]
        cmd_counts(a)


if __name__ == "__main__":
    sys.exit(main())
