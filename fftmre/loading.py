"""Macroscopic load steps with mixed deformation / stress control.

A load is a list of :class:`Step`. In each step every one of the nine components
of the average deformation gradient is either prescribed in ``F`` or its
conjugate mechanical average stress is prescribed in ``P``; the other matrix
holds ``"x"`` there (free). Values are end-of-step targets, reached linearly
from the state at the end of the previous step.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

FREE_MARKS = ("x", "X", "*", None)
# Principal stretches (and det F) a load step may prescribe. Elastomers break at stretches of 1.5-10;
# at the bounds an incompressible cell's voxels have an aspect ratio of 20^1.5 = 0.05^-1.5 = 89, which
# neither the grid resolves nor Newton reaches from the undeformed state.
STRETCH_RANGE = (0.05, 20.0)


class LoadError(ValueError):
    """A load specification that cannot define a well-posed problem.

    Attributes
    ----------
    step : int | None     0-based index of the step in the load (the message says ``step {step + 1}``);
                          None for the load as a whole (e.g. no steps)
    key : str | None      the :class:`Step` field at fault: "F", "P", "duration", "increments", "H",
                          "B" or "b"; None when it is not one field
    keys : tuple of str   every field the problem involves, ``key`` first (("F", "P") for a
                          component prescribed in both or in neither)
    """

    def __init__(self, message, *, step=None, key=None, keys=None):
        super().__init__(message)
        self.step = step
        self.key = key
        self.keys = tuple(keys) if keys is not None else ((key,) if key else ())


def _parse_matrix(name, value, step_no):
    where = f"step {step_no}: {name}"
    at = dict(step=step_no - 1, key=name)
    if value is None:
        return np.full((3, 3), np.nan), np.zeros((3, 3), bool)
    try:
        rows = list(value)
    except TypeError:
        raise LoadError(f"{where} must be a 3x3 nested list, got {value!r}", **at) from None
    if len(rows) != 3:
        raise LoadError(f"{where} must have 3 rows, got {len(rows)}", **at)
    vals = np.full((3, 3), np.nan)
    given = np.zeros((3, 3), bool)
    for i, row in enumerate(rows):
        try:
            row = list(row)
        except TypeError:
            raise LoadError(f"{where} row {i + 1} must be a list of 3 entries, got {row!r}", **at) from None
        if len(row) != 3:
            raise LoadError(f"{where} row {i + 1} must have 3 entries, got {len(row)}", **at)
        for j, v in enumerate(row):
            comp = f"{name}{i + 1}{j + 1}"
            if isinstance(v, str) and v in FREE_MARKS or v is None:
                continue
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise LoadError(f"step {step_no}: {comp} must be a number or 'x' (free), got {v!r}", **at)
            if not math.isfinite(float(v)):
                raise LoadError(f"step {step_no}: {comp} = {v} is not finite", **at)
            vals[i, j] = float(v)
            given[i, j] = True
    return vals, given


def _parse_vector(name, value, step_no):
    if value is None:
        return None
    at = dict(step=step_no - 1, key=name)
    arr = np.asarray(value, dtype=float) if not isinstance(value, str) else None
    if arr is None or arr.shape != (3,):
        raise LoadError(f"step {step_no}: {name} must be a 3-vector, got {value!r}", **at)
    if not np.all(np.isfinite(arr)):
        raise LoadError(f"step {step_no}: {name} = {value} is not finite", **at)
    return arr


def _check_reachable(Fv, Fg, step_no):
    """A target F the cell cannot reach: det F <= 0 (the cell turned inside out) or a stretch outside
    STRETCH_RANGE. With mixed control only the prescribed components are known: a diagonal component is
    the stretch of a cell edge, and any component is a lower bound of the largest principal stretch."""
    lo, hi = STRETCH_RANGE
    where = f"step {step_no}"
    at = dict(step=step_no - 1, key="F")
    for i in range(3):
        c = f"F{i + 1}{i + 1}"
        if Fg[i, i] and Fv[i, i] <= 0:
            raise LoadError(
                f"{where}: {c} = {Fv[i, i]:g} <= 0 turns the cell inside out (det F passes 0 as {c} does); "
                f"a stretch is > 0: compression is 0 < {c} < 1, tension {c} > 1", **at)
    if Fg.all():
        det = float(np.linalg.det(Fv))
        if det <= 0:
            raise LoadError(f"{where}: the prescribed F has det F = {det:.4g} <= 0 (the cell turned inside out); "
                            f"change F so that det F > 0, e.g. diagonal components > 0", **at)
        stretches = np.linalg.svd(Fv, compute_uv=False)
        if not (lo <= det <= hi):
            raise LoadError(f"{where}: the prescribed F has det F = {det:.4g}, a volume change outside "
                            f"[{lo:g}, {hi:g}] that no elastomer cell can follow; give a milder F", **at)
        if stretches.min() < lo or stretches.max() > hi:
            raise LoadError(f"{where}: the prescribed F has principal stretches {stretches.min():.4g} .. "
                            f"{stretches.max():.4g}, outside [{lo:g}, {hi:g}] (the reach of an elastomer and "
                            f"of a voxel grid); give a milder F", **at)
        return
    for i in range(3):
        for j in range(3):
            if not Fg[i, j]:
                continue
            c, v = f"F{i + 1}{j + 1}", Fv[i, j]
            if i == j and not (lo <= v <= hi):
                raise LoadError(f"{where}: {c} = {v:g} is a stretch outside [{lo:g}, {hi:g}], beyond the reach of "
                                f"an elastomer and of a voxel grid (at {c} = {lo:g} an incompressible cell "
                                f"widens {lo ** -0.5:.1f}-fold across it); give {c} within that range", **at)
            if i != j and abs(v) > hi:
                raise LoadError(f"{where}: {c} = {v:g} is a shear whose principal stretch (at least |{c}|) exceeds "
                                f"{hi:g}, beyond the reach of an elastomer and of a voxel grid; give |{c}| <= {hi:g}",
                                **at)


@dataclass
class Step:
    """One load step.

    Parameters
    ----------
    F : 3x3 nested list
        End-of-step average deformation gradient components (-), "x" where free. A prescribed
        diagonal component (a stretch) lies in :data:`STRETCH_RANGE`, [0.05, 20], any other within
        +-20; a fully prescribed F has det F and principal stretches in that range.
    P : 3x3 nested list
        End-of-step average mechanical first Piola-Kirchhoff stress components (Pa), "x" where free.
    duration : float
        Length of the step (s); matters for viscous phases.
    increments : int
        Number of equal increments of the step.
    H, B, b : 3-vectors, at most one
        Magnetic control: Lagrangian average field H (A/m), Lagrangian average induction B (T)
        or Eulerian average induction b (T). None of them: no field.
    """

    F: list | None = None
    P: list | None = None
    duration: float = 1.0
    increments: int = 1
    H: list | None = None
    B: list | None = None
    b: list | None = None
    # parsed forms, filled by validate()
    F_value: np.ndarray = field(default=None, init=False, repr=False)
    P_value: np.ndarray = field(default=None, init=False, repr=False)
    F_given: np.ndarray = field(default=None, init=False, repr=False)

    def validate(self, step_no=1):
        """Check the step and fill the parsed arrays; raise LoadError naming the problem (and its
        ``step`` = ``step_no - 1`` and ``key``)."""
        k = step_no - 1
        Fv, Fg = _parse_matrix("F", self.F, step_no)
        Pv, Pg = _parse_matrix("P", self.P, step_no)
        for i in range(3):
            for j in range(3):
                c = f"{i + 1}{j + 1}"
                if Fg[i, j] and Pg[i, j]:
                    raise LoadError(f"step {step_no}: component {c} is prescribed twice (F{c} and P{c}); "
                                    f"set one of them to 'x'", step=k, key="F", keys=("F", "P"))
                if not Fg[i, j] and not Pg[i, j]:
                    raise LoadError(f"step {step_no}: component {c} is prescribed neither in F nor in P; "
                                    f"give F{c} or P{c}", step=k, key="F", keys=("F", "P"))
        axes = {(0, 1): 3, (0, 2): 2, (1, 2): 1}
        for (i, j), ax in axes.items():
            if not Fg[i, j] and not Fg[j, i]:
                raise LoadError(
                    f"step {step_no}: F{i + 1}{j + 1} and F{j + 1}{i + 1} are both free, so the rigid rotation "
                    f"about axis {ax} is undetermined; prescribe one of them (e.g. F{j + 1}{i + 1} = 0)",
                    step=k, key="F")
        dur = self.duration
        if not isinstance(dur, (int, float)) or not math.isfinite(dur) or dur <= 0:
            raise LoadError(f"step {step_no}: duration must be a positive number of seconds, got {dur!r}",
                            step=k, key="duration")
        inc = self.increments
        if isinstance(inc, bool) or not isinstance(inc, (int, np.integer)) or inc < 1:
            raise LoadError(f"step {step_no}: increments must be an integer >= 1, got {inc!r}",
                            step=k, key="increments")
        mags = [k for k in ("H", "B", "b") if getattr(self, k) is not None]
        if len(mags) > 1:
            raise LoadError(f"step {step_no}: give at most one magnetic control, got {', '.join(mags)}",
                            step=k, key=mags[0], keys=mags)
        for k in mags:
            _parse_vector(k, getattr(self, k), step_no)
        _check_reachable(Fv, Fg, step_no)
        self.F_value, self.F_given, self.P_value = Fv, Fg, Pv
        return self

    @property
    def magnetic(self):
        """(kind, vector) of the magnetic control, or None."""
        for k in ("H", "B", "b"):
            v = getattr(self, k)
            if v is not None:
                return k, np.asarray(v, dtype=float)
        return None


def validate_steps(steps):
    """Validate a list of steps; returns the list (as Step objects)."""
    if isinstance(steps, Step):
        steps = [steps]
    steps = list(steps)
    if not steps:
        raise LoadError("the load has no steps")
    for n, s in enumerate(steps, 1):
        if not isinstance(s, Step):
            raise LoadError(f"step {n} is a {type(s).__name__}, expected fftmre.Step", step=n - 1)
        s.validate(n)
    return steps


def increment_schedule(steps):
    """Times of the ends of all nominal increments, as (step index, t_start_of_step, t_end) rows."""
    rows, t = [], 0.0
    for k, s in enumerate(steps):
        for i in range(1, s.increments + 1):
            rows.append((k, t, t + s.duration * i / s.increments))
        t += s.duration
    return rows
