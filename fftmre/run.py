"""Run a scene: solve it and write the result file increment by increment.

It joins :mod:`fftmre.solver` (how to solve) and :mod:`fftmre.output` (the file) for a scene: it
imports both and :class:`fftmre.errors.SceneError`, never :mod:`fftmre.scene`, which imports it for
:meth:`fftmre.Scene.run` (the ``fftmre run`` command calls :func:`run_scene` too). So the imports go
one way: scene -> run -> solver, output.
"""
from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np

from .errors import SceneError
from .output import OutputError, ResultWriter, _open_read, read_result, xdmf_path
from .result import Result
from . import solver
from .solver import ConvergenceError

__all__ = ["run_scene"]


def _check_writable(out, keep):
    """Raise OutputError unless ``out`` can be created (or, with ``keep``, an existing one written)."""
    out = Path(out)
    fix = "choose a writable path (--out FILE, [output] file, or out= of Scene.run)"
    try:
        if keep and out.exists():
            if out.is_dir() or not os.access(out, os.W_OK):
                raise PermissionError(errno.EACCES, "not a writable file", str(out))
            return
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
        except FileExistsError:  # some part of the directory path is a file
            raise NotADirectoryError(errno.ENOTDIR, f"{out.parent} is not a directory", str(out)) from None
        existed = out.exists()
        with open(out, "ab"):
            pass
        if not existed:
            out.unlink()
    except OSError as exc:
        raise OutputError(f"cannot create the output file {out}: {exc.strerror or exc}; {fix}") from None


def run_scene(scene, out=None, *, resume=False, overwrite=False, echo=print, progress=None, command=None,
              **options):
    """Run a :class:`fftmre.scene.Scene`, writing ``out`` (HDF5) increment by increment.

    See :meth:`Scene.run`. Raises FileExistsError (out exists, neither resume nor overwrite),
    SceneError (resume with a different scene), ConvergenceError (results kept in ``out``).
    """
    physics = scene.active_physics()
    rve = scene.build_rve()
    materials = scene.solver_materials(physics)
    steps = scene.solver_steps(physics)
    opts = scene.solve_options(**options)
    n_total = sum(s.increments for s in steps)
    cfg = scene.output
    names = cfg.get("fields", "all")
    every = int(cfg.get("every", 0))
    ck_every = int(cfg.get("checkpoint_every", 1))
    restart, offset, writer = None, 0, None
    if out is not None and Path(out).exists() and not (resume or overwrite):
        raise FileExistsError(f"{out} exists; continue it with --resume or replace it with --force")
    if out is not None:
        _check_writable(out, keep=resume or overwrite)
    if echo:
        echo(scene.summary())
        for w in getattr(scene, "build_warnings", []):
            echo(f"  warning: {w}")
        echo(physics.report())
    if out is not None:
        out = Path(out)
        if resume and out.exists():
            writer = ResultWriter(out)
            attrs = writer.attrs()
            if attrs.get("scene_digest") != scene.digest():
                raise SceneError([(None, None, f"{out} was started from a different scene (rve, materials, "
                                               f"steps or discretization); resume needs the same scene")],
                                 scene.path)
            if attrs.get("status") == "completed":
                if echo:
                    echo(f"{out} is already complete ({attrs.get('n_total')} increments); nothing to do")
                return read_result(out)
            ckpt = writer.latest_checkpoint()
            if ckpt is None:
                if echo:
                    echo(f"{out} holds no checkpoint; starting the run again")
                writer = None
            else:
                with _open_read(out) as f:
                    stored = f["rve/phase"][()]
                if stored.shape != rve.phase.shape or not np.array_equal(stored, rve.phase):
                    raise SceneError([("rve", None, f"the phase map differs from the one stored in {out}")],
                                     scene.path)
                restart = ckpt
                offset = int(np.asarray(ckpt["increment"]))
                writer.truncate(offset + 1)
                writer.set_status("running")
                if echo:
                    echo(f"resuming {out} after increment {offset} of {n_total}")
        if writer is None:
            writer = ResultWriter.create(out, scene, physics, rve, scene.schedule(physics), opts,
                                         overwrite=overwrite or resume, command=command)
        if echo:
            echo(f"output: {out} (+ {xdmf_path(out).name})")

    def on_increment(result, k):
        if writer is not None:
            writer.append(result, offset)
            if names and ((every and k % every == 0) or k == n_total) and hasattr(result, "current_fields"):
                writer.snapshot(k, float(result.time[-1]), result.current_fields(), names)
            if ck_every and k % ck_every == 0 and k < n_total and hasattr(result, "checkpoint"):
                writer.checkpoint(result.checkpoint())
        if progress is not None:
            progress(result, k, n_total)

    kwargs = dict(opts)
    if restart is not None:
        kwargs["restart"] = restart
    # without Result.current_fields (older solvers) the final fields come from solve(fields=True)
    final_fields = writer is not None and bool(names) and not hasattr(Result, "current_fields")
    if progress is not None and hasattr(progress, "start"):
        progress.start(offset + 1, n_total)  # a line from the start: the first increment may wait for compilation
    try:
        # looked up at the call: code that wraps or replaces fftmre.solver.solve is obeyed
        res = solver.solve(rve, materials, steps, fields=final_fields, on_increment=on_increment, **kwargs)
    except ConvergenceError as exc:
        if writer is not None:
            if exc.result is not None:
                writer.append(exc.result, offset)
            writer.finish("failed", exc.result, error=str(exc), reason=exc.reason)
        raise
    except KeyboardInterrupt:
        if writer is not None:
            writer.finish("interrupted", error="interrupted by the user")
        raise
    except BaseException as exc:
        if writer is not None:
            writer.finish("error", error=f"{type(exc).__name__}: {exc}")
        raise
    if writer is not None:
        writer.append(res, offset)
        if names and res.fields and not writer.has_snapshot(n_total):
            writer.snapshot(n_total, float(res.time[-1]), res.fields, names)
        writer.finish("completed", res)
    return res
