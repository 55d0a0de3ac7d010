"""The held-field response of a cell: the stress-free states under a held field, and their stability.

A stress-free magnetostriction prescribes the field and zero stress and lets the cell contract
along the field. The particles of a column attract each other more strongly the closer they are,
so the field adds a negative stiffness to the soft matrix's. Where it wins, the states it passes
through are unstable: released there the cell snaps towards contact (the magnetic analogue of
electrostatic pull-in), and a load-controlled solve that has to cross them has no nearby
equilibrium to converge to.

:func:`held_field_response` measures this with the load control turned around: the field is held
at ``b`` and the stretch along it is prescribed (the lateral faces stress free), so every state of
the curve exists whether or not it is stable, and the stress needed to hold it is measured,

    P_aa(lambda; b) = <P_mech>_aa of the cell held at F_aa = lambda under the Eulerian field b e_a.

The stress-free states at that field are the zeros of P_aa(lambda); one is stable where the
held-field stiffness dP_aa/dlambda > 0 (compressing further needs more compressive stress). Walking
down from lambda = 1 (the cell at rest, where the field alone needs the tension P_aa(1) to hold it):
a zero reached on positive stiffness all the way is the stable stress-free state the cell settles
in monotonically ("stable"); a negative stiffness met before any zero means that, released at rest
under this field, the cell snaps past those stretches towards a stress-free state closer to contact
("pull_in", :attr:`HeldFieldResponse.verdict`). Whether a slow field ramp meets a limit point (its
stable state turning unstable, a fold) is read from curves at several fields: the stiffness at the
stable zero going to zero as b grows.

The curve is the relaxed (equilibrium) one by default: viscous branches are dropped, so the answer
is path independent; a viscous matrix under a fast ramp is stiffer while its branch is loaded and
relaxes towards this curve when the field is held.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["held_field_response", "HeldFieldResponse", "classify_held_field_curve"]

X = "x"


@dataclass
class HeldFieldResponse:
    """The stress along the field of a cell held at prescribed stretches under a held field.

    Attributes (SI)
    ---------------
    b : float, the held Eulerian induction along ``axis`` (T)
    axis : int, the field and stretch direction (0, 1, 2)
    stretch : (k,) prescribed stretches F_aa, starting at 1 (the cell held at rest under the field)
    stress : (k,) <P_mech>_aa at them (Pa, the stress measure of the solve)
    stiffness : (k - 1,) held-field stiffness dP_aa / dF_aa between consecutive samples (Pa)
    verdict : "stable" (a stress-free state reached from rest on positive stiffness: ``stress_free_stretch``),
        "pull_in" (the stiffness turns negative before the stress changes sign: released at rest under
        this field the cell snaps past those stretches), or "undetermined" (neither within the samples
        converged)
    stress_free_stretch : float or None, the stable stress-free F_aa (linear interpolation), for "stable"
    unstable_at : (lambda_hi, lambda_lo) of the first interval of negative stiffness, for "pull_in"
    complete : bool, every requested stretch converged (else ``error`` says where the solve stopped)
    result : the Result of the solve (the field ramp at lambda = 1 is its first step)
    """

    b: float
    axis: int
    stretch: np.ndarray
    stress: np.ndarray
    stiffness: np.ndarray
    verdict: str
    stress_free_stretch: float | None = None
    unstable_at: tuple | None = None
    complete: bool = True
    error: str | None = None
    result: object = field(default=None, repr=False)

    def sentence(self):
        """One line a report can quote."""
        b = f"b = {self.b * 1e3:g} mT"
        if self.verdict == "stable":
            return (f"{b}: stable stress-free state at F{self.axis + 1}{self.axis + 1} = "
                    f"{self.stress_free_stretch:.4f}")
        if self.verdict == "pull_in":
            hi, lo = self.unstable_at
            k = int(np.flatnonzero(self.stretch == lo)[0]) - 1
            return (f"{b}: unstable from rest (pull-in): held at F{self.axis + 1}{self.axis + 1} = {hi:.3f} the cell needs "
                    f"P = {self.stress[k]:.4g} Pa, at {lo:.3f} {self.stress[k + 1]:.4g} Pa (held-field stiffness "
                    f"{self.stiffness[k]:.4g} Pa < 0), so any stress-free state lies closer to contact")
        if not self.stretch.size:
            return f"{b}: undetermined (the field ramp at rest did not converge)"
        return f"{b}: undetermined in the stretches solved ({self.stretch.min():.3f} .. 1)"


def classify_held_field_curve(stretch, stress):
    """(verdict, stress-free stretch or None, first unstable interval or None) of a held-field
    curve sampled from stretch 1 downward (see :class:`HeldFieldResponse`).

    Walking down from the first sample, an interval whose stress changes sign (or reaches zero)
    with positive stiffness gives the stable stress-free state; an interval of negative stiffness
    met first means pull-in. A stress already zero at rest (no field) is the stable state 1.
    """
    lam = np.asarray(stretch, float)
    P = np.asarray(stress, float)
    if lam.ndim != 1 or lam.shape != P.shape or lam.size < 1:
        raise ValueError("stretch and stress must be 1-d arrays of the same length")
    if lam.size > 1 and not np.all(np.diff(lam) < 0):
        raise ValueError("the stretches must decrease from the first one")
    scale = float(np.abs(P).max()) if P.size else 0.0
    if scale == 0.0 or abs(P[0]) <= 1e-12 * scale:
        return "stable", float(lam[0]), None
    for k in range(lam.size - 1):
        d = (P[k + 1] - P[k]) / (lam[k + 1] - lam[k])
        if d <= 0.0:
            return "pull_in", None, (float(lam[k]), float(lam[k + 1]))
        if np.sign(P[k + 1]) != np.sign(P[0]):
            return "stable", float(lam[k] - P[k] / d), None
    return "undetermined", None, None


def held_field_response(rve, materials, b, stretches, *, axis=2, relaxed=True, ramp_increments=3,
                        **solve_options):
    """The stress P_aa needed to hold ``rve`` at each stretch F_aa = lambda under a held field.

    Parameters
    ----------
    rve, materials : as for :func:`fftmre.solve`.
    b : float, Eulerian average induction along ``axis`` (T), ramped in at lambda = 1 in
        ``ramp_increments`` increments, then held.
    stretches : decreasing stretches below 1 along ``axis`` (-), each one increment.
    axis : 0, 1 or 2.
    relaxed : drop viscous branches (the equilibrium curve; default). False keeps them, with the
        rates of a ramp and increments of 1 s each.
    solve_options : passed to :func:`fftmre.solve` (tolerances, discretization, ``max_wall_time``, ...).

    Returns a :class:`HeldFieldResponse`. A stop of the solve keeps the curve up to it (``complete``
    False, ``error`` the solver's message). The lateral faces are stress free (the upper triangle
    and the other diagonal components of F free, the lower triangle held at 0, as in a stress-free
    magnetostriction).
    """
    from .loading import Step
    from .solver import ConvergenceError, solve

    lam = np.asarray(stretches, float).ravel()
    if axis not in (0, 1, 2):
        raise ValueError(f"axis must be 0, 1 or 2, got {axis!r}")
    if lam.size < 1 or not np.all(lam < 1.0) or not np.all(np.diff(np.concatenate([[1.0], lam])) < 0):
        raise ValueError("stretches must be a non-empty sequence decreasing from below 1 "
                         f"(got {np.asarray(stretches).tolist()!r})")
    if not np.isfinite(b):
        raise ValueError(f"b must be a finite induction in T, got {b!r}")
    if relaxed:
        materials = [m.with_(mu_v=0.0) if getattr(m, "mu_v", 0.0) else m for m in materials]
    field_ = [0.0, 0.0, 0.0]
    field_[axis] = float(b)

    def step(value, increments):
        F = [[X if j >= i else 0.0 for j in range(3)] for i in range(3)]
        P = [[0.0 if j >= i else X for j in range(3)] for i in range(3)]
        F[axis][axis], P[axis][axis] = float(value), X
        return Step(F=F, P=P, duration=1.0, increments=increments, b=list(field_))

    steps = [step(1.0, int(ramp_increments))] + [step(v, 1) for v in lam]
    error = None
    try:
        result = solve(rve, materials, steps, **solve_options)
    except ConvergenceError as exc:
        result, error = exc.result, str(exc)
    # row ramp_increments is the cell held at rest under the field (absent if the ramp stopped)
    ramp = int(ramp_increments)
    got_lam = np.asarray([r[axis, axis] for r in result.F[ramp:]], float)
    got_P = np.asarray([r[axis, axis] for r in result.P_mech[ramp:]], float)
    if got_lam.size:
        verdict, free_stretch, unstable = classify_held_field_curve(got_lam, got_P)
    else:
        verdict, free_stretch, unstable = "undetermined", None, None
    stiff = np.diff(got_P) / np.diff(got_lam) if got_lam.size > 1 else np.empty(0)
    return HeldFieldResponse(b=float(b), axis=int(axis), stretch=got_lam, stress=got_P, stiffness=stiff,
                             verdict=verdict, stress_free_stretch=free_stretch, unstable_at=unstable,
                             complete=error is None, error=error, result=result)
