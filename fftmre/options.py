"""Every option of :func:`fftmre.solve` in one table, and the one check of them all.

The options fall into four groups, each a frozen dataclass whose fields carry the option's
default, what values it allows and whether it changes the answer:

- :class:`Formulation`: which discrete problem is solved (scheme, constraint, time integration,
  controlled stress measure, pressure filter). Changing one of these changes the solution.
- :class:`Newton`: the nonlinear iteration and the stepping (tolerances, iteration and cut-back
  bounds, augmentation modulus, coupling of mechanics and magnetics).
- :class:`Krylov`: the linear solves and their preconditioner.
- :class:`Run`: threads, FFT library, logging, callbacks, restart, wall-clock budget, fields kept.

``changes_answer`` is True for an option that changes the discrete problem whose solution is
computed; it is False for one that changes only how it is reached (how close: tolerances; with
what effort: iteration bounds, preconditioner, coupling; with which round-off: threads, FFT
plans) or what is reported. A result computed with other values of the latter solves the same
problem to within the tolerances, so a scene file (:meth:`fftmre.Scene.digest`) or an ensemble
file (:func:`fftmre.ensemble`) may be resumed with other values of them, e.g. a larger
``max_krylov`` after a realisation stopped at its bound.

:func:`validate_options` is what :func:`fftmre.solve`, scenes (their ``[solver]`` table) and
ensembles (their ``solve_options``) call before any solving; a bad value raises
:class:`OptionError` naming the option, the value and what is allowed.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

import numpy as np

__all__ = ["OptionError", "UnknownOptionError", "Formulation", "Newton", "Krylov", "Run", "SolverOptions",
           "Option", "OPTIONS", "ANSWER_OPTIONS", "CONTROL_OPTIONS", "SCENE_MANAGED", "validate_options",
           "check_option", "defaults"]


class OptionError(ValueError):
    """A solver option with a value it does not allow.

    Attributes
    ----------
    option : str   the keyword of :func:`fftmre.solve` (the key of a scene's [solver] table)
    value          the value given
    allowed : str  what the option allows, e.g. "must be a finite number > 0"
    """

    def __init__(self, option, value, allowed, doc=""):
        self.option = option
        self.value = value
        self.allowed = allowed
        super().__init__(f"{option} {self.requirement}" + (f" ({option}: {doc})" if doc else ""))

    @property
    def requirement(self):
        """What is allowed and what was given, without the option's name (for a scene's key)."""
        return f"{self.allowed}, got {self.value!r}"


class UnknownOptionError(OptionError):
    """A name that is not an option of :func:`fftmre.solve` (a misspelt keyword)."""

    def __init__(self, option, value):
        names = ", ".join(OPTIONS)
        super().__init__(option, value, f"is not an option of fftmre.solve; the options are {names}")
        self.args = (f"unknown solver option {option!r}; the options of fftmre.solve are {names}",)

    @property
    def requirement(self):
        return self.allowed


# ---------------------------------------------------------------------------------- value kinds


class _Invalid(Exception):
    pass


def _is_real(v):
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def _is_bool(v):
    return isinstance(v, (bool, np.bool_))


class _Choice:
    """One of a few values, matched by value and kind: True == 1, but pressure_filter = 1 is a
    mistake (a TOML integer where a boolean was meant)."""

    def __init__(self, *values):
        self.values = values
        self.allowed = f"must be one of {', '.join(map(repr, values))}"

    def __call__(self, v):
        for c in self.values:
            if c is None and v is None:
                return None
            if isinstance(c, str) and isinstance(v, str) and v == c:
                return c
            if isinstance(c, bool) and _is_bool(v) and bool(v) == c:
                return c
        raise _Invalid


class _Flag(_Choice):
    def __init__(self):
        super().__init__(True, False)
        self.allowed = "must be True or False"


class _Number:
    """A real number in [low, inf) (or (low, inf) with ``open_low``); ``integer``: a whole number,
    returned as int; ``none``: None allowed too; ``finite``: inf refused."""

    def __init__(self, low, open_low=False, integer=False, none=False, finite=True, high=None, note=""):
        self.low, self.open_low, self.integer, self.none, self.finite, self.high = (low, open_low, integer, none,
                                                                                  finite, high)
        what = "an integer" if integer else ("a finite number" if finite else "a number")
        rng = f"{'>' if open_low else '>='} {low:g}" if high is None else f"from {low:g} to {high:g}"
        self.allowed = f"must be {what} {rng}" + (" or None" if none else "") + (f" ({note})" if note else "")

    def __call__(self, v):
        if v is None and self.none:
            return None
        if not _is_real(v) or math.isnan(v):
            raise _Invalid
        if self.integer:
            if not float(v).is_integer():
                raise _Invalid
            v = int(v)
        elif self.finite and not math.isfinite(v):
            raise _Invalid
        else:
            v = float(v)
        if v < self.low or (self.open_low and v == self.low) or (self.high is not None and v > self.high):
            raise _Invalid
        return v


class _Verbosity(_Number):
    def __init__(self):
        super().__init__(0, integer=True, high=2)
        self.allowed = "must be 0, 1 or 2 (True: 1)"

    def __call__(self, v):
        return int(v) if _is_bool(v) else super().__call__(v)


class _AutoOrNumber(_Number):
    """"auto" or a number in [low, inf)."""

    def __init__(self, low, note=""):
        super().__init__(low, note=note)
        self.allowed = "must be 'auto' or " + self.allowed[len("must be "):]

    def __call__(self, v):
        if isinstance(v, str) and v == "auto":
            return "auto"
        return super().__call__(v)


class _Callable:
    allowed = "must be a callable(result, k) or None"

    def __call__(self, v):
        if v is not None and not callable(v):
            raise _Invalid
        return v


class _Checkpoint:
    allowed = "must be the dict of Result.checkpoint() or None"

    def __call__(self, v):
        if v is not None and not isinstance(v, Mapping):
            raise _Invalid
        return v


class _Imperfection:
    """None, an amplitude in (0, 0.1] or {"amplitude": that, "seed": an integer >= 0}; normalised
    to None or {"amplitude": float, "seed": int} (seed 0 when not given)."""

    allowed = ("must be None, an amplitude from 0 (excluded) to 0.1 (a shear stress over the matrix's shear "
               "modulus) or a dict {'amplitude': that, 'seed': an integer >= 0}")
    _amplitude = _Number(0, open_low=True, high=0.1)
    _seed = _Number(0, integer=True)

    def __call__(self, v):
        if v is None:
            return None
        if isinstance(v, Mapping):
            if set(v) - {"amplitude", "seed"} or "amplitude" not in v:
                raise _Invalid
            return {"amplitude": self._amplitude(v["amplitude"]), "seed": self._seed(v.get("seed", 0))}
        return {"amplitude": self._amplitude(v), "seed": 0}


def _opt(default, kind, changes_answer, doc, scene=True):
    """A field of an option group. ``scene``: settable in a scene's [solver] table (False: the
    scene layer sets it from [output] and its resume logic)."""
    return field(default=default, metadata={"kind": kind, "changes_answer": changes_answer, "doc": doc,
                                             "scene": scene})


# ---------------------------------------------------------------------------------- the groups


@dataclass(frozen=True)
class Formulation:
    """Which discrete problem is solved (every field changes the answer)."""

    discretization: str = _opt("fe", _Choice("fe", "fourier"), True,
                               "trilinear voxel elements, or trigonometric collocation")
    incompressibility: str = _opt("mixed", _Choice("mixed", "penalty"), True,
                                  "pressures as Krylov unknowns, or augmented-Lagrangian multipliers "
                                  "updated between CG solves; the pressure filter applies to 'mixed' only")
    viscous_update: str = _opt("backward_euler", _Choice("backward_euler", "exponential"), True,
                               "time integration of the viscous branch of phases with mu_v > 0")
    stress_measure: str = _opt("paper", _Choice("paper", "danas"), True,
                               "the average stress that Step P prescribes under a field")
    pressure_filter: object = _opt("auto", _Choice("auto", True, False), True,
                                   "take Q1-P0's spurious pressure modes out of the constraint (where the "
                                   "pressures are not stabilised)")
    pressure_stabilisation: object = _opt("auto", _AutoOrNumber(0, note="0: off"), True,
                                          "weight delta of the pressure-jump term of 'fe' with 'mixed' "
                                          "incompressibility; 'auto': 1e-2 there, else off")
    rigid_particles: object = _opt("auto", _Choice("auto", True, False), True,
                                   "stiff particles as exact rigid bodies (their strain, ~1/contrast, dropped)")
    imperfection: object = _opt(None, _Imperfection(), True,
                                "a small seeded shear stress on the stress-controlled shear components, as a "
                                "fraction of the matrix's shear modulus: the solve follows the post-bifurcation "
                                "path of a buckling instead of stopping at the bifurcation")
    penalty: float = _opt(50.0, _Number(0, open_low=True), True,
                          "augmentation modulus / shear modulus of plain pressures (pressure_stabilisation=0): "
                          "conditions the saddle point; with the pressure filter it also sets the "
                          "plane-checkerboard part of J - 1 (~1e-4 of the stress); stabilised pressures use "
                          "a fixed 10")


@dataclass(frozen=True)
class Newton:
    """The nonlinear iteration and the stepping: how close to the solution, with what effort."""

    tol: float = _opt(1e-8, _Number(0, open_low=True), False, "equilibrium and stress-control tolerance, dimensionless")
    tol_J: float = _opt(1e-6, _Number(0, open_low=True), False, "tolerance of max |J - 1| in incompressible voxels")
    max_newton: int = _opt(30, _Number(1, integer=True), False, "Newton iterations per increment attempt")
    max_cutbacks: int = _opt(6, _Number(0, integer=True), False, "halvings of an increment before the solve stops")
    coupling: str = _opt("monolithic", _Choice("monolithic", "staggered"), False,
                         "under a field: one coupled Newton solve, or alternating mechanical / magnetic steps")
    predictor: str = _opt("quadratic", _Choice("quadratic", "linear", "none"), False,
                          "start of an increment: extrapolated from the accepted states of its step, or the "
                          "last accepted state")


@dataclass(frozen=True)
class Krylov:
    """The linear solves of each Newton step and their preconditioner."""

    max_krylov: int = _opt(2000, _Number(1, integer=True), False, "starting bound of Krylov iterations per solve")
    krylov_growth: float = _opt(4.0, _Number(1, note="1: a fixed max_krylov"), False,
                                "the bound may grow up to krylov_growth * max_krylov")
    pressure_block: str = _opt("diagonal", _Choice("diagonal", "spectral"), False,
                               "pressure block of the preconditioner")
    reference_medium: str = _opt("auto", _Choice("auto", "isotropic", "tangent"), False,
                                 "reference medium of the displacement block; 'auto': 'tangent' with rigid "
                                 "particles, else 'isotropic'")
    particle_split: bool = _opt(False, _Flag(), False,
                                "precondition stiff particles' rigid motion apart from their deformation")


@dataclass(frozen=True)
class Run:
    """Where and how the solve runs and what it reports; none of these changes the answer beyond
    round-off."""

    threads: object = _opt(None, _Number(1, integer=True, none=True),
                           False, "FFT and kernel threads; None: all cores from 48^3 voxels on, else one")
    fft_backend: str = _opt("auto", _Choice("auto", "pyfftw", "scipy"), False, "FFT library")
    planner: object = _opt(None, _Choice(None, "estimate", "measure", "patient"), False,
                           "FFTW planner effort; None: $FFTMRE_FFT_PLANNER, else 'measure'")
    fields: bool = _opt(False, _Flag(), False, "keep the final local fields in Result.fields", scene=False)
    verbose: int = _opt(0, _Verbosity(), False, "0 silent, 1 a line per increment, 2 a line per Newton iteration")
    on_increment: object = _opt(None, _Callable(), False, "called after every accepted increment", scene=False)
    restart: object = _opt(None, _Checkpoint(), False, "checkpoint to continue from", scene=False)
    max_wall_time: object = _opt(None, _Number(0, open_low=True, none=True, finite=False), False,
                                 "wall-clock budget of the whole solve in seconds, None: unbounded")


_GROUPS = (("formulation", Formulation), ("newton", Newton), ("krylov", Krylov), ("run", Run))


@dataclass(frozen=True)
class Option:
    """One row of the table: an option's name, group, default, allowed values and effect."""

    name: str
    group: str
    default: object
    allowed: str
    changes_answer: bool
    scene: bool
    doc: str
    check: object = field(repr=False, compare=False)


#: name -> Option, every keyword option of :func:`fftmre.solve`, grouped
OPTIONS = {f.name: Option(f.name, g, f.default, f.metadata["kind"].allowed, f.metadata["changes_answer"],
                          f.metadata["scene"], f.metadata["doc"], f.metadata["kind"])
           for g, cls in _GROUPS for f in fields(cls)}
#: the options that change the discrete problem (a scene digest and an ensemble file include them)
ANSWER_OPTIONS = tuple(n for n, o in OPTIONS.items() if o.changes_answer)
#: the options that change only how the solution is reached or reported
CONTROL_OPTIONS = tuple(n for n, o in OPTIONS.items() if not o.changes_answer)
#: options a scene's [solver] table may not set (the scene layer sets them)
SCENE_MANAGED = tuple(n for n, o in OPTIONS.items() if not o.scene)


@dataclass(frozen=True)
class SolverOptions:
    """Every option of a solve, checked, in its four groups (``options.newton.tol``, ...)."""

    formulation: Formulation = field(default_factory=Formulation)
    newton: Newton = field(default_factory=Newton)
    krylov: Krylov = field(default_factory=Krylov)
    run: Run = field(default_factory=Run)

    def as_dict(self):
        """{name: value} of every option, as keywords of :func:`fftmre.solve`."""
        return {n: getattr(getattr(self, o.group), n) for n, o in OPTIONS.items()}

    def answer_options(self):
        """{name: value} of the options that change the answer."""
        return {n: getattr(getattr(self, OPTIONS[n].group), n) for n in ANSWER_OPTIONS}


def defaults():
    """{name: default} of every option."""
    return {n: o.default for n, o in OPTIONS.items()}


def check_option(name, value):
    """``value`` checked (and normalised: numpy scalars to Python ones, whole floats to int where an
    integer is meant) for the option ``name``; raises OptionError."""
    if name not in OPTIONS:
        raise UnknownOptionError(name, value)
    opt = OPTIONS[name]
    try:
        return opt.check(value)
    except _Invalid:
        raise OptionError(name, value, opt.allowed, opt.doc) from None


def validate_options(**options):
    """The :class:`SolverOptions` of these keyword options of :func:`fftmre.solve` (the others at
    their defaults); raises :class:`OptionError` (a ValueError) for the first unknown name or bad
    value, in table order."""
    unknown = [k for k in options if k not in OPTIONS]
    if unknown:
        check_option(unknown[0], options[unknown[0]])
    values = {n: check_option(n, options[n]) for n in OPTIONS if n in options}
    groups = {g: cls(**{f.name: values[f.name] for f in fields(cls) if f.name in values}) for g, cls in _GROUPS}
    return SolverOptions(**groups)
