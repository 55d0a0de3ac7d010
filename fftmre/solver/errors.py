"""Why a solve stopped. Every error carries where it happened and the partial result."""
from __future__ import annotations


class ConvergenceError(RuntimeError):
    """The nonlinear solve could not converge, even after cutting the increment back.

    Attributes
    ----------
    reason : str          short machine-readable cause ("nonfinite", "negative_jacobian",
                          "stagnation", "divergence", "max_iterations", "krylov",
                          "wall_time")
    increment : int       1-based nominal increment where it stopped
    iteration : int       Newton iteration of the last failure
    voxel : tuple | None  grid index of the offending voxel, where one is known
    result : Result       everything computed up to the last converged increment
    """

    def __init__(self, message, reason="", increment=None, iteration=None, voxel=None, result=None):
        super().__init__(message)
        self.reason = reason
        self.increment = increment
        self.iteration = iteration
        self.voxel = voxel
        self.result = result


class NewtonFailure(Exception):
    """One Newton solve failed (internal: triggers a cut-back)."""

    def __init__(self, reason, message, iteration, voxel=None, hint=None):
        super().__init__(message)
        self.reason = reason
        self.message = message
        self.iteration = iteration
        self.voxel = voxel
        self.hint = hint  # what to change when it is not a smaller increment (None: the generic advice)
