"""Newton-Krylov solution of the cell problem and its time loop."""
from .errors import ConvergenceError, Reason
from .stepping import solve

__all__ = ["solve", "ConvergenceError", "Reason"]
