"""Why a solve stopped. Every error carries where it happened and the partial result."""
from __future__ import annotations

from enum import Enum


class Reason(str, Enum):
    """Why a Newton solve failed: the one list of stop reasons.

    A ``str`` subclass: ``reason == "max_iterations"`` holds for ``Reason.MAX_ITERATIONS``, and
    ``str()``, f-strings, JSON and HDF5 attributes give the bare value. Members:

    - ``"nonfinite"``: a non-finite stress or Newton correction.
    - ``"return_map"``: the viscous return map did not converge at some points.
    - ``"max_iterations"``: no convergence within ``max_newton`` iterations.
    - ``"stagnation"``: the merit stopped falling for several iterations.
    - ``"krylov"``: the Krylov solver broke down.
    - ``"negative_jacobian"``: every line-search step inverts a point (det F <= 0).
    - ``"branch"``: with ``imperfection=``, the converged state jumped off the branch the
      imperfection selects (its shear changed sign): an increment past a turn of the path.
    - ``"wall_time"``: the ``max_wall_time`` budget ran out (stops at once, no cut-back).

    All but ``"wall_time"`` cut the increment back first; past ``max_cutbacks`` the solve stops with
    a :class:`ConvergenceError` carrying the reason of the last failure.
    """

    NONFINITE = "nonfinite"
    RETURN_MAP = "return_map"
    MAX_ITERATIONS = "max_iterations"
    STAGNATION = "stagnation"
    KRYLOV = "krylov"
    NEGATIVE_JACOBIAN = "negative_jacobian"
    BRANCH = "branch"
    WALL_TIME = "wall_time"

    # the bare value everywhere a string is formed (Python 3.10-3.12 differ for mixed-in enums)
    __str__ = str.__str__
    __format__ = str.__format__

    @classmethod
    def of(cls, reason):
        """``reason`` as a member; a ValueError naming the known reasons for any other string."""
        try:
            return cls(reason)
        except ValueError:
            raise ValueError(f"unknown stop reason {reason!r}; the reasons are "
                             f"{', '.join(r.value for r in cls)}") from None


class ConvergenceError(RuntimeError):
    """The nonlinear solve could not converge, even after cutting the increment back.

    Attributes
    ----------
    reason : Reason       short machine-readable cause, one of :class:`Reason` (a ``str``: compares
                          equal to its value, e.g. ``"max_iterations"``); ``""`` when not given
    increment : int       1-based nominal increment where it stopped
    iteration : int       Newton iteration of the last failure
    voxel : tuple | None  grid index of the offending voxel, where one is known
    result : Result       everything computed up to the last converged increment
                          (``result.info["stop_reason"]`` holds the reason too)
    """

    def __init__(self, message, reason="", increment=None, iteration=None, voxel=None, result=None):
        super().__init__(message)
        self.reason = Reason.of(reason) if reason else ""
        self.increment = increment
        self.iteration = iteration
        self.voxel = voxel
        self.result = result


class NewtonFailure(Exception):
    """One Newton solve failed (internal: triggers a cut-back). ``reason`` is a :class:`Reason`."""

    def __init__(self, reason, message, iteration, voxel=None, hint=None):
        super().__init__(message)
        self.reason = Reason.of(reason)
        self.message = message
        self.iteration = iteration
        self.voxel = voxel
        self.hint = hint  # what to change when it is not a smaller increment (None: the generic advice)
