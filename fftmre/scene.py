"""Scenes: what to simulate (an RVE, materials, a load history, what to record), from TOML or Python.

A scene file has these sections (all SI units; ``fftmre validate FILE`` checks one)::

    name = "uniaxial_compression"           # optional label
    description = "..."                     # optional, free text

    [rve]                                   # the microstructure
    kind = "lattice"                        # lattice | single_sphere | random | laminate | chain
    lattice = "sc"                          #   | bcc_offset | file
    volume_fraction = 0.2
    n = 12                                  # voxels per edge (or [n1, n2, n3])
    voxelisation = "auto"                   # spheres: auto | centre | partial_volume (auto: partial-
                                            #   volume voxels where two surfaces are < 2 voxels apart)

    [materials.matrix]                      # phase 0; paper Table 1 values unless set here
    mu_v = 1520.0                           # Pa, modulus of the viscous branch
    eta_v = 220.0                           # Pa s, its viscosity (tau_v, its former name, is read too)
    [materials.particle]                    # phase 1; a missing table falls back to the paper's
    contrast = 1000                         # mu = contrast * matrix mu (or give mu itself)

    [[steps]]                               # one table per load step, in order
    F = [["x", "x", "x"], [0, "x", "x"], [0, 0, 0.8]]     # "x" = free component
    P = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]         # each component in exactly one of F, P
                                            # stretches (F11, F22, F33) within [0.05, 20]
    duration = 2.0                          # s; inf = quasi-static (fully relaxed)
    increments = 10
    label = "ramp"                          # optional, shown in plots
    # b = [0, 0, 0.015]                     # at most one of H (A/m), B (T), b (T)
    # waveform = "sine"; period = 1.0       # targets follow start + (end - start) sin(2 pi t / period)
    # growth = 1.5                          # each increment 1.5 x longer than the one before

    [solver]                                # any keyword option of fftmre.solve (fftmre.options)
    tol = 1e-8

    [output]
    fields = "all"                          # or a list, e.g. ["F", "P", "J", "phase"]; [] for none
    every = 0                               # field snapshot every N increments (0: final state only)
    checkpoint_every = 1                    # restart data every N increments (0: never)

    [ensemble]                              # optional: a Monte-Carlo ensemble of a random [rve]
    realisations = 16                       # number of realisations K (>= 1)
    # seeds = [11, 12, 13]                  # or one distinct integer >= 0 per realisation
    # base_seed = 0                         # or: fftmre.default_seeds(K, base_seed) (default 0)
    # workers = 4                           # local worker processes (default: the cores)
    # threads_per_worker = 1                # FFT threads of each solve (default 1)
    # scheduler = "tcp://host:8786"         # or: run on this Dask scheduler (not with workers)

An ``[ensemble]`` table needs ``kind = "random"`` in ``[rve]`` without its ``seed`` (each realisation
draws its spheres from its own seed) and no ``fields``, ``every`` or ``checkpoint_every`` in
``[output]`` (an ensemble stores the histories of every realisation, not fields); ``fftmre run``
then writes one ensemble HDF5 file (:func:`fftmre.ensemble`), resumed by rerunning the command.

Errors name the offending key and its line in the file (:class:`SceneError`); they are raised
before any solve. :meth:`Scene.active_physics` decides which effects the run needs.
"""
from __future__ import annotations

import copy
import dataclasses
import difflib
import hashlib
import json
import math
import os
import re
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .ensemble import CHECKPOINT_EVERY
from .errors import SceneError
from .loading import FREE_MARKS, LoadError, Step, validate_steps
from .materials.material import LAWS, Material, paper_materials
from .microstructure.contact import contact_message, first_contact
from .microstructure.partial_volume import RESOLVED_GAP_VOXELS, VOXELISATIONS, choose_voxelisation, voxelised
from .microstructure.rve import UnresolvedGapWarning
from .options import CONTROL_OPTIONS, OPTIONS, SCENE_MANAGED, OptionError, check_option
from .run import run_scene

__all__ = ["Scene", "SceneStep", "SceneError", "ActivePhysics", "load_scene", "random_realisation", "PHASE_NAMES",
           "QUASI_STATIC_FACTOR"]

PHASE_NAMES = ("matrix", "particle")
TOP_KEYS = ("name", "description", "rve", "materials", "steps", "solver", "output", "ensemble")
STEP_KEYS = ("F", "P", "duration", "increments", "H", "B", "b", "label", "waveform", "period", "growth")
# eta_v is the viscosity of the viscous branch (Pa s); tau_v, its former name, is still read
MATERIAL_KEYS = ("base", "mu", "mu_v", "eta_v", "tau_v", "chi", "mu0_ms", "kappa", "law", "K", "name", "contrast")
OUTPUT_KEYS = ("fields", "every", "checkpoint_every", "file")
# the [ensemble] table (Monte-Carlo realisations of a random [rve], fftmre.ensemble)
ENSEMBLE_KEYS = ("realisations", "seeds", "base_seed", "workers", "threads_per_worker", "scheduler")
# [output] keys of a single run that an ensemble (histories only) has no use for
SINGLE_RUN_OUTPUT_KEYS = ("fields", "every", "checkpoint_every")
FIELD_NAMES = ("F", "P", "P_mech", "pressure", "J", "phase", "u", "H", "B", "b", "h", "m", "Fv")
WAVEFORMS = ("linear", "sine")
# solve() options that do not change the answer, only how it is reached (a resumed run may
# change them; fftmre.options holds the table)
NUMERICAL_CONTROLS = CONTROL_OPTIONS
# solve() options the scene layer sets itself
MANAGED_OPTIONS = SCENE_MANAGED
# A quasi-static step (duration = inf) in a run with an active viscous branch is given this many
# times the longest relaxation time tau_v / mu_v of the phases: the backward-Euler branch then
# relaxes fully within each increment (1e9: relaxed to ~1e-9; much larger loses the time resolution
# of later steps in floating point).
QUASI_STATIC_FACTOR = 1e9

# rve kind -> (required keys, optional keys with defaults)
RVE_KINDS = {
    "lattice": (("lattice", "volume_fraction", "n"), {"size": 1.0, "voxelisation": "auto"}),
    "single_sphere": (("volume_fraction", "n"), {"size": 1.0, "voxelisation": "auto"}),
    "random": (("volume_fraction", "n"),
               {"particles": 20, "min_gap": 0.1, "seed": 0, "size": 1.0, "polydispersity": 0.0,
                "voxelisation": "auto"}),
    "laminate": (("volume_fraction", "n"), {"normal": 2, "size": 1.0}),
    "chain": (("volume_fraction", "n"), {"particles": 3, "tilt_deg": 0.0, "axis": 2, "gap": 0.1, "size": 1.0,
                                          "voxelisation": "auto"}),
    "bcc_offset": (("volume_fraction", "n"), {"offset": [0.0, 0.0, 0.0], "size": 1.0, "voxelisation": "auto"}),
    "file": (("path",), {"dataset": "", "size": 1.0}),
}
LATTICES = ("sc", "bcc", "fcc")


# ---------------------------------------------------------------------------------------- errors


def _key_name(path):
    """('steps', 1, 'F') -> 'steps[2].F' (1-based step numbers, as in the messages)."""
    out = ""
    for p in path:
        if isinstance(p, int):
            out += f"[{p + 1}]"
        else:
            out += ("." if out else "") + str(p)
    return out


class _Checker:
    """Collects problems, each with the key path and the line of the key in the scene text."""

    def __init__(self, lines=None, file=None, overridden=()):
        self.lines = lines or {}
        self.file = file
        self.overridden = set(overridden)
        self.problems = []

    def line_of(self, path):
        path = tuple(path)
        while path:
            if path in self.lines:
                return self.lines[path]
            path = path[:-1]
        return None

    def add(self, path, msg):
        path = tuple(path)
        name = _key_name(path)
        if any(path[:len(o)] == o for o in self.overridden):
            name += " (--set)"
        self.problems.append((name, self.line_of(path), msg))

    def check(self):
        if self.problems:
            raise SceneError(self.problems, self.file)


# ------------------------------------------------------------------- where is a key in the text

_BARE = r"[A-Za-z0-9_-]+"
_QUOTED = r'"(?:[^"\\]|\\.)*"|\'[^\']*\''
_KEY = rf"(?:{_BARE}|{_QUOTED})(?:\s*\.\s*(?:{_BARE}|{_QUOTED}))*"
_AOT_RE = re.compile(rf"\s*\[\[\s*({_KEY})\s*\]\]")
_TABLE_RE = re.compile(rf"\s*\[\s*({_KEY})\s*\]")
_ASSIGN_RE = re.compile(rf"\s*({_KEY})\s*=")


def _split_key(text):
    parts = re.findall(rf"{_BARE}|{_QUOTED}", text)
    return tuple(p[1:-1] if p[0] in "\"'" else p for p in parts)


def key_lines(text):
    """Map every key path of a TOML text to the 1-based line where it is defined.

    tomllib gives no positions, so this is a small scan: table headers, ``key =`` at the start of
    a line, keys inside inline tables, array elements (path index), multi-line arrays and strings.
    """
    lines = {}
    table = ()
    aot = {}
    stack = []          # open brackets of the current value: [kind, path, element index]
    string = None       # open multi-line string delimiter
    for no, raw in enumerate(text.splitlines(), 1):
        pos = 0
        if string is None and not stack:
            m = _AOT_RE.match(raw)
            if m:
                base = _split_key(m.group(1))
                aot[base] = aot.get(base, -1) + 1
                table = base + (aot[base],)
                lines.setdefault(base, no)
                lines.setdefault(table, no)
                continue
            m = _TABLE_RE.match(raw)
            if m:
                table = _split_key(m.group(1))
                # a sub-table of the last element of an array of tables
                for n in range(len(table), 0, -1):
                    if table[:n] in aot:
                        table = table[:n] + (aot[table[:n]],) + table[n:]
                        break
                for n in range(1, len(table) + 1):
                    lines.setdefault(table[:n], no)
                continue
            m = _ASSIGN_RE.match(raw)
            if not m:
                continue
            path = table + _split_key(m.group(1))
            for n in range(len(table) + 1, len(path) + 1):
                lines.setdefault(path[:n], no)
            lines[path] = no
            current = path
            pos = m.end()
        else:
            current = stack[-1][1] if stack else None
        string, current = _scan_value(raw, pos, no, string, stack, current, lines)
    return lines


def _scan_value(raw, i, no, string, stack, current, lines):
    """Scan the rest of a line holding (part of) a value; update brackets, strings and key lines."""
    n = len(raw)
    expect_key = False
    while i < n:
        if string is not None:
            j = raw.find(string, i)
            if j < 0:
                return string, current
            i = j + len(string)
            string = None
            continue
        c = raw[i]
        if expect_key and stack and stack[-1][0] == "{":
            m = _ASSIGN_RE.match(raw, i)
            if m:
                path = stack[-1][1] + _split_key(m.group(1))
                lines.setdefault(path, no)
                current = path
                i = m.end()
                expect_key = False
                continue
        expect_key = False
        if c == "#":
            break
        if raw.startswith('"""', i) or raw.startswith("'''", i):
            string = raw[i:i + 3]
            i += 3
            continue
        if c in "\"'":
            j = i + 1
            while j < n and raw[j] != c:
                j += 2 if (c == '"' and raw[j] == "\\") else 1
            i = j + 1
            continue
        if c == "[":
            base = current if not stack else (stack[-1][1] + (stack[-1][2],) if stack[-1][0] == "[" else current)
            stack.append(["[", tuple(base) if base is not None else (), 0])
        elif c == "{":
            base = current if not stack else (stack[-1][1] + (stack[-1][2],) if stack[-1][0] == "[" else current)
            base = tuple(base) if base is not None else ()
            lines.setdefault(base, no)
            stack.append(["{", base, 0])
            expect_key = True
        elif c in "]}":
            if stack:
                stack.pop()
        elif c == ",":
            if stack:
                stack[-1][2] += 1
                expect_key = stack[-1][0] == "{"
        i += 1
    return string, current


# -------------------------------------------------------------------------------- load steps


@dataclass
class SceneStep(Step):
    """A :class:`fftmre.Step` with what a scene adds: a label, a waveform, a quasi-static duration.

    duration : float, s; ``math.inf`` is a quasi-static step (rate-independent, viscous branches
        fully relaxed).
    label : str, e.g. "ramp", "hold", "shear"; shown in plots.
    waveform : "linear" (the Step's linear path to the end targets) or "sine": every prescribed
        component follows ``start + (end - start) sin(2 pi t / period)``, t from the step start,
        sampled at the step's increments.
    period : float, s, for ``waveform = "sine"``.
    growth : float, ratio of successive increment durations within the step (default 1: equal
        increments); e.g. 1.5 for a hold whose relaxation is fast at first and slow later.
    """

    label: str = ""
    waveform: str = "linear"
    period: float | None = None
    growth: float = 1.0

    @property
    def quasi_static(self):
        return isinstance(self.duration, (int, float)) and math.isinf(self.duration) and self.duration > 0


def _as_scene_step(s):
    if isinstance(s, SceneStep):
        return s
    if isinstance(s, Step):
        return SceneStep(F=s.F, P=s.P, duration=s.duration, increments=s.increments, H=s.H, B=s.B, b=s.b)
    raise TypeError(f"a scene step must be a fftmre.Step, got {type(s).__name__}")


def _validate_step(step, n):
    """Step.validate (a quasi-static step is checked with a nominal duration). Raises LoadError."""
    if isinstance(step, SceneStep) and step.quasi_static:
        probe = dataclasses.replace(step, duration=1.0)
        probe.validate(n)
        step.F_value, step.F_given, step.P_value = probe.F_value, probe.F_given, probe.P_value
    else:
        step.validate(n)
    return step


# -------------------------------------------------------------------------------- physics


@dataclass(frozen=True)
class ActivePhysics:
    """Which effects a scene needs (see :meth:`Scene.active_physics`)."""

    magnetic: bool
    viscous: bool
    viscous_phases: tuple = ()
    pressure_phases: tuple = ()
    magnetizable_phases: tuple = ()
    reasons: dict = field(default_factory=dict)

    def as_dict(self):
        return {"magnetic": self.magnetic, "viscous": self.viscous, "viscous_phases": list(self.viscous_phases),
                "pressure_phases": list(self.pressure_phases),
                "magnetizable_phases": list(self.magnetizable_phases), "reasons": dict(self.reasons)}

    def report(self):
        """Human-readable decision, one line per effect."""
        rows = [("mechanics", "on"),
                ("pressure", self.reasons["pressure"]),
                ("viscous", self.reasons["viscous"]),
                ("magnetic", self.reasons["magnetic"])]
        return "active physics:\n" + "\n".join(f"  {k:<10} {v}" for k, v in rows)

    def __str__(self):
        return self.report()


# -------------------------------------------------------------------------------- the scene


def _default_materials():
    return list(paper_materials())


@dataclass
class Scene:
    """Everything a run needs: RVE, materials (indexed by phase id), steps, solver and output options.

    Parameters
    ----------
    rve : dict or RVE
        A spec like ``{"kind": "lattice", "lattice": "sc", "volume_fraction": 0.2, "n": 12}`` (see the
        module docstring and :data:`RVE_KINDS`), or a ready :class:`fftmre.RVE` (not writable to TOML).
    materials : list of Material (phase 0, 1, ...) or {"matrix": ..., "particle": ...}; a phase not
        given (None: neither) takes the paper's material, which validation warns of
        (``build_warnings``, :meth:`default_warnings`)
    steps : list of Step / SceneStep
    solver : dict of keyword options of :func:`fftmre.solve`
    output : dict with "fields", "every", "checkpoint_every", "file"
    ensemble : dict, optional
        The ``[ensemble]`` table (``realisations``, ``seeds`` or ``base_seed``, ``workers``,
        ``threads_per_worker``, ``scheduler``): the scene is then a Monte-Carlo ensemble of its
        random ``rve`` (``kind = "random"``, no ``seed``), run by :meth:`run_ensemble` (and by
        ``fftmre run``); :meth:`run` solves its first realisation only.
    """

    rve: object
    materials: list | dict | None = None
    steps: list = field(default_factory=list)
    solver: dict = field(default_factory=dict)
    output: dict = field(default_factory=dict)
    name: str = ""
    description: str = ""
    source: str | None = field(default=None, repr=False)   # the TOML text it was read from
    path: str | None = None                                 # the file it was read from
    ensemble: dict | None = None                            # the [ensemble] table, if any

    def __post_init__(self):
        # phase ids whose material nobody gave: they take the paper's, which validation warns of
        self.default_phases = []
        if self.materials is None:
            self.materials = {}
        if isinstance(self.materials, dict):
            extra = set(self.materials) - set(PHASE_NAMES)
            if extra:
                nm = sorted(extra)[0]
                raise SceneError([(f"materials.{nm}", None, f"unknown phase{_did_you_mean(nm, PHASE_NAMES)}; "
                                                            f"phases are {', '.join(PHASE_NAMES)}")])
            base = _default_materials()
            self.default_phases = [i for i, nm in enumerate(PHASE_NAMES) if nm not in self.materials]
            self.materials = [self.materials.get(nm, base[i]) for i, nm in enumerate(PHASE_NAMES)]
        self.materials = list(self.materials)
        if isinstance(self.steps, Step):
            self.steps = [self.steps]
        self.steps = [_as_scene_step(s) for s in self.steps]
        self.solver = dict(self.solver)
        self.output = dict(self.output)
        if isinstance(self.ensemble, dict):
            self.ensemble = dict(self.ensemble)
        self._rve_cache = None
        self._checker = None
        self._partial_volume = None    # the PartialVolume of a partial-volume voxelisation
        self.voxelisation = None       # (decided voxelisation, why), set when the RVE is built

    # ---- construction from files ------------------------------------------------------------

    @classmethod
    def from_toml(cls, source, *, overrides=None):
        """Read a scene from a TOML file path or TOML text; ``overrides`` = {"rve.n": 16, ...}."""
        return load_scene(source, overrides=overrides)

    @classmethod
    def from_dict(cls, data, *, lines=None, file=None, source=None, overridden=()):
        """Build and validate a scene from parsed TOML data (a dict); raises SceneError."""
        chk = _Checker(lines, file, overridden)
        if not isinstance(data, dict):
            raise SceneError([(None, None, "a scene is a table of sections")], file)
        for k in data:
            if k not in TOP_KEYS:
                chk.add((k,), f"unknown key{_did_you_mean(k, TOP_KEYS)}; a scene has {', '.join(TOP_KEYS)}")
        for k in ("name", "description"):
            if k in data and not isinstance(data[k], str):
                chk.add((k,), f"must be a string, got {data[k]!r}")
        rve = data.get("rve")
        if rve is None:
            chk.add(("rve",), "missing section [rve] (the microstructure)")
        elif not isinstance(rve, dict):
            chk.add(("rve",), "must be a table: [rve]")
        materials = _materials_from_data(data.get("materials", {}), chk)
        steps = _steps_from_data(data.get("steps"), chk)
        for sec in ("solver", "output", "ensemble"):
            if sec in data and not isinstance(data[sec], dict):
                chk.add((sec,), f"must be a table: [{sec}]")
        chk.check()
        scene = cls(rve=dict(rve), materials=materials, steps=steps, solver=data.get("solver", {}),
                    output=data.get("output", {}), name=data.get("name", ""),
                    description=data.get("description", "").strip(), source=source,
                    path=str(file) if file else None, ensemble=data.get("ensemble"))
        mats = data.get("materials", {})
        scene.default_phases = [i for i, nm in enumerate(PHASE_NAMES)
                                if not (isinstance(mats, dict) and nm in mats)]
        scene._validate(chk)
        return scene

    # ---- validation ---------------------------------------------------------------------------

    def validate(self):
        """Check everything that can be checked before solving (and build the RVE); returns self."""
        self._validate(_Checker(file=self.path))
        return self

    def _validate(self, chk):
        self._checker = chk
        is_ensemble = self.ensemble is not None
        if is_ensemble:
            self.ensemble = _check_ensemble(self.ensemble, self.rve, self.solver, self.output, chk)
        if isinstance(self.rve, dict):
            self.rve = _check_rve(self.rve, chk, ensemble=is_ensemble)
        elif not hasattr(self.rve, "phase"):
            chk.add(("rve",), f"must be an rve spec (dict) or an fftmre.RVE, got {type(self.rve).__name__}")
        for i, m in enumerate(self.materials):
            if not isinstance(m, Material):
                chk.add(("materials", PHASE_NAMES[i] if i < 2 else f"phase{i}"),
                        f"must be a fftmre.Material, got {type(m).__name__}")
        self._check_steps(chk)
        self.solver = _check_solver(self.solver, chk)
        self.output = _check_output(self.output, chk, ensemble=is_ensemble)
        chk.check()
        rve = self._build_rve(chk)
        chk.check()
        ids = np.unique(rve.phase)
        n_mats = len(self.phase_materials())
        if ids.max() >= n_mats:
            chk.add(("rve",), f"the phase map uses ids {ids.tolist()} but the scene defines "
                              f"{len(self.materials)} materials ({', '.join(PHASE_NAMES)})")
            chk.check()
        n_used = max(int(ids.max()) + 1, len(PHASE_NAMES))
        if n_mats > n_used:  # as solve checks: a material no phase id selects
            chk.add(("materials",), f"{len(self.materials)} materials for a phase map with ids {ids.tolist()}: "
                                    f"materials[{n_used}:] match no phase and would never be used; give one "
                                    "material per phase id (0 = matrix, 1 = particle)")
            chk.check()
        try:
            steps = self.solver_steps()
        except LoadError as exc:
            chk.add(("steps",), str(exc))
            chk.check()
        try:  # the solver's own check of fully prescribed loads on incompressible RVEs
            from .solver.stepping import _check_fully_prescribed
        except ImportError:  # pragma: no cover
            _check_fully_prescribed = None
        if _check_fully_prescribed is not None:
            try:
                _check_fully_prescribed(validate_steps(steps), self.solver_materials(), rve.phase)
            except LoadError as exc:  # its step numbers count the sampled steps: map them back
                msg = str(exc)
                index = self._step_origin[exc.step] if exc.step is not None else None
                sampled = f"step {exc.step + 1}:" if exc.step is not None else None
                if index is not None and msg.startswith(sampled):
                    msg = f"step {index + 1}:" + msg[len(sampled):]
                self._add_step_error(chk, LoadError(msg, step=index, key=exc.key, keys=exc.keys), index)
                chk.check()
        known = list(getattr(self, "build_warnings", []))
        self.build_warnings = known + [w for w in self.default_warnings(ids) if w not in known]
        # what solve would warn of before solving (fftmre.microstructure.ContactWarning)
        contact = first_contact(getattr(rve, "centres", None), getattr(rve, "radii", None),
                                getattr(rve, "size", (1.0, 1.0, 1.0)), validate_steps(steps), self.solver_materials())
        if contact is not None:
            known = list(getattr(self, "build_warnings", []))
            msg = contact_message(*contact)
            self.build_warnings = known + ([msg] if msg not in known else [])
        return self

    def _check_steps(self, chk):
        if not self.steps:
            chk.add(("steps",), "the load has no steps; add at least one [[steps]] table")
            return
        for i, s in enumerate(self.steps):
            where = ("steps", i)
            try:
                _validate_step(s, i + 1)
            except LoadError as exc:
                self._add_step_error(chk, exc, i)
                continue
            if s.waveform not in WAVEFORMS:
                chk.add(where + ("waveform",), f"unknown waveform {s.waveform!r}; use one of {WAVEFORMS}")
                continue
            if not isinstance(s.label, str):
                chk.add(where + ("label",), f"must be a string, got {s.label!r}")
            if s.waveform == "sine":
                if not _is_number(s.period) or not (s.period > 0 and math.isfinite(s.period)):
                    chk.add(where + ("period",), f"a sine step needs a period > 0 (s), got {s.period!r}")
                elif s.quasi_static:
                    chk.add(where + ("duration",), "a sine step needs a finite duration (s)")
                elif s.increments < 4 * s.duration / s.period - 1e-9:
                    chk.add(where + ("increments",),
                            f"{s.increments} increments sample {s.duration / s.period:g} periods; "
                            f"a sine step needs at least 4 per period "
                            f"({math.ceil(4 * s.duration / s.period)})")
            elif s.period is not None:
                chk.add(where + ("period",), "period is only used with waveform = 'sine'")
            if not (_is_number(s.growth) and 0 < s.growth < math.inf):
                chk.add(where + ("growth",), f"must be a number > 0, got {s.growth!r}")
            elif s.growth != 1 and s.quasi_static:
                chk.add(where + ("growth",), "graded increments need a finite duration")

    def _add_step_error(self, chk, exc, index=None):
        """Report a LoadError at the scene key it names (its ``step`` and ``key``, or ``index``)."""
        msg = str(exc)
        if index is None:
            index = exc.step
        key = exc.key
        path = ("steps",) if index is None else ("steps", index) + ((key,) if key else ())
        if index is not None and key in ("F", "P") and set(exc.keys) == {"F", "P"}:
            # a component prescribed in both matrices or in neither: point at the other one too
            other = chk.line_of(("steps", index, "P" if key == "F" else "F"))
            if other is not None and other != chk.line_of(path):
                msg += f" ({'P' if key == 'F' else 'F'} is on line {other})"
        chk.add(path, msg)

    # ---- the microstructure -------------------------------------------------------------------

    def build_rve(self):
        """The RVE (built once and cached). Raises SceneError naming the rve key at fault."""
        if self._rve_cache is None:
            chk = self._checker or _Checker(file=self.path)
            if isinstance(self.rve, dict):
                self.rve = _check_rve(self.rve, chk)
                chk.check()
            self._build_rve(chk)
            chk.check()
        return self._rve_cache

    def _build_rve(self, chk):
        if self._rve_cache is not None:
            return self._rve_cache
        if not isinstance(self.rve, dict):
            self._rve_cache = self.rve
            return self.rve
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                rve = _make_rve(self._realisation_spec(), self.path)
            self.build_warnings = [str(w.message) for w in caught]
        except (ValueError, RuntimeError, OSError, KeyError) as exc:
            chk.add(("rve", _rve_error_key(self.rve, exc)), str(exc).strip("'\""))
            return None
        if "voxelisation" in self.rve and len(self.materials) >= 2:
            try:
                self.voxelisation = choose_voxelisation(rve, self.materials[0], self.materials[1],
                                                        self.rve["voxelisation"], gap_bound=self._gap_bound(rve))
            except ValueError as exc:
                chk.add(("rve", "voxelisation"), str(exc))
                return None
            rve, self._partial_volume = voxelised(rve, self.voxelisation[0])
            if self._partial_volume is not None:
                # the solver's particles are the fully covered voxels: the centre-sampled map's
                # warning of gaps under a voxel no longer applies to them
                self.build_warnings = [str(w.message) for w in caught if not issubclass(w.category, UnresolvedGapWarning)]
        self._rve_cache = rve
        return rve

    def _gap_bound(self, rve):
        """A random rve's guaranteed surface gap ``min_gap * r`` (m): every realisation of an ensemble
        then gets the same voxelisation, whatever its own closest pair."""
        if self.rve.get("kind") != "random" or len(rve.radii) == 0:
            return None
        return float(self.rve["min_gap"]) * float(np.min(rve.radii))

    def phase_materials(self, every_bin=False):
        """The material of every phase id of the built RVE: the scene's materials, plus the interface
        bins of a partial-volume voxelisation (ids 2 and up, mixed from matrix and particle). Bins
        above the largest id of the built map are left out (solve refuses materials no voxel uses)
        unless ``every_bin`` (an ensemble's list, the same for every realisation)."""
        rve = self.build_rve()
        if self._partial_volume is None:
            return list(self.materials)
        mats = self._partial_volume.materials(self.materials[0], self.materials[1])
        return mats if every_bin else mats[:int(rve.phase.max()) + 1]

    def _realisation_spec(self, seed=None):
        """The rve spec of one realisation: an ensemble's rve with ``seed`` (default: its first)."""
        if self.ensemble is None or not isinstance(self.rve, dict):
            return self.rve
        return dict(self.rve, seed=self.ensemble_seeds[0] if seed is None else int(seed))

    # ---- ensembles --------------------------------------------------------------------------

    @property
    def ensemble_seeds(self):
        """The seeds of the ensemble's realisations, in order (``[]`` for a single-run scene): the
        table's ``seeds``, else :func:`fftmre.ensemble.default_seeds` (``realisations``, ``base_seed``)."""
        if self.ensemble is None:
            return []
        if self.ensemble.get("seeds") is not None:
            return [int(s) for s in self.ensemble["seeds"]]
        from .ensemble import default_seeds

        return default_seeds(self.ensemble["realisations"], self.ensemble.get("base_seed", 0))

    def realisation_generator(self):
        """The picklable generator ``generator(seed=s) -> RVE`` of an ensemble's random rve: a
        partial of :func:`random_realisation` with the rve's n, particles, volume_fraction, min_gap,
        size (m), polydispersity and the voxelisation decided for the ensemble (the same for every
        realisation); what :func:`fftmre.ensemble` calls on the workers."""
        import functools

        if self.ensemble is None:
            raise SceneError([("ensemble", None, "this scene has no [ensemble] table")], self.path)
        self.build_rve()  # checks the spec and decides the voxelisation of every realisation
        spec = self.rve
        n = tuple(spec["n"]) if isinstance(spec["n"], list) else spec["n"]
        return functools.partial(random_realisation, n, int(spec["particles"]), float(spec["volume_fraction"]),
                                 min_gap=float(spec["min_gap"]), size=float(spec["size"]),
                                 polydispersity=float(spec["polydispersity"]),
                                 voxelisation=self.voxelisation[0] if self.voxelisation else "centre")

    def run_ensemble(self, out=None, *, executor=None, workers=None, threads_per_worker=None, retry_failed=False,
                     on_result=None, echo=print, checkpoint_every=CHECKPOINT_EVERY, **options):
        """Run every realisation of an ensemble scene with :func:`fftmre.ensemble`; returns its
        :class:`fftmre.EnsembleResult`.

        out : the ensemble HDF5 file; realisations already stored in it are skipped (rerunning
            resumes), a file of another ensemble is refused. The scene's TOML text is stored in its
            ``scene`` attribute.
        executor, workers, threads_per_worker : override the table's ``scheduler``, ``workers`` and
            ``threads_per_worker`` (see :func:`fftmre.ensemble`); ``executor`` may be a Dask Client,
            a cluster or a scheduler address.
        retry_failed : also rerun stored realisations that failed or crashed.
        on_result : callable(Realisation) after each realisation is written.
        echo : callable for the start-of-run report; None for silence.
        checkpoint_every : wall seconds between checkpoints of a running realisation (default
            300; 0: every increment; None: none); see :func:`fftmre.ensemble`.
        options : override [solver] options (not ``threads``: use ``threads_per_worker``).
        """
        from .ensemble import ensemble as run_ensemble

        if self.ensemble is None:
            raise SceneError([("ensemble", None, "this scene has no [ensemble] table; run it with Scene.run")],
                             self.path)
        physics = self.active_physics()
        table = self.ensemble
        if executor is None and workers is None:
            executor = table.get("scheduler")
        if workers is None and executor is None:
            workers = table.get("workers")
        if threads_per_worker is None:
            threads_per_worker = table.get("threads_per_worker")
        if echo:
            echo(self.summary())
            if (workers, executor) != (table.get("workers"), table.get("scheduler")):
                echo(f"  this run: {workers} local worker process(es)" if executor is None
                     else f"  this run: on {executor}")
            for w in getattr(self, "build_warnings", []):
                echo(f"  warning: {w}")
            echo(physics.report())
        result = run_ensemble(self.realisation_generator(), self.solver_materials(physics, every_bin=True),
                              self.solver_steps(physics),
                              seeds=self.ensemble_seeds, executor=executor, out=out,
                              solve_options=self.solve_options(**options), threads_per_worker=threads_per_worker,
                              workers=workers, retry_failed=retry_failed, on_result=on_result,
                              checkpoint_every=checkpoint_every)
        if out is not None and isinstance(self.rve, dict):
            import h5py

            with h5py.File(out, "a") as f:  # what `fftmre info FILE --scene` prints
                f.attrs["scene"] = self.to_toml()
                f.attrs["scene_name"] = self.name
                f.attrs["scene_path"] = str(self.path or "")
        return result

    # ---- physics ----------------------------------------------------------------------------

    def phase_names(self):
        return [m.name or (PHASE_NAMES[i] if i < len(PHASE_NAMES) else f"phase {i}")
                for i, m in enumerate(self.phase_materials())]

    def active_physics(self):
        """Decide which effects this scene needs; returns :class:`ActivePhysics`.

        - magnetic solve only if some step applies a non-zero field (H, B or b);
        - viscous update only in phases with mu_v > 0, and only if some step has a finite duration
          (quasi-static steps, ``duration = inf``, see a fully relaxed branch);
        - pressure only for incompressible phases (``kappa`` not given).
        Only phases present in the RVE count.
        """
        rve = self.build_rve()
        present = [int(i) for i in np.unique(rve.phase)]
        names = self.phase_names()
        mats = self.phase_materials()
        fields = [s.magnetic for s in self.steps if s.magnetic is not None]
        applied = [f for f in fields if np.any(np.asarray(f[1], float) != 0.0)]
        magnetizable = tuple(names[i] for i in present if mats[i].magnetizable)
        viscous_ph = tuple(names[i] for i in present if mats[i].viscous)
        finite = [i + 1 for i, s in enumerate(self.steps) if not s.quasi_static]
        pressure = tuple(names[i] for i in present if mats[i].incompressible)
        magnetic = bool(applied)
        viscous = bool(viscous_ph) and bool(finite)
        reasons = {}
        if magnetic:
            kinds = sorted({f[0] for f in applied})
            extra = "" if magnetizable else "; no phase is magnetizable (chi = 0), only the vacuum field acts"
            reasons["magnetic"] = f"on: field applied ({', '.join(kinds)}){extra}"
        else:
            why = "zero field" if fields else "no field applied (no H, B or b in the steps)"
            reasons["magnetic"] = f"off: {why}" + (f"; chi set to 0 in {', '.join(magnetizable)} for this run"
                                                     if magnetizable else "")
        if viscous:
            mu_v = ", ".join(f"{names[i]} (mu_v = {mats[i].mu_v:g} Pa)" for i in present if mats[i].viscous)
            reasons["viscous"] = f"on in {mu_v}"
        elif viscous_ph:
            reasons["viscous"] = (f"off: every step is quasi-static (duration = inf), the branch of "
                                  f"{', '.join(viscous_ph)} is fully relaxed; mu_v set to 0 for this run")
        else:
            reasons["viscous"] = "off: no phase has mu_v > 0"
        if pressure:
            reasons["pressure"] = f"on in {', '.join(pressure)} (incompressible)"
        else:
            reasons["pressure"] = "off: every phase is compressible"
        return ActivePhysics(magnetic=magnetic, viscous=viscous, viscous_phases=viscous_ph if viscous else (),
                             pressure_phases=pressure, magnetizable_phases=magnetizable, reasons=reasons)

    def default_warnings(self, present=None):
        """One warning per phase of the RVE (ids ``present``, default: all) whose material the scene
        does not give and which therefore takes the paper's (its moduli and contrast named)."""
        present = set(int(i) for i in (present if present is not None else range(len(self.materials))))
        out = []
        for i in getattr(self, "default_phases", []):
            if i not in present or i >= len(self.materials):
                continue
            nm = PHASE_NAMES[i]
            m = self.materials[i]
            what = _describe_material(m)
            if i > 0:
                what += f"; contrast {m.mu / self.materials[0].mu:.4g} over the matrix"
            keys = "contrast = ... or mu = ..." if i > 0 else "mu, mu_v, tau_v"
            out.append(f"no [materials.{nm}]: phase {i} falls back to the paper's {nm} ({what}); set it with "
                       f"[materials.{nm}] {keys} (an empty table keeps these values)")
        return out

    def materials_report(self, physics=None):
        """Human-readable table of the materials the run uses: per phase its moduli, which phases are
        incompressible, viscous or magnetic, the particle/matrix contrast, and the phases that fall
        back to the paper's material."""
        rve = self.build_rve()
        fr = rve.phase_fractions
        names = self.phase_names()
        physics = physics or self.active_physics()
        rows = ["  materials:"]
        mats = self.phase_materials()
        width = max(len(names[i]) for i in fr)
        for i in fr:
            m = mats[i]
            tag = "  (default)" if i in getattr(self, "default_phases", []) else ""
            off = []
            if m.viscous and not physics.viscous:
                off.append("viscous branch off for this run")
            if m.magnetizable and not physics.magnetic:
                off.append("chi off for this run")
            rows.append(f"    {names[i]:<{width}}  phase {i}, {fr[i]:.3f} of the cell: {_describe_material(m)}"
                        + (f" ({'; '.join(off)})" if off else "") + tag)
        if 0 in fr and len(fr) > 1:
            mu0 = mats[0].mu
            rows.append("    contrast (shear modulus over the matrix's): "
                        + ", ".join(f"{names[i]} {mats[i].mu / mu0:.4g}" for i in fr if i != 0))
        for label, test in (("incompressible", lambda m: m.incompressible), ("viscous", lambda m: m.viscous),
                            ("magnetizable", lambda m: m.magnetizable)):
            which = [names[i] for i in fr if test(mats[i])]
            rows.append(f"    {label + ':':<16}{', '.join(which) if which else 'none'}")
        return "\n".join(rows)

    def solver_materials(self, physics=None, every_bin=False):
        """Materials as passed to solve: effects the scene does not need switched off (``every_bin``:
        see :meth:`phase_materials`)."""
        physics = physics or self.active_physics()
        out = []
        for m in self.phase_materials(every_bin):
            changes = {}
            if not physics.viscous and m.mu_v > 0:
                changes["mu_v"] = 0.0
            if not physics.magnetic and m.chi > 0:
                changes["chi"] = 0.0
            out.append(m.with_(**changes) if changes else m)
        return out

    def _quasi_static_duration(self, physics):
        if not physics.viscous:
            return 1.0
        times = [m.tau_v / m.mu_v for m in self.materials if m.viscous]
        return QUASI_STATIC_FACTOR * max(times)

    def schedule(self, physics=None):
        """One dict per scene step: step, label, waveform, t_start, t_end, first/last increment."""
        physics = physics or self.active_physics()
        qs = self._quasi_static_duration(physics)
        rows, t, k = [], 0.0, 0
        for i, s in enumerate(self.steps):
            d = qs if s.quasi_static else float(s.duration)
            rows.append({"step": i + 1, "label": s.label or "", "waveform": s.waveform,
                         "quasi_static": bool(s.quasi_static), "t_start": t, "t_end": t + d,
                         "first_increment": k + 1, "last_increment": k + s.increments,
                         "increments": s.increments})
            t += d
            k += s.increments
        return rows

    @property
    def total_increments(self):
        return sum(s.increments for s in self.steps)

    def solver_steps(self, physics=None):
        """Plain Steps as passed to solve: quasi-static durations resolved, sine and graded steps
        sampled increment by increment, zero magnetic loads dropped when the magnetic solve is off."""
        physics = physics or self.active_physics()
        qs = self._quasi_static_duration(physics)
        out, origin = [], []
        known_F, known_P = np.eye(3), np.zeros((3, 3))
        known_mag = None
        for i, s in enumerate(self.steps):
            origin += [i] * (len(out) - len(origin))
            _validate_step(s, i + 1)
            dur = qs if s.quasi_static else float(s.duration)
            mag = s.magnetic if physics.magnetic else None
            given = s.F_given
            end_F = np.where(given, s.F_value, np.nan)
            end_P = np.where(~given, s.P_value, np.nan)
            if s.waveform == "linear" and s.growth == 1:
                kw = {mag[0]: np.asarray(mag[1], float).tolist()} if mag is not None else {}
                out.append(Step(F=_with_free(end_F), P=_with_free(end_P), duration=dur,
                                increments=s.increments, **kw))
                known_F, known_P = end_F, end_P
                known_mag = mag if mag is not None else known_mag
                continue
            # sampled increment by increment from the start values of the prescribed components
            why = "a sine about its start value" if s.waveform == "sine" else "a graded (growth != 1) path"
            F0 = np.where(given, known_F, np.nan)
            P0 = np.where(~given, known_P, np.nan)
            for name, start, mask in (("F", F0, given), ("P", P0, ~given)):
                bad = np.argwhere(mask & np.isnan(start))
                if bad.size:
                    a, b = bad[0] + 1
                    raise SceneError([(_key_name(("steps", i, name)), self._line(("steps", i, name)),
                                       f"{name}{a}{b} is free at the end of step {i}, so {why} is undefined; "
                                       f"prescribe {name}{a}{b} in step {i}")], self.path)
            m0 = None
            if mag is not None:
                if known_mag is not None and known_mag[0] != mag[0]:
                    raise SceneError([(_key_name(("steps", i, mag[0])), self._line(("steps", i, mag[0])),
                                       f"a sine or graded step must keep the magnetic control of the step "
                                       f"before ({known_mag[0]})")], self.path)
                m0 = np.asarray(known_mag[1], float) if known_mag is not None else np.zeros(3)
            times = _increment_ends(dur, s.increments, s.growth)
            if s.waveform == "sine":
                weight = [math.sin(2.0 * math.pi * tk / s.period) for tk in times]
            else:
                weight = [tk / dur for tk in times]
            previous = 0.0
            for tk, w in zip(times, weight):
                kw = {mag[0]: (m0 + (mag[1] - m0) * w).tolist()} if mag is not None else {}
                out.append(Step(F=_with_free(F0 + (end_F - F0) * w), P=_with_free(P0 + (end_P - P0) * w),
                                duration=tk - previous, increments=1, **kw))
                previous = tk
            w = weight[-1]
            known_F, known_P = F0 + (end_F - F0) * w, P0 + (end_P - P0) * w
            if mag is not None:
                known_mag = (mag[0], m0 + (mag[1] - m0) * w)
        origin += [len(self.steps) - 1] * (len(out) - len(origin))
        self._step_origin = origin
        return out

    def _line(self, path):
        return self._checker.line_of(path) if self._checker else None

    def solve_options(self, **overrides):
        """The [solver] options merged with ``overrides``."""
        opts = dict(self.solver)
        opts.update(overrides)
        return opts

    # ---- running ------------------------------------------------------------------------------

    def run(self, out=None, *, resume=False, overwrite=False, echo=print, progress=None, **options):
        """Solve the scene; with ``out``, write the HDF5 result (and XDMF sidecar) as it goes.

        resume : continue ``out`` from its last checkpoint (a fresh run if it has none).
        overwrite : replace an existing ``out`` (otherwise an existing file is an error).
        echo : callable for the start-of-run report (scene, active physics); None for silence.
        progress : callable(result, k, n_total) after every increment; if it has a method
            start(k, n_total), that is called once before the first increment k of this run.
        options : override [solver] options.
        Returns the Result; raises ConvergenceError (results kept in ``out``) when the solve stops.
        """
        return run_scene(self, out, resume=resume, overwrite=overwrite, echo=echo, progress=progress,
                         **options)

    def summary(self):
        """Short description of the scene (name, grid, phases, steps)."""
        rve = self.build_rve()
        spec = self.rve if isinstance(self.rve, dict) else {"kind": "RVE object"}
        fr = rve.phase_fractions
        names = self.phase_names()
        phases = ", ".join(f"{names[i] if i < len(names) else i} {f:.3f}" for i, f in fr.items())
        kind = spec.get("kind")
        what = {"lattice": f"{spec.get('lattice', '')} lattice", "random": f"{spec.get('particles')} random spheres",
                "chain": f"chain of {spec.get('particles')} spheres, tilt {spec.get('tilt_deg')} deg"}.get(kind, kind)
        lines = [f"scene: {self.name or '(unnamed)'}" + (f" ({self.path})" if self.path else ""),
                 f"  rve: {what}, {'x'.join(map(str, rve.shape))} voxels, volume fractions: {phases}"]
        if self.voxelisation is not None:
            lines.append(f"  voxels: {self.voxelisation[1]}")
        if self.ensemble is not None:
            seeds = self.ensemble_seeds
            shown = ", ".join(map(str, seeds[:3])) + (", ..." if len(seeds) > 3 else "")
            where = (f"on the Dask scheduler {self.ensemble['scheduler']}" if self.ensemble.get("scheduler")
                     else f"{self.ensemble['workers']} local worker process(es)" if self.ensemble.get("workers")
                     else "local worker processes, one per core")
            lines[-1] += f" (the realisation of seed {seeds[0]})"
            lines.append(f"  ensemble: {len(seeds)} realisations, seeds {shown}; {where}")
        lines.append(f"  load: {len(self.steps)} step(s), {self.total_increments} increments")
        for i, s in enumerate(self.steps, 1):
            dur = "quasi-static" if s.quasi_static else f"{float(s.duration):g} s"
            extra = f", sine period {s.period:g} s" if s.waveform == "sine" else ""
            extra += f", increments growing x{s.growth:g}" if s.growth != 1 else ""
            mag = f", {s.magnetic[0]} = {np.asarray(s.magnetic[1]).tolist()}" if s.magnetic else ""
            if not s.magnetic and any(t.magnetic for t in self.steps[:i - 1]):
                mag = ", holds the field of the step before"
            lines.append(f"    {i}. {s.label or 'step'}: {dur}, {s.increments} increments{extra}{mag}")
        lines.append(self.materials_report())
        return "\n".join(lines)

    # ---- writing ------------------------------------------------------------------------------

    def to_dict(self):
        """Plain data (TOML-able) of the scene. Needs an rve spec, not an RVE object."""
        if not isinstance(self.rve, dict):
            raise SceneError([("rve", None, "an RVE object cannot be written to a scene file; save its phase "
                                            "map (np.save) and use kind = 'file'")])
        data = {}
        if self.name:
            data["name"] = self.name
        if self.description:
            data["description"] = self.description
        data["rve"] = {k: _plain(v) for k, v in self.rve.items()}
        data["materials"] = {}
        base = paper_materials()
        for i, m in enumerate(self.materials):
            nm = PHASE_NAMES[i]
            ref = base[i]
            diff = {}
            for f in dataclasses.fields(Material):
                v, r = getattr(m, f.name), getattr(ref, f.name)
                if v != r:
                    # the viscosity under its documented name
                    key = "eta_v" if f.name == "tau_v" else f.name
                    diff[key] = "incompressible" if (f.name == "kappa" and v is None) else _plain(v)
            data["materials"][nm] = diff
        data["steps"] = []
        for s in self.steps:
            d = {"F": _plain_matrix(s.F), "P": _plain_matrix(s.P)}
            if s.label:
                d["label"] = s.label
            d["duration"] = float(s.duration)
            d["increments"] = int(s.increments)
            for k in ("H", "B", "b"):
                if getattr(s, k) is not None:
                    d[k] = [float(x) for x in getattr(s, k)]
            if s.waveform != "linear":
                d["waveform"] = s.waveform
                d["period"] = float(s.period)
            if s.growth != 1:
                d["growth"] = float(s.growth)
            data["steps"].append({k: v for k, v in d.items() if v is not None})
        if self.solver:
            data["solver"] = {k: _plain(v) for k, v in self.solver.items()}
        if self.output:
            data["output"] = {k: _plain(v) for k, v in self.output.items()}
        if self.ensemble is not None:
            data["ensemble"] = {k: _plain(v) for k, v in self.ensemble.items() if v is not None}
        return data

    def to_toml(self):
        """The scene as TOML text (what ``fftmre validate`` / ``fftmre run`` read)."""
        data = self.to_dict()
        out = []
        if "name" in data:
            out.append(f"name = {_toml(data['name'])}")
        if "description" in data:
            out.append("description = '''\n" + data["description"].strip() + "\n'''")
        out.append("")
        out.append("[rve]")
        for k, v in data["rve"].items():
            out.append(f"{k} = {_toml(v)}")
        for nm, d in data["materials"].items():
            out.append("")
            out.append(f"[materials.{nm}]" + ("  # paper Table 1 values" if not d else ""))
            for k, v in d.items():
                out.append(f"{k} = {_toml(v)}")
        for d in data["steps"]:
            out.append("")
            out.append("[[steps]]")
            for k, v in d.items():
                if k in ("F", "P"):
                    pad = " " * (len(k) + 4)
                    rows = [_toml(r) for r in v]
                    out.append(f"{k} = [" + f",\n{pad}".join(rows) + "]")
                else:
                    out.append(f"{k} = {_toml(v)}")
        for sec in ("solver", "output", "ensemble"):
            if sec in data:
                out.append("")
                out.append(f"[{sec}]")
                for k, v in data[sec].items():
                    out.append(f"{k} = {_toml(v)}")
        return "\n".join(out) + "\n"

    def digest(self):
        """A hash of what determines the solution: RVE, materials, load and the solver options that
        change the discrete problem (``fftmre.options.ANSWER_OPTIONS``; not tolerances, iteration
        limits, preconditioner choices or threads, which a resumed run may change)."""
        h = hashlib.sha256()
        if isinstance(self.rve, dict):
            h.update(json.dumps({k: _plain(v) for k, v in self.rve.items()}, sort_keys=True).encode())
        else:
            h.update(np.ascontiguousarray(self.rve.phase).tobytes())
        h.update(repr([dataclasses.astuple(m) for m in self.materials]).encode())
        for s in self.steps:
            h.update(repr((_plain_matrix(s.F), _plain_matrix(s.P), float(s.duration), int(s.increments),
                           s.H, s.B, s.b, s.waveform, s.period, s.growth)).encode())
        opts = {k: _plain(v) for k, v in self.solver.items() if k not in NUMERICAL_CONTROLS}
        h.update(json.dumps(opts, sort_keys=True, default=str).encode())
        if self.ensemble is not None:  # the realisations; not where or how many at a time they run
            h.update(json.dumps({"ensemble_seeds": self.ensemble_seeds}).encode())
        return h.hexdigest()

    def with_(self, **changes):
        """A copy with some attributes changed (the RVE is rebuilt)."""
        new = dataclasses.replace(self, **changes)
        new.rve = copy.deepcopy(new.rve) if isinstance(new.rve, dict) else new.rve
        if "materials" not in changes:
            new.default_phases = list(getattr(self, "default_phases", []))
        return new


def load_scene(source, *, overrides=None):
    """Read a scene from a TOML file (path) or TOML text; raises SceneError before any solve.

    overrides : {"dotted.key": value} applied on top of the file, e.g. {"rve.n": 16,
        "steps[1].increments": 4}; values may be TOML text ("[1, 2, 3]").
    """
    file = None
    one_line = isinstance(source, str) and "\n" not in source
    if isinstance(source, os.PathLike) or (one_line and (source.strip().lower().endswith(".toml")
                                                         or Path(source).is_file())):
        file = Path(source)
        try:
            raw = file.read_bytes()
        except OSError as exc:
            raise SceneError([(None, None, f"cannot read the scene file: {exc.strerror or exc}")], file) from None
        text = _scene_text(raw, file)
    else:
        text = str(source)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        m = re.search(r"line (\d+)", str(exc))
        if file is None and one_line and "=" not in text and "[" not in text:  # meant as a file name
            raise SceneError([(None, None, f"no scene file {text.strip()!r} (and not TOML text either); "
                                           "give the path of a .toml scene")]) from None
        raise SceneError([(None, int(m.group(1)) if m else None, f"not valid TOML: {exc}")], file) from None
    overridden = []
    for key, value in (overrides or {}).items():
        path = _parse_override_key(key, file)
        _set_path(data, path, _parse_override_value(value), file)
        overridden.append(path)
    return Scene.from_dict(data, lines=key_lines(text), file=file, source=text, overridden=overridden)


HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def _scene_text(raw, file):
    """The text of a scene file; SceneError for a binary one (e.g. a result file given as the scene)."""
    # HDF5 puts its signature at 0, or after a user block of 512, 1024, 2048, ... bytes
    offsets = [0] + [512 * 2 ** k for k in range(20) if 512 * 2 ** k < len(raw)]
    if any(raw[o:o + 8] == HDF5_SIGNATURE for o in offsets):
        raise SceneError([(None, None, "is an HDF5 file (an fftmre result?), not a TOML scene: `fftmre info FILE` "
                                       "summarizes a result; run and validate read the .toml scene it came from "
                                       "(`fftmre info FILE --scene` prints it)")], file)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SceneError([(None, None, f"not a TOML scene: a binary file (byte {exc.start} is not UTF-8 text); "
                                       "give the scene's .toml file (`fftmre example` prints one)")],
                         file) from None
    if "\0" in text:
        raise SceneError([(None, None, f"not a TOML scene: a binary file (a NUL byte at {text.index(chr(0))}); "
                                       "give the scene's .toml file (`fftmre example` prints one)")], file)
    return text


def _parse_override_key(key, file):
    path = []
    for part in str(key).split("."):
        m = re.fullmatch(r"([A-Za-z0-9_-]+)(?:\[(\d+)\])?", part)
        if not m:
            raise SceneError([(str(key), None, "cannot read this key; write it like rve.n or steps[2].increments")],
                             file)
        path.append(m.group(1))
        if m.group(2) is not None:
            if int(m.group(2)) < 1:
                raise SceneError([(str(key), None, "step numbers start at 1")], file)
            path.append(int(m.group(2)) - 1)
    return tuple(path)


def _parse_override_value(value):
    if not isinstance(value, str):
        return value
    try:
        return tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        return value  # a bare word: a string


def _set_path(data, path, value, file):
    node = data
    for i, p in enumerate(path[:-1]):
        if isinstance(p, int):
            if not isinstance(node, list) or p >= len(node):
                raise SceneError([(_key_name(path), None, f"there is no step {p + 1}")], file)
            node = node[p]
        else:
            if not isinstance(node, dict):
                raise SceneError([(_key_name(path), None, "not a table")], file)
            node = node.setdefault(p, [] if isinstance(path[i + 1], int) else {})
    last = path[-1]
    if isinstance(last, int):
        raise SceneError([(_key_name(path), None, "cannot replace a whole step")], file)
    if not isinstance(node, dict):
        raise SceneError([(_key_name(path), None, "not a table")], file)
    node[last] = value


# --------------------------------------------------------------------------- section checkers


def _did_you_mean(key, allowed):
    """' (did you mean X?)' for a key close to one of ``allowed`` (a typo), else ''."""
    close = difflib.get_close_matches(str(key), [str(a) for a in allowed], n=1)
    return f" (did you mean {close[0]}?)" if close else ""


def _is_number(v):
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _is_int(v):
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _check_rve(spec, chk, ensemble=False):
    where = ("rve",)
    spec = dict(spec)
    kind = spec.get("kind")
    if kind is None:
        chk.add(where + ("kind",), f"missing key kind; one of {', '.join(RVE_KINDS)}")
        return spec
    if kind not in RVE_KINDS:
        hint = f" (for a {kind} lattice write kind = \"lattice\", lattice = \"{kind}\")" if kind in LATTICES else ""
        chk.add(where + ("kind",), f"unknown rve kind {kind!r}; use one of {', '.join(RVE_KINDS)}{hint}")
        return spec
    required, optional = RVE_KINDS[kind]
    if ensemble:  # every realisation draws its spheres from its own seed ([ensemble])
        optional = {k: v for k, v in optional.items() if k != "seed"}
        if "seed" in spec:
            chk.add(where + ("seed",), "an ensemble draws each realisation from its own seed: remove rve.seed "
                                       "and give [ensemble] seeds = [...] or base_seed = ... instead")
            spec.pop("seed")
    allowed = ("kind",) + required + tuple(optional)
    unknown = [k for k in spec if k not in allowed]
    for k in unknown:
        chk.add(where + (k,), f"unknown key for kind = {kind!r}{_did_you_mean(k, allowed)}; "
                              f"allowed: {', '.join(allowed)}")
    for k in required:
        if k not in spec:
            typo = [u for u in unknown if difflib.get_close_matches(u, [k], n=1)]
            seen = ""
            if typo:
                line = chk.line_of(where + (typo[0],))
                seen = f"; {typo[0]}{f' (line {line})' if line else ''} looks like a misspelling of it"
            chk.add(where + (k,), f"missing key {k} (needed by kind = {kind!r}){seen}")
    out = {"kind": kind}
    for k in required + tuple(optional):
        if k not in spec:
            if k in optional:  # a missing required key is reported above; the RVE is never built
                out[k] = copy.deepcopy(optional[k])
            continue
        v = spec[k]
        out[k] = v
        p = where + (k,)
        if k == "volume_fraction":
            if not _is_number(v):
                chk.add(p, f"must be a number, got {v!r}")
            elif not 0.0 < v < 1.0:
                chk.add(p, f"volume fraction must lie between 0 and 1 (exclusive), got {v}")
        elif k == "n":
            ok = (_is_int(v) and v >= 1) or (isinstance(v, list) and len(v) == 3
                                             and all(_is_int(x) and x >= 1 for x in v))
            if not ok:
                chk.add(p, f"must be a positive integer (voxels per edge) or a list of 3, got {v!r}")
        elif k == "lattice":
            if not isinstance(v, str) or v.lower() not in LATTICES:
                chk.add(p, f"unknown lattice {v!r}; use one of {', '.join(LATTICES)}")
            else:
                out[k] = v.lower()
        elif k == "size":
            ok = (_is_number(v) and v > 0 and math.isfinite(v))
            if kind in ("laminate", "file"):
                ok = ok or (isinstance(v, list) and len(v) == 3 and all(_is_number(x) and x > 0 for x in v))
            if not ok:
                chk.add(p, f"must be a positive cell edge (m){' or a list of 3' if kind in ('laminate', 'file') else ''}, "
                           f"got {v!r}")
        elif k == "particles":
            if not (_is_int(v) and v >= 1):
                chk.add(p, f"must be an integer >= 1, got {v!r}")
        elif k in ("min_gap", "polydispersity"):
            if not (_is_number(v) and v >= 0):
                chk.add(p, f"must be a number >= 0, got {v!r}")
        elif k == "gap":
            if not (_is_number(v) and v > 0):
                chk.add(p, f"must be a number > 0 (surface gap over the radius), got {v!r}")
        elif k == "seed":
            if not (_is_int(v) and v >= 0):
                chk.add(p, f"must be an integer >= 0, got {v!r}")
        elif k == "tilt_deg":
            if not (_is_number(v) and math.isfinite(v)):
                chk.add(p, f"must be a number (degrees), got {v!r}")
        elif k in ("axis", "normal"):
            if not (_is_int(v) and v in (0, 1, 2)):
                chk.add(p, f"must be 0, 1 or 2 (x1, x2, x3), got {v!r}")
        elif k == "offset":
            if not (isinstance(v, list) and len(v) == 3 and all(_is_number(x) for x in v)):
                chk.add(p, f"must be a list of 3 numbers (m), got {v!r}")
        elif k in ("path", "dataset"):
            if not isinstance(v, str):
                chk.add(p, f"must be a string, got {v!r}")
        elif k == "voxelisation":
            if v not in VOXELISATIONS:
                chk.add(p, f"unknown voxelisation {v!r}; use one of {', '.join(VOXELISATIONS)} (auto: partial-volume "
                           f"voxels where two particle surfaces are under {RESOLVED_GAP_VOXELS:g} voxels apart)")
    return out


def _rve_error_key(spec, exc):
    msg = str(exc).lower()
    for key, words in (("volume_fraction", ("volume_fraction", "volume fraction", "touching")),
                       ("n", ("grid", "voxel", "n >=")), ("lattice", ("lattice kind",)),
                       ("min_gap", ("min_gap",)), ("gap", ("gap",)), ("particles", ("placed", "particles")),
                       ("path", ("phase map", "file", "no such", "dataset", "unable")), ("tilt_deg", ("tilt",))):
        if key in spec and any(w in msg for w in words):
            return key
    return "kind"


def random_realisation(n, particles, volume_fraction, *, seed, min_gap=0.1, size=1.0, polydispersity=0.0,
                       voxelisation="centre"):
    """One realisation of an ensemble scene's random rve: :func:`fftmre.random_spheres` drawn from
    ``seed``, voxelised as decided for the whole ensemble (``"centre"`` or ``"partial_volume"``,
    :func:`fftmre.microstructure.voxelised`). Module level, so that workers can unpickle it."""
    from .microstructure import random_spheres

    with warnings.catch_warnings():
        if voxelisation == "partial_volume":  # its gaps are not welded: the warning does not apply
            warnings.simplefilter("ignore", UnresolvedGapWarning)
        rve = random_spheres(n, particles, volume_fraction, min_gap=min_gap, seed=seed, size=size,
                             polydispersity=polydispersity)
    return voxelised(rve, voxelisation)[0]


def _make_rve(spec, scene_path=None):
    from . import microstructure as ms

    kind = spec["kind"]
    n = spec.get("n")
    n = tuple(n) if isinstance(n, list) else n
    size = spec.get("size", 1.0)
    if kind == "lattice":
        return ms.lattice(spec["lattice"], spec["volume_fraction"], n, size=size)
    if kind == "single_sphere":
        return ms.single_sphere(spec["volume_fraction"], n, size=size)
    if kind == "random":
        return ms.random_spheres(n, spec["particles"], spec["volume_fraction"], min_gap=spec["min_gap"],
                                 seed=spec["seed"], size=size, polydispersity=spec["polydispersity"])
    if kind == "laminate":
        return ms.laminate(spec["volume_fraction"], n, normal=spec["normal"],
                           size=tuple(size) if isinstance(size, list) else size)
    if kind == "chain":
        return ms.particle_chain(n, spec["particles"], volume_fraction=spec["volume_fraction"],
                                 tilt_deg=spec["tilt_deg"], axis=spec["axis"], gap=spec["gap"], size=size)
    if kind == "bcc_offset":
        return ms.bcc_offset(spec["volume_fraction"], n, offset=tuple(spec["offset"]), size=size)
    if kind == "file":
        return ms.RVE.from_phase_map(_read_phase_map(spec, scene_path),
                                     size=tuple(size) if isinstance(size, list) else size)
    raise ValueError(f"unknown rve kind {kind!r}")


def _read_phase_map(spec, scene_path):
    p = Path(spec["path"]).expanduser()
    if not p.is_absolute() and scene_path:
        p = Path(scene_path).parent / p
    if not p.exists():
        raise ValueError(f"phase map file {str(p)!r} not found")
    if p.suffix == ".npy":
        return np.load(p, allow_pickle=False)
    if p.suffix in (".h5", ".hdf5", ".hdf"):
        import h5py

        with h5py.File(p, "r", locking=False) as f:
            names = [spec["dataset"]] if spec.get("dataset") else ["phase", "rve/phase"]
            for nm in names:
                if nm in f and isinstance(f[nm], h5py.Dataset):
                    return f[nm][()]
            raise ValueError(f"phase map file {str(p)!r} has no dataset {' or '.join(map(repr, names))}")
    raise ValueError(f"phase map file {str(p)!r}: use a .npy or HDF5 (.h5, .hdf5) file")


def _describe_material(m):
    """Moduli of a Material in one line (SI units)."""
    if m.law == "svk":
        parts = [f"Saint-Venant-Kirchhoff, mu = {m.mu:.4g} Pa, K = {m.K:.4g} Pa"]
    else:
        parts = [f"mu = {m.mu:.4g} Pa", "incompressible" if m.kappa is None else f"bulk kappa = {m.kappa:.4g} Pa"]
    if m.viscous:
        parts.append(f"viscous branch mu_v = {m.mu_v:.4g} Pa, viscosity eta_v = {m.tau_v:.4g} Pa s")
    if m.magnetizable:
        parts.append(f"magnetic chi = {m.chi:.4g}, saturation mu0_ms = {m.mu0_ms:.4g} T")
    return ", ".join(parts)


def _materials_from_data(data, chk):
    base = {"paper": paper_materials(True), "paper_unrounded": paper_materials(False)}
    where = ("materials",)
    if not isinstance(data, dict):
        chk.add(where, "must be a table of phases: [materials.matrix], [materials.particle]")
        return _default_materials()
    for nm in data:
        if nm not in PHASE_NAMES:
            chk.add(where + (nm,), f"unknown phase{_did_you_mean(nm, PHASE_NAMES)}; phases are "
                                   f"{', '.join(PHASE_NAMES)} (phase ids 0, 1)")
    out = []
    for i, nm in enumerate(PHASE_NAMES):
        d = data.get(nm, {})
        p = where + (nm,)
        if not isinstance(d, dict):
            chk.add(p, f"must be a table of material parameters, got {d!r}")
            out.append(paper_materials()[i])
            continue
        for k in d:
            if k not in MATERIAL_KEYS:
                chk.add(p + (k,), f"unknown material parameter{_did_you_mean(k, MATERIAL_KEYS)}; "
                                  f"allowed: {', '.join(MATERIAL_KEYS)}")
        b = d.get("base", "paper")
        if b not in base:
            chk.add(p + ("base",), f"unknown base {b!r}; use 'paper' or 'paper_unrounded'")
            b = "paper"
        mat = base[b][i]
        changes = {}
        if "eta_v" in d and "tau_v" in d:
            chk.add(p + ("tau_v",), "give the viscosity once: eta_v (Pa s); tau_v is its former name")
        for k, v in d.items():
            if k in ("base",) or k not in MATERIAL_KEYS:
                continue
            if k == "tau_v" and "eta_v" in d:
                continue
            if k in ("law", "name"):
                if not isinstance(v, str) or (k == "law" and v not in LAWS):
                    chk.add(p + (k,), f"must be one of {LAWS}, got {v!r}" if k == "law" else "must be a string")
                    continue
                changes[k] = v
            elif k == "kappa" and v == "incompressible":
                changes[k] = None
            elif k == "contrast":
                if i == 0:
                    chk.add(p + (k,), "contrast (mu over the matrix's mu) is for the particle phase")
                elif "mu" in d:
                    chk.add(p + (k,), "give either mu or contrast, not both")
                elif not (_is_number(v) and v > 0):
                    chk.add(p + (k,), f"must be a number > 0, got {v!r}")
                else:
                    changes["mu"] = float(v) * (out[0].mu if out else mat.mu)
            elif not _is_number(v):
                alt = ' or "incompressible"' if k == "kappa" else ""
                chk.add(p + (k,), f"must be a number{alt}, got {v!r}")
            elif not math.isfinite(v):
                chk.add(p + (k,), f"must be finite, got {v}")
            else:
                changes[k] = float(v)
        try:
            out.append(mat.with_(**changes))
        except ValueError as exc:  # a MaterialError names the parameter at fault
            msg = str(exc)
            key = getattr(exc, "key", None)
            key = key if key in MATERIAL_KEYS else None
            if key == "mu" and "contrast" in d:
                key = "contrast"
            chk.add(p + ((key,) if key else ()), msg)
            out.append(mat)
    return out


def _steps_from_data(data, chk):
    if data is None:
        chk.add(("steps",), "missing load steps; add at least one [[steps]] table")
        return []
    if not isinstance(data, list):
        chk.add(("steps",), "must be an array of tables: [[steps]]")
        return []
    out = []
    for i, d in enumerate(data):
        p = ("steps", i)
        if not isinstance(d, dict):
            chk.add(p, f"must be a table, got {d!r}")
            continue
        bad = False
        for k in d:
            if k not in STEP_KEYS:
                chk.add(p + (k,), f"unknown key in a step{_did_you_mean(k, STEP_KEYS)}; "
                                  f"allowed: {', '.join(STEP_KEYS)}")
                bad = True
        if "duration" in d and not _is_number(d["duration"]):
            chk.add(p + ("duration",), f"must be a number of seconds (inf: quasi-static), got {d['duration']!r}")
            bad = True
        if "period" in d and not _is_number(d["period"]):
            chk.add(p + ("period",), f"must be a number of seconds, got {d['period']!r}")
            bad = True
        if "growth" in d and not (_is_number(d["growth"]) and 0 < d["growth"] < math.inf):
            chk.add(p + ("growth",), f"must be a number > 0 (ratio of successive increments), got {d['growth']!r}")
            bad = True
        if bad:
            continue
        kw = {k: d[k] for k in STEP_KEYS if k in d}
        if "duration" in kw:
            kw["duration"] = float(kw["duration"])
        out.append(SceneStep(**kw))
    return out


def _check_solver(opts, chk):
    """The [solver] table checked by fftmre.options, the option (its TOML key) named in each problem."""
    out = {}
    for k, v in opts.items():
        p = ("solver", k)
        if k in MANAGED_OPTIONS:
            chk.add(p, "is set by the scene layer (see [output]); remove it")
            continue
        if k not in OPTIONS:
            chk.add(p, f"unknown solver option; fftmre.solve accepts "
                       f"{', '.join(n for n in OPTIONS if n not in MANAGED_OPTIONS)}")
            continue
        try:
            check_option(k, v)
        except OptionError as exc:
            chk.add(p, exc.requirement)
        out[k] = v
    return out


def _check_output(opts, chk, ensemble=False):
    # an ensemble stores the histories of every realisation, no fields and no restart data
    out = {} if ensemble else {"fields": "all", "every": 0, "checkpoint_every": 1}
    for k, v in opts.items():
        p = ("output", k)
        if ensemble and k in SINGLE_RUN_OUTPUT_KEYS:
            chk.add(p, "an ensemble stores the histories of every realisation, not fields or restart data "
                       "(it resumes realisation by realisation): remove it, or the [ensemble] table")
            continue
        if k not in OUTPUT_KEYS:
            chk.add(p, f"unknown output option{_did_you_mean(k, OUTPUT_KEYS)}; allowed: {', '.join(OUTPUT_KEYS)}")
            continue
        if k == "fields":
            if v == "all":
                pass
            elif not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                chk.add(p, f"must be \"all\" or a list of field names, got {v!r}")
            else:
                bad = [x for x in v if x not in FIELD_NAMES]
                if bad:
                    chk.add(p, f"unknown field {bad[0]!r}; fields are {', '.join(FIELD_NAMES)}")
        elif k in ("every", "checkpoint_every"):
            if not (_is_int(v) and v >= 0):
                chk.add(p, f"must be an integer >= 0 (0: {'final state only' if k == 'every' else 'never'}), "
                           f"got {v!r}")
        elif k == "file" and not isinstance(v, str):
            chk.add(p, f"must be a file name, got {v!r}")
        out[k] = v
    return out


def _check_ensemble(spec, rve, solver, output, chk):
    """The [ensemble] table checked (every problem named by its key) and normalised."""
    where = ("ensemble",)
    if not isinstance(spec, dict):
        chk.add(where, f"must be a table: [ensemble], got {spec!r}")
        return None
    out = {}
    for k in spec:
        if k not in ENSEMBLE_KEYS:
            chk.add(where + (k,), f"unknown key{_did_you_mean(k, ENSEMBLE_KEYS)}; allowed: {', '.join(ENSEMBLE_KEYS)}")
    k_given = spec.get("realisations")
    if "realisations" in spec:
        if not (_is_int(k_given) and k_given >= 1):
            chk.add(where + ("realisations",), f"must be an integer >= 1 (the number of realisations), got {k_given!r}")
            k_given = None
        else:
            out["realisations"] = int(k_given)
    seeds = spec.get("seeds")
    if "seeds" in spec:
        p = where + ("seeds",)
        if not isinstance(seeds, list) or not seeds:
            chk.add(p, f"must be a non-empty list of integers >= 0, one per realisation, got {seeds!r}")
        elif not all(_is_int(x) and 0 <= x < 2 ** 63 for x in seeds):
            bad = next(x for x in seeds if not (_is_int(x) and 0 <= x < 2 ** 63))
            chk.add(p, f"every seed must be an integer in [0, 2^63), got {bad!r}")
        elif len(set(seeds)) != len(seeds):
            dup = sorted({x for x in seeds if seeds.count(x) > 1})
            chk.add(p, f"seeds must be distinct (a repeated seed is the same realisation twice), repeated: "
                       f"{', '.join(map(str, dup))}")
        elif k_given is not None and len(seeds) != k_given:
            chk.add(p, f"{len(seeds)} seeds for realisations = {k_given}; give one seed per realisation "
                       "(or leave out realisations)")
        else:
            out["seeds"] = [int(x) for x in seeds]
            out["realisations"] = len(seeds)
        if "base_seed" in spec:
            chk.add(where + ("base_seed",), "give seeds or base_seed, not both")
    elif "realisations" not in spec:
        chk.add(where + ("realisations",), "missing key realisations (the number of realisations, >= 1), or a "
                                           "list of seeds")
    if "base_seed" in spec and "seeds" not in spec:
        v = spec["base_seed"]
        if not (_is_int(v) and v >= 0):
            chk.add(where + ("base_seed",), f"must be an integer >= 0, got {v!r}")
        else:
            out["base_seed"] = int(v)
    for k in ("workers", "threads_per_worker"):
        if k in spec:
            v = spec[k]
            if not (_is_int(v) and v >= 1):
                chk.add(where + (k,), f"must be an integer >= 1, got {v!r}")
            else:
                out[k] = int(v)
    if "scheduler" in spec:
        v = spec["scheduler"]
        if not (isinstance(v, str) and v.strip()):
            chk.add(where + ("scheduler",), f"must be the address of a Dask scheduler, e.g. \"tcp://host:8786\", "
                                            f"got {v!r}")
        elif "workers" in spec:
            chk.add(where + ("workers",), "workers is the size of the local pool; with a scheduler the Dask "
                                          "workers run the realisations: give one of workers, scheduler")
        else:
            out["scheduler"] = v.strip()
    kind = rve.get("kind") if isinstance(rve, dict) else None
    if kind != "random":
        what = f"kind = {kind!r}" if isinstance(rve, dict) else "a ready RVE object"
        chk.add(("rve", "kind") if isinstance(rve, dict) else ("rve",),
                f"an [ensemble] needs a random microstructure (kind = \"random\"), whose realisations differ "
                f"by their seed; this [rve] is {what}, the same in every realisation")
    if isinstance(solver, dict) and "threads" in solver:
        chk.add(("solver", "threads"), "in an ensemble every solve gets [ensemble] threads_per_worker threads: "
                                      "remove solver.threads")
    return out


# ------------------------------------------------------------------------------- TOML writing


def _increment_ends(duration, n, growth):
    """End times of n increments covering duration, each ``growth`` times the one before."""
    if growth == 1:
        return [duration * k / n for k in range(1, n + 1)]
    d0 = duration * (growth - 1.0) / (growth ** n - 1.0)
    ends, t = [], 0.0
    for k in range(n):
        t += d0 * growth ** k
        ends.append(t)
    ends[-1] = duration
    return ends


def graded_growth(duration, first, n):
    """The growth ratio for which n increments starting with ``first`` cover ``duration`` (>= 1)."""
    if n <= 1 or first * n >= duration:
        return 1.0
    lo, hi = 1.0, 2.0
    while first * (hi ** n - 1.0) / (hi - 1.0) < duration:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if first * (mid ** n - 1.0) / (mid - 1.0) < duration:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _with_free(arr):
    return [["x" if np.isnan(v) else float(v) for v in row] for row in np.asarray(arr, float)]


def _plain(v):
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.floating,)):
        return float(v)
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_plain(x) for x in v]
    return v


def _plain_matrix(m):
    if m is None:
        return None
    return [["x" if (isinstance(v, str) and v in FREE_MARKS) or v is None else _plain(v) for v in row]
            for row in m]


def _toml(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} to TOML")
