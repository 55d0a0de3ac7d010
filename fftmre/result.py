"""Result of a solve: macroscopic histories per increment and, on request, local fields."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Result:
    """Histories of a solve, one row per nominal increment plus the initial state (row 0).

    Attributes (SI units)
    ---------------------
    time : (n+1,) s
    F : (n+1, 3, 3) average deformation gradient
    P : (n+1, 3, 3) average total first Piola-Kirchhoff stress (Pa)
    P_mech : (n+1, 3, 3) average mechanical stress (Pa); equals P without a field
    newton_iterations, krylov_iterations, cutbacks : (n+1,) int, summed over sub-increments
    wall_time : (n+1,) s spent on each increment
    max_J_error : (n+1,) max |Jbar - 1| over incompressible voxels at convergence (with stabilised
        pressures, docs/physics.md section 4.7, the constraint row's max |Jbar - 1 + G p|; with the
        pressure filter: the part its pressures control; ``info["max_J_raw"]`` holds the full voxel value)
    residual : (n+1,) final equilibrium residual (dimensionless strain)
    H, B : (n+1, 3) average Lagrangian field (A/m) and induction (T); zero without a field
    b, h, m : (n+1, 3) Eulerian average induction b = J^-1 Fbar <B> (T), field h = Fbar^-T Hbar (A/m)
        and magnetization m = b/mu0 - h (A/m)
    fields : dict of final local fields when requested (see :func:`fftmre.solve`)
    converged : bool, False if the solve stopped early (then ``error`` says why)
    info : dict, solver set-up (discretization, active physics, plan and compile times, whether the
        pressure filter ran: ``info["pressure_filter"]``, the increment at which near-rigid particles
        would touch if they moved affinely: ``info["contact_increment"]``, the round-off floor of the
        equilibrium tolerance that applied per row: ``info["equilibrium_floor"]``, whether the coarse
        pressure correction was in force at the end: ``info["coarse_pressure"]``, ...)
    """

    time: list = field(default_factory=list)
    F: list = field(default_factory=list)
    P: list = field(default_factory=list)
    P_mech: list = field(default_factory=list)
    newton_iterations: list = field(default_factory=list)
    krylov_iterations: list = field(default_factory=list)
    cutbacks: list = field(default_factory=list)
    wall_time: list = field(default_factory=list)
    max_J_error: list = field(default_factory=list)
    residual: list = field(default_factory=list)
    H: list = field(default_factory=list)
    B: list = field(default_factory=list)
    b: list = field(default_factory=list)
    h: list = field(default_factory=list)
    m: list = field(default_factory=list)
    fields: dict = field(default_factory=dict)
    converged: bool = True
    error: str = ""
    info: dict = field(default_factory=dict)

    _HISTORY = ("time", "F", "P", "P_mech", "newton_iterations", "krylov_iterations", "cutbacks",
                "wall_time", "max_J_error", "residual", "H", "B", "b", "h", "m")

    def append(self, **row):
        for k in self._HISTORY:
            getattr(self, k).append(row[k])

    def finalize(self):
        """Turn the history lists into numpy arrays (idempotent)."""
        for k in self._HISTORY:
            v = getattr(self, k)
            dtype = int if k in ("newton_iterations", "krylov_iterations", "cutbacks") else float
            setattr(self, k, np.asarray(v, dtype=dtype))
        return self

    def current_fields(self):
        """Local fields of the current state (inside ``on_increment``; the final state after the solve)."""
        fn = getattr(self, "_fields_fn", None)
        if fn is None:
            raise RuntimeError("current_fields() is available during and after fftmre.solve only")
        return fn()

    def checkpoint(self):
        """Arrays from which ``fftmre.solve(..., restart=checkpoint)`` continues after the last increment."""
        fn = getattr(self, "_checkpoint_fn", None)
        if fn is None:
            raise RuntimeError("checkpoint() is available during and after fftmre.solve only")
        return fn()

    @property
    def n_increments(self):
        return len(self.time) - 1

    def __repr__(self):
        n = self.n_increments
        state = "converged" if self.converged else f"stopped: {self.error}"
        return f"<fftmre.Result {n} increments, {state}>"
