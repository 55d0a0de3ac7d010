"""The ``fftmre`` command: run, check and look at simulations of soft MRE microstructures."""
from __future__ import annotations

import argparse
import json
import math
import sys
import textwrap
import time
import traceback
from pathlib import Path

import numpy as np

EXIT_OK = 0
EXIT_NOT_CONVERGED = 1
EXIT_BAD_INPUT = 2
EXIT_INTERNAL = 3
EXIT_INTERRUPTED = 130

EPILOG = """\
a first session:
  fftmre example uniaxial_compression > comp.toml   # a ready-made scene to start from
  fftmre validate comp.toml                          # check it; nothing is solved
  fftmre run comp.toml --out comp.h5                 # solve, writing comp.h5 and comp.xdmf
  fftmre info comp.h5                                # what the result holds
  fftmre plot comp.h5                                # PNG figures next to the file
  paraview comp.xdmf                                 # the local fields in 3-D

scene files are TOML with sections [rve], [materials.matrix], [materials.particle],
[[steps]] (one per load step), [solver], [output] and, for a Monte-Carlo ensemble of a
random [rve], [ensemble]; `fftmre example NAME` prints a complete one and `fftmre run
--help` lists the options of a run. All units are SI.

exit codes (for scripts):
  0    success
  1    the solve did not converge; every converged increment is kept in the output file
  2    bad input: scene file, option, missing or mismatched file (nothing was solved)
  3    internal error (a bug: please report the traceback)
  130  interrupted (Ctrl-C); the output file keeps every finished increment, continue it
       with `fftmre run SCENE --out FILE --resume`
"""


def _err(msg):
    print(f"fftmre: error: {msg}", file=sys.stderr)


def _fmt_time(s):
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}h{m:02d}m{sec:02d}s" if h else (f"{m}m{sec:02d}s" if m else f"{sec}s")


class Progress:
    """One status line per increment (increment, Newton / Krylov iterations, ETA), rewritten in place."""

    def __init__(self, stream=None, width=20, note=""):
        self.stream = stream or sys.stderr
        self.width = width
        self.note = note  # shown on the line before the first increment, e.g. that the kernels compile
        self.t0 = time.monotonic()
        self.k0 = None
        self.shown = False

    def start(self, k, n_total):
        """The line shown while increment k (1-based), the first of this run, is solved."""
        fill = int(round(self.width * (k - 1) / max(n_total, 1)))
        self.stream.write(f"\r[{'#' * fill}{'.' * (self.width - fill)}] increment {k}/{n_total}"
                          + (f"  {self.note}" if self.note else "") + "\x1b[K")
        self.stream.flush()
        self.shown = True

    def __call__(self, result, k, n_total):
        now = time.monotonic()
        if self.k0 is None:
            self.k0 = k - 1
        done = k - self.k0
        eta = (now - self.t0) / done * (n_total - k) if done > 0 else math.inf
        fill = int(round(self.width * k / max(n_total, 1)))
        t = float(result.time[-1])
        line = (f"[{'#' * fill}{'.' * (self.width - fill)}] increment {k}/{n_total}  t = {t:.4g} s  "
                f"Newton {int(result.newton_iterations[-1])}  Krylov {int(result.krylov_iterations[-1])}"
                f"{'  cut-backs ' + str(int(result.cutbacks[-1])) if int(result.cutbacks[-1]) else ''}  "
                f"elapsed {_fmt_time(now - self.t0)}  ETA {_fmt_time(eta)}")
        self.stream.write("\r" + line + "\x1b[K")
        self.stream.flush()
        self.shown = True

    def close(self):
        if self.shown:
            self.stream.write("\n")
            self.stream.flush()
            self.shown = False


def _overrides(pairs):
    out = {}
    for p in pairs or ():
        if "=" not in p:
            raise ValueError(f"--set {p!r}: write KEY=VALUE, e.g. --set rve.n=16")
        k, v = p.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def _default_out(scene, scene_path):
    if scene.output.get("file"):
        p = Path(scene.output["file"])
        return p if p.is_absolute() else Path(scene_path).parent / p
    return Path(Path(scene_path).stem + ".h5")


# ------------------------------------------------------------------------------------- run

# kernels every run calls (finite-strain mechanics, Krylov); numba compiles each on its first call
# unless its on-disk cache (fftmre's __pycache__, or NUMBA_CACHE_DIR) holds a build for this source
# and this numba, which then loads in well under a second
_CORE_KERNELS = (("fftmre.materials.neohooke", "neohooke_stress"), ("fftmre.materials.neohooke", "pressure_stress"),
                 ("fftmre.discretization.fe", "q1_gradient"), ("fftmre.solver.krylov", "_minres_step"))


def _kernels_cached():
    """True if numba's cache holds the core kernels, False if one is missing or stale, None if unknown."""
    import importlib

    try:
        for module, name in _CORE_KERNELS:
            dispatcher = getattr(importlib.import_module(module), name)
            # numba's own index of the cached builds: empty when absent or made from another source
            if not dispatcher._cache._cache_file._load_index():
                return False
        return True
    except Exception:  # noqa: BLE001 - numba internals moved: say the cost may come rather than guess
        return None


def _compile_note():
    """What the wait before the first increment is, when it is the one-off compilation of the kernels."""
    cached = _kernels_cached()
    if cached:
        return ""
    if cached is None:
        return "a first run compiles the numba kernels (~30 s, cached afterwards)"
    return "first run: compiling the numba kernels (~30 s, cached afterwards)"


def cmd_run(args):
    from .output import xdmf_path
    from .run import run_scene
    from .scene import load_scene
    from .solver import ConvergenceError

    scene = load_scene(args.scene, overrides=_overrides(args.set))
    out = Path(args.out) if args.out else _default_out(scene, args.scene)
    if scene.ensemble is not None:
        return _run_ensemble(args, scene, out)
    if args.scheduler:
        return _run_on_scheduler(args, out)
    quiet = args.quiet
    echo = None if quiet else print
    show = args.progress if args.progress is not None else sys.stderr.isatty()
    note = _compile_note()
    progress = Progress(note=note) if (show and not quiet) else None
    if progress is None and echo and note:
        echo(f"note: {note}")
    t0 = time.monotonic()
    try:
        res = run_scene(scene, out, resume=args.resume, overwrite=args.force, echo=echo, progress=progress,
                        command=["fftmre"] + sys.argv[1:])
    except ConvergenceError as exc:
        if progress:
            progress.close()
        r = exc.result
        kept = (len(r.time) - 1) if r is not None else 0
        _err(f"the solve did not converge: {exc}")
        print(f"results up to the last converged increment ({kept} in this run) are kept in {out}",
              file=sys.stderr)
        return EXIT_NOT_CONVERGED
    except KeyboardInterrupt:
        if progress:
            progress.close()
        _err(f"interrupted; {out} keeps every finished increment; continue with --resume")
        return EXIT_INTERRUPTED
    finally:
        if progress:
            progress.close()
    if not quiet:
        n = len(res.time) - 1
        F, P = res.F[-1], res.P_mech[-1] if hasattr(res, "P_mech") else res.P[-1]
        print(f"done: {n} increments in {_fmt_time(time.monotonic() - t0)}; Newton {int(sum(res.newton_iterations))}, "
              f"Krylov {int(sum(res.krylov_iterations))}, cut-backs {int(sum(res.cutbacks))}")
        print(f"final: F33 = {F[2, 2]:.6g}, P33 = {P[2, 2]:.6g} Pa, F23 = {F[1, 2]:.4g}, P23 = {P[1, 2]:.6g} Pa")
        print(f"wrote {out} and {xdmf_path(out).name}; see `fftmre info {out}` and `fftmre plot {out}`")
    return EXIT_OK


# the histories `fftmre run` and `fftmre info` summarise for an ensemble: (label, name, index, unit)
_ENSEMBLE_QUANTITIES = (("F11", "F", (0, 0), ""), ("F22", "F", (1, 1), ""), ("F33", "F", (2, 2), ""),
                        ("F23", "F", (1, 2), ""), ("P11", "P_mech", (0, 0), "Pa"), ("P22", "P_mech", (1, 1), "Pa"),
                        ("P33", "P_mech", (2, 2), "Pa"), ("P23", "P_mech", (1, 2), "Pa"), ("m3", "m", (2,), "A/m"),
                        ("b3", "b", (2,), "T"))


def ensemble_statistics(res, increment=-1, prescribed=()):
    """Per-quantity statistics over the converged realisations of an EnsembleResult at one increment:
    [{"quantity", "unit", "mean", "std", "cv", "ci95": [low, high], "realisations_1pct"}] (the last:
    realisations for a 95 % CI within +-1 % of the mean, :func:`fftmre.ensemble.realisations_for`,
    None where cv is undefined), for the components of F, P_mech
    (P if absent), m and b that are non-zero somewhere, except the labels in ``prescribed`` (e.g.
    "F33": the load's own targets). SI units (Pa, A/m, T)."""
    from .ensemble import realisations_for

    rows = []
    for label, name, idx, unit in _ENSEMBLE_QUANTITIES:
        if label in prescribed:
            continue
        if name == "P_mech" and name not in res.mean:
            name = "P"
        if name not in res.mean:
            continue
        stack = res.histories[name][(slice(None), increment) + idx]
        if not np.any(stack != 0.0):
            continue
        at = (increment,) + idx
        mean, std = float(res.mean[name][at]), float(res.std[name][at])
        low, high = (float(x) for x in res.ci95[name][(slice(None),) + at])
        cv = std / abs(mean) if mean != 0 else math.nan
        k1 = realisations_for(cv) if math.isfinite(cv) else math.nan
        rows.append({"quantity": label, "unit": unit, "mean": mean, "std": std, "cv": cv, "ci95": [low, high],
                     "realisations_1pct": k1 if isinstance(k1, int) else None})
    return rows


def _prescribed_labels(scene):
    """The components of F and P the last step of ``scene`` prescribes ("F33", "P11", ...)."""
    try:
        step = scene.steps[-1]
        given = np.asarray(step.F_given, dtype=bool)
    except (AttributeError, IndexError, TypeError, ValueError):
        return ()
    return tuple(f"{'F' if given[i, j] else 'P'}{i + 1}{j + 1}" for i in range(3) for j in range(3))


def _print_ensemble_statistics(res, indent="  ", prescribed=()):
    good = int(res.converged.sum())
    if not good:
        print(f"{indent}no realisation converged: no statistics")
        return
    n_inc = res.histories["time"].shape[1] - 1 if "time" in res.histories else 0
    t = float(res.mean["time"][-1]) if "time" in res.mean else math.nan
    print(f"{indent}statistics over {good} converged realisation(s) at the last increment ({n_inc}, t = {t:.4g} s):")
    if prescribed:
        print(f"{indent}  (the load prescribes {', '.join(sorted(p for p in prescribed if p[1] <= p[2]))})")
    print(f"{indent}  {'':<4} {'mean':>12} {'std':>11} {'cv':>9} {'K(1 %)':>8}   95 % CI of the mean")
    for r in ensemble_statistics(res, prescribed=prescribed):
        unit = f" {r['unit']}" if r["unit"] else ""
        k1 = r["realisations_1pct"]
        k1 = f"{k1:>8d}" if isinstance(k1, int) else f"{'-':>8}"
        print(f"{indent}  {r['quantity']:<4} {r['mean']:>12.6g} {r['std']:>11.4g} {r['cv']:>9.3g} {k1}   "
              f"[{r['ci95'][0]:.6g}, {r['ci95'][1]:.6g}]{unit}")
    print(f"{indent}  (K(1 %): realisations for a 95 % CI of the mean within +-1 % of it, from this cv)")
    if res.representative_seed is not None:
        print(f"{indent}representative realisation (closest to the mean P33 history): seed {res.representative_seed}")


def _run_ensemble(args, scene, out):
    """`fftmre run` of a scene with an [ensemble] table: every realisation into one HDF5 file."""
    from .ensemble import CONVERGED

    if args.force and out.exists():
        out.unlink()
    quiet = args.quiet
    seeds = scene.ensemble_seeds
    count = {"done": 0}
    t0 = time.monotonic()

    def report(rec):
        count["done"] += 1
        if quiet:
            return
        what = rec.status if rec.status == CONVERGED else f"{rec.status} ({rec.reason})"
        p33 = ""
        P = rec.histories.get("P_mech", rec.histories.get("P"))
        if rec.converged and P is not None and len(P):
            p33 = f", P33 = {P[-1][2][2]:.6g} Pa"
        print(f"realisation {rec.index + 1} (seed {rec.seed}): {what} in {_fmt_time(rec.run.get('wall_time', math.nan))}"
              f"{p33}  [{count['done']} this run, {_fmt_time(time.monotonic() - t0)}]", flush=True)

    if not quiet and out.exists():
        print(f"{out} exists: realisations stored there are kept, the others are run")
    try:
        res = scene.run_ensemble(out, executor=args.scheduler or None, echo=None if quiet else print,
                                 on_result=report)
    except KeyboardInterrupt:
        _err(f"interrupted; {out} keeps every finished realisation; rerun the same command to continue")
        return EXIT_INTERRUPTED
    failed = len(res.failures)
    if not quiet:
        print(f"done: {len(seeds)} realisations in {out} ({count['done']} run now, {len(seeds) - count['done']} "
              f"found in the file), {len(seeds) - failed} converged, {failed} failed")
        _print_ensemble_statistics(res, prescribed=_prescribed_labels(scene))
        print(f"see `fftmre info {out}`; rerun this command to resume or extend the ensemble")
    for seed, status, reason, _ in res.failures:
        _err(f"seed {seed}: {status} ({reason}); kept in {out}")
    return EXIT_NOT_CONVERGED if failed else EXIT_OK


def _remote_run(scene_path, scene_text, overrides, out, resume, force):
    """Runs on a Dask worker: returns (exit code, message)."""
    from .run import run_scene
    from .scene import SceneError, load_scene
    from .solver import ConvergenceError

    try:
        src = scene_path if scene_path and Path(scene_path).exists() else scene_text
        scene = load_scene(src, overrides=overrides)
        res = run_scene(scene, out, resume=resume, overwrite=force, echo=None)
        return EXIT_OK, f"{len(res.time) - 1} increments written to {out}"
    except (SceneError, FileExistsError, NotImplementedError, ValueError) as exc:
        return EXIT_BAD_INPUT, str(exc)
    except ConvergenceError as exc:
        return EXIT_NOT_CONVERGED, f"did not converge: {exc}; converged increments kept in {out}"


def _run_on_scheduler(args, out):
    try:
        from dask.distributed import Client
    except ImportError:
        _err("--scheduler needs dask.distributed: pip install 'fftmre[cluster]'")
        return EXIT_BAD_INPUT
    text = Path(args.scene).read_text()
    out = Path(out).resolve()
    print(f"submitting {args.scene} to {args.scheduler}; the worker writes {out} (a shared file system is assumed)")
    with Client(args.scheduler) as client:
        fut = client.submit(_remote_run, str(Path(args.scene).resolve()), text, _overrides(args.set), str(out),
                            args.resume, args.force, pure=False)
        code, msg = fut.result()
    (print if code == EXIT_OK else _err)(msg)
    return code


# --------------------------------------------------------------------------------- validate


def cmd_validate(args):
    from .scene import SceneError, load_scene

    code = EXIT_OK
    for path in args.scenes:
        try:
            scene = load_scene(path, overrides=_overrides(args.set))
            physics = scene.active_physics()
        except SceneError as exc:
            print(str(exc), file=sys.stderr)
            code = EXIT_BAD_INPUT
            continue
        if args.quiet:
            continue
        print(f"ok: {path}")
        print(scene.summary())
        for w in getattr(scene, "build_warnings", []):
            print(f"  warning: {w}")
        print(physics.report())
    return code


# ------------------------------------------------------------------------------------- info


def cmd_info(args):
    from .output import list_snapshots, read_attrs, read_history

    path = Path(args.file)
    if path.suffix == ".toml":
        args.scenes, args.set, args.quiet = [str(path)], [], False
        return cmd_validate(args)
    if not path.exists():
        _err(f"{path}: no such file")
        return EXIT_BAD_INPUT
    if _is_ensemble_file(path):
        return _info_ensemble(args, path)
    try:
        attrs = read_attrs(path)
    except (OSError, ValueError) as exc:
        _err(f"{path}: not a readable fftmre result ({exc})")
        return EXIT_BAD_INPUT
    h = read_history(path)
    if args.json:
        print(json.dumps({k: v for k, v in attrs.items() if k != "scene"}, default=str, indent=1))
        return EXIT_OK
    n_rows = len(h.get("time", []))
    status = attrs.get("status")
    if status == "running":
        status = "running, or stopped without a trace (killed): continue it with --resume"
    print(f"{path}: fftmre {attrs.get('fftmre_version')} result, status: {status}")
    if attrs.get("error"):
        print(f"  error: {attrs['error']}")
    print(f"  scene: {attrs.get('scene_name') or '(unnamed)'}"
          + (f" from {attrs['scene_path']}" if attrs.get("scene_path") else ""))
    shape = attrs.get("rve_shape")
    print(f"  grid: {'x'.join(map(str, shape))} voxels, cell {' x '.join(f'{s:g}' for s in attrs['rve_size'])} m")
    ph = attrs.get("physics") or {}
    reasons = ph.get("reasons", {})
    for k in ("pressure", "viscous", "magnetic"):
        if k in reasons:
            print(f"  {k:<9} {reasons[k]}")
    n_total = attrs.get("n_total")
    complete = attrs.get("status") == "completed"
    print(f"  increments: {max(n_rows - 1, 0)} of {n_total} written" + (" (complete)" if complete else ""))
    if n_rows:
        t = h["time"]
        F, P = h["F"][-1], h.get("P_mech", h["P"])[-1]
        print(f"  time: {t[0]:.4g} .. {t[-1]:.4g} s")
        print("  last F              last P (Pa)")
        for a, b in zip(F, P):
            print("   " + " ".join(f"{v:8.5f}" for v in a) + "   " + " ".join(f"{v:10.4g}" for v in b))
        stats = [f"{k.split('_')[0]} {int(h[k].sum())}" for k in ("newton_iterations", "krylov_iterations", "cutbacks")
                 if k in h]
        if "wall_time" in h:
            stats.append(f"solver time {_fmt_time(float(h['wall_time'].sum()))}")
        print(f"  solver: {', '.join(stats)}")
        # the magnetic histories are written for every run (zeros without a field): list them only
        # when the run solved the magnetic problem
        magnetic = ("H", "B", "b", "h", "m") if not ph.get("magnetic", True) else ()
        extra = [k for k in h if k not in ("time", "F", "P", "P_mech", "newton_iterations", "krylov_iterations",
                                           "cutbacks", "wall_time", "max_J_error", "residual", "step") + magnetic]
        if extra:
            print(f"  other histories: {', '.join(extra)}")
    snaps = list_snapshots(path)
    if snaps:
        incs = [s[0] for s in snaps]
        shown = ", ".join(map(str, incs[:8])) + (", ..." if len(incs) > 8 else "")
        print(f"  field snapshots: {len(snaps)} (increments {shown}): {', '.join(snaps[-1][2])}")
    else:
        print("  field snapshots: none")
    # a completed run needs no restart (its last checkpoint is of an earlier increment): say so only
    # for a run that can be continued
    if "checkpoint_increment" in attrs and not complete:
        scene_path = attrs.get("scene_path") or "SCENE"
        print(f"  checkpoint: after increment {attrs['checkpoint_increment']} of {n_total}; continue with "
              f"`fftmre run {scene_path} --out {path} --resume`")
    if args.scene:
        print("\n" + attrs.get("scene", ""))
    return EXIT_OK


def _is_ensemble_file(path):
    import h5py

    from .output import FORMATS, canonical_format

    try:
        with h5py.File(path, "r", locking=False) as f:
            return canonical_format(f.attrs.get("format")) == FORMATS["ensemble"]
    except OSError:
        return False


def _info_ensemble(args, path):
    """`fftmre info` of an ensemble file: realisations, their status and per-quantity statistics."""
    import h5py

    from .ensemble import EnsembleResult, running_checkpoints

    with h5py.File(path, "r", locking=False) as f:
        attrs = {k: (v.decode() if isinstance(v, bytes) else v.item() if isinstance(v, np.generic) else v)
                 for k, v in f.attrs.items()}
    res = EnsembleResult.from_file(path)
    prescribed = ()
    if attrs.get("scene"):
        from .scene import SceneError, load_scene

        try:
            prescribed = _prescribed_labels(load_scene(str(attrs["scene"])))
        except SceneError:  # a scene this version no longer reads: every component is shown
            pass
    stats = ensemble_statistics(res, prescribed=prescribed) if res.converged.any() else []
    if args.json:
        print(json.dumps({"format": attrs.get("format"), "fftmre_version": attrs.get("fftmre_version"),
                          "realisations": len(res), "seeds": [int(s) for s in res.seeds], "status": res.status,
                          "converged": int(res.converged.sum()), "representative_seed": res.representative_seed,
                          "statistics": stats,
                          "failures": [{"seed": int(s), "status": st, "reason": str(r)} for s, st, r, _ in res.failures]},
                         indent=1))
        return EXIT_OK
    print(f"{path}: fftmre {attrs.get('fftmre_version')} ensemble, {len(res)} realisation(s) stored, "
          f"{int(res.converged.sum())} converged")
    if attrs.get("scene_name") or attrs.get("scene_path"):
        print(f"  scene: {attrs.get('scene_name') or '(unnamed)'}"
              + (f" from {attrs['scene_path']}" if attrs.get("scene_path") else ""))
    print(f"  generator: {attrs.get('generator')}")
    vf = res.volume_fraction
    if len(vf):
        print(f"  volume fraction (voxels): {np.nanmean(vf):.4f} mean, {np.nanmin(vf):.4f} .. {np.nanmax(vf):.4f}")
    walls = [r.run.get("wall_time") for r in res.realisations if isinstance(r.run.get("wall_time"), float)]
    if walls:
        print(f"  wall time per realisation: {np.mean(walls):.3g} s mean, {np.max(walls):.3g} s max")
    for seed, status, reason, _ in res.failures:
        print(f"  seed {seed}: {status} ({reason})")
    for seed, k, wall in running_checkpoints(path):
        print(f"  seed {seed}: running or interrupted, checkpoint after increment {k} ({wall:.3g} s in); "
              "rerunning the ensemble continues it from there")
    _print_ensemble_statistics(res, prescribed=prescribed)
    if args.scene:
        print("\n" + str(attrs.get("scene", "")))
    return EXIT_OK


# ------------------------------------------------------------------------------------- plot


def cmd_plot(args):
    from . import plots

    for f in args.files:
        if not Path(f).exists():
            _err(f"{f}: no such file")
            return EXIT_BAD_INPUT
    comp = None
    if args.component:
        try:
            comp = tuple(int(c) - 1 for c in args.component.replace(",", ""))
            assert len(comp) == 2 and all(0 <= c < 3 for c in comp)
        except (ValueError, AssertionError):
            _err(f"--component {args.component!r}: write two digits 1-3, e.g. 33 or 23")
            return EXIT_BAD_INPUT
    fc = None
    if args.field_component:
        fc = tuple(int(c) - 1 for c in args.field_component.replace(",", ""))
        fc = fc[0] if len(fc) == 1 else fc
    try:
        written = []
        for f in args.files:
            written += plots.plot_file(f, args.out_dir, component=comp, field=args.field, field_component=fc,
                                       axis=args.axis - 1, index=args.index, increment=args.increment,
                                       fmt=args.format)
        if len(args.files) > 1:
            out = Path(args.out_dir or ".") / f"compare_stress_stretch.{args.format}"
            written.append(plots.compare_files(args.files, out, component=comp))
    except (ValueError, KeyError, OSError) as exc:
        _err(str(exc))
        return EXIT_BAD_INPUT
    for w in written:
        print(w)
    return EXIT_OK


# -------------------------------------------------------------------------------- calibrate


def cmd_calibrate(args):
    from .calibrate import CalibrationError, calibrate_matrix

    for f in args.files:
        if not Path(f).exists():
            _err(f"{f}: no such file")
            return EXIT_BAD_INPUT
    try:
        cal = calibrate_matrix(list(args.files), x0=args.x0, model=args.model, max_dt=args.max_dt)
    except ValueError as exc:
        _err(str(exc))
        return EXIT_BAD_INPUT
    except CalibrationError as exc:
        _err(str(exc))
        return EXIT_NOT_CONVERGED
    if args.json:
        # eta_v is the viscosity's documented name; tau_v (the same number) stays for existing scripts
        print(json.dumps({"mu": cal.mu, "mu_v": cal.mu_v, "tau_v": cal.tau_v, "mu_se": cal.mu_se,
                          "mu_v_se": cal.mu_v_se, "tau_v_se": cal.tau_v_se, "eta_v": cal.tau_v,
                          "eta_v_se": cal.tau_v_se, "rms": cal.rms,
                          "relaxation_time": cal.relaxation_time, "nfev": cal.nfev}))
    else:
        print(f"fitted to {len(args.files)} curve(s) ({args.model} model), RMS misfit {cal.rms:.4g} Pa:")
        print(f"  mu    = {cal.mu:.5g} +- {cal.mu_se:.2g} Pa")
        print(f"  mu_v  = {cal.mu_v:.5g} +- {cal.mu_v_se:.2g} Pa")
        print(f"  eta_v = {cal.tau_v:.5g} +- {cal.tau_v_se:.2g} Pa s (viscosity of the branch)")
        print(f"  relaxation time eta_v / (sqrt(2) mu_v) = {cal.relaxation_time:.4g} s")
        print("for a scene file:\n  [materials.matrix]\n"
              f"  mu = {cal.mu:.6g}\n  mu_v = {cal.mu_v:.6g}\n  eta_v = {cal.tau_v:.6g}")
    if args.plot:
        print(f"wrote {cal.plot(args.plot)}")
    return EXIT_OK


# ---------------------------------------------------------------------------------- example


def cmd_example(args):
    from . import scenes

    catalogue = scenes.all_scenes(full=args.full)
    if not args.name:
        print("ready-made scenes (fftmre example NAME [--full] > scene.toml):")
        indent = " " * 27
        for name, s in catalogue.items():
            # the first line of the description in full, wrapped between words under its column
            first = s.description.splitlines()[0] if s.description else ""
            print(textwrap.fill(first, width=110, initial_indent=f"  {name:<24} ", subsequent_indent=indent,
                                break_long_words=False, break_on_hyphens=False))
        return EXIT_OK
    key = args.name + ("_full" if args.full and not args.name.endswith("_full") else "")
    if key not in catalogue:
        _err(f"no ready-made scene {args.name!r}; choose from {', '.join(scenes.all_scenes().keys())}")
        return EXIT_BAD_INPUT
    text = catalogue[key].to_toml()
    if args.output:
        Path(args.output).write_text(text)
        print(f"wrote {args.output}")
    else:
        sys.stdout.write(text)
    return EXIT_OK


# ---------------------------------------------------------------------------------- parser


def build_parser():
    p = argparse.ArgumentParser(
        prog="fftmre",
        description="FFT-based homogenization of soft magnetorheological elastomers (MREs): solve periodic "
                    "voxel microstructures under mechanical, magnetic and time-dependent loads.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"fftmre {_version()}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    r = sub.add_parser("run", help="solve a scene and write an HDF5 result (+ XDMF for ParaView)",
                       description="Solve the scene file SCENE. Histories are written to the HDF5 file after "
                                   "every increment, field snapshots and restart data as [output] asks, so a "
                                   "stopped run keeps everything up to its last increment.",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog="examples:\n  fftmre run examples/uniaxial_compression.toml --out comp.h5\n"
                              "  fftmre run scene.toml --set rve.n=16 --set steps[1].increments=20\n"
                              "  fftmre run scene.toml --out run.h5 --resume     # after a crash or Ctrl-C\n"
                              "exit codes: 0 ok, 1 not converged (results kept), 2 bad input, 3 internal error, "
                              "130 interrupted")
    r.add_argument("scene", metavar="SCENE", help="scene file (.toml)")
    r.add_argument("--out", "-o", metavar="FILE", help="HDF5 result file (default: [output] file, else SCENE "
                                                       "name with .h5 in the current directory)")
    r.add_argument("--resume", action="store_true", help="continue FILE from its last checkpoint (a fresh run "
                                                         "if FILE does not exist); an [ensemble] scene always "
                                                         "resumes, keeping the stored realisations")
    r.add_argument("--force", action="store_true", help="overwrite an existing FILE")
    r.add_argument("--scheduler", metavar="ADDR", help="run on a Dask cluster (e.g. tcp://host:8786); the "
                                                       "worker writes FILE, so it must see the same file system "
                                                       "(an [ensemble] scene: the realisations run there and "
                                                       "this process writes FILE)")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scene value, e.g. rve.n=16, "
                                                                       "solver.tol=1e-6 (repeatable)")
    r.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="progress line per increment (default: only on a terminal)")
    r.add_argument("--quiet", "-q", action="store_true", help="print errors only")
    r.set_defaults(func=cmd_run)

    v = sub.add_parser("validate", help="check scene files without solving",
                       description="Check scene files: keys, shapes, values and the microstructure are "
                                   "checked and the active physics is reported; nothing is solved. Errors "
                                   "name the key and its line. Exit code 2 if any file is bad.")
    v.add_argument("scenes", metavar="SCENE", nargs="+")
    v.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a scene value")
    v.add_argument("--quiet", "-q", action="store_true", help="print errors only")
    v.set_defaults(func=cmd_validate)

    i = sub.add_parser("info", help="summarize a result file (or a scene file)")
    i.add_argument("file", metavar="FILE", help="HDF5 result (or .toml scene)")
    i.add_argument("--scene", action="store_true", help="also print the scene the run was started from")
    i.add_argument("--json", action="store_true", help="metadata as JSON")
    i.set_defaults(func=cmd_info)

    pl = sub.add_parser("plot", help="draw the standard figures of result files",
                        description="Writes <stem>_history (stress and stretch against time, load steps "
                                    "marked), <stem>_stress_stretch, and where the data allow "
                                    "<stem>_magnetization, <stem>_shear_loop and <stem>_slice (a field slice of "
                                    "the last snapshot). With several files, also compare_stress_stretch.")
    pl.add_argument("files", metavar="FILE", nargs="+")
    pl.add_argument("--out-dir", metavar="DIR", help="where to write (default: next to each file)")
    pl.add_argument("--component", metavar="IJ", help="stress/stretch component, e.g. 33 (default: the loaded one)")
    pl.add_argument("--field", help="field of the slice map (default: b if present, else P)")
    pl.add_argument("--field-component", metavar="I[J]", help="component of the field, e.g. 3 or 33")
    pl.add_argument("--axis", type=int, default=2, choices=(1, 2, 3), help="normal of the slice (default 2: "
                                                                            "the x1-x3 plane)")
    pl.add_argument("--index", type=int, help="voxel plane of the slice (default: middle)")
    pl.add_argument("--increment", type=int, help="snapshot to slice (default: the last)")
    pl.add_argument("--format", default="png", choices=("png", "pdf", "svg"))
    pl.set_defaults(func=cmd_plot)

    c = sub.add_parser("calibrate", help="fit the matrix parameters mu, mu_v, eta_v to uniaxial test curves",
                       description="Fit the moduli mu, mu_v (Pa) and the viscosity eta_v (Pa s) of the "
                                   "viscoelastic matrix to uniaxial compression "
                                   "curves (CSV files with a header naming time, stretch and stress columns; "
                                   "several rates) with the homogeneous material-point model.")
    c.add_argument("files", metavar="FILE", nargs="+", help="CSV tables: time [s], stretch [-], nominal stress [Pa]")
    c.add_argument("--model", default="ode", choices=("ode", "backward_euler", "exponential"))
    c.add_argument("--x0", nargs=3, type=float, metavar=("MU", "MU_V", "ETA_V"), help="starting point (Pa, Pa, Pa s)")
    c.add_argument("--max-dt", type=float, help="refine stepped models to this time step (s)")
    c.add_argument("--plot", metavar="PNG", help="write a figure of the fit against the data")
    c.add_argument("--json", action="store_true", help="print the fit as JSON")
    c.set_defaults(func=cmd_calibrate)

    e = sub.add_parser("example", help="print a ready-made scene file (the paper's load cases)")
    e.add_argument("name", nargs="?", help="scene name; none: list them")
    e.add_argument("--full", action="store_true", help="the paper-scale variant")
    e.add_argument("--output", "-o", metavar="FILE", help="write to FILE instead of the terminal")
    e.set_defaults(func=cmd_example)
    return p


def _version():
    try:
        from importlib.metadata import version

        return version("fftmre")
    except Exception:  # pragma: no cover
        return "unknown"


def _raised_by_fftmre(exc):
    """Whether the innermost Python frame of ``exc`` is fftmre's own code (not a library it calls)."""
    tb = exc.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    package = Path(__file__).resolve().parent
    try:
        return Path(tb.tb_frame.f_code.co_filename).resolve().is_relative_to(package)
    except (OSError, ValueError):
        return False


def bad_input_message(exc):
    """The message of an exception that is the user's input at fault (exit code 2), or None for a bug
    (exit code 3, traceback shown). This is the one place that maps exceptions to exit codes.

    Bad input: a scene or load that fails its checks (SceneError, LoadError), an output file that
    exists, what this version cannot run (NotImplementedError), a file the system will not read or
    create (an OSError naming it), and a ValueError raised by fftmre's own input checks. A ValueError
    raised inside numpy, h5py, ... is a bug of fftmre's and stays an internal error.
    """
    from .loading import LoadError
    from .scene import SceneError

    if isinstance(exc, SceneError):
        return str(exc)
    if isinstance(exc, NotImplementedError):
        return f"fftmre: error: this version of fftmre cannot run this scene: {exc}"
    if isinstance(exc, (LoadError, FileExistsError)):
        return f"fftmre: error: {exc}"
    if isinstance(exc, OSError) and getattr(exc, "filename", None) is not None:
        return f"fftmre: error: {exc.filename}: {exc.strerror or exc}"
    if isinstance(exc, ValueError) and _raised_by_fftmre(exc):
        return f"fftmre: error: {exc}"
    return None


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        return args.func(args)
    except KeyboardInterrupt:
        _err("interrupted")
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # e.g. `fftmre example x | head`
        return EXIT_OK
    except Exception as exc:  # noqa: BLE001 - bad input, or a bug: show it with a code scripts can tell apart
        msg = bad_input_message(exc)
        if msg is not None:
            print(msg, file=sys.stderr)
            return EXIT_BAD_INPUT
        traceback.print_exc()
        _err("internal error (exit code 3); please report the traceback above")
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
