"""The start state of an increment: extrapolated in time along the load path from the step's
accepted states before it.

Newton from the last accepted state spends its first iteration on the load jump alone (the
tangent, or Euler, predictor) and the next ones on the path's curvature. Along a smooth path the
polynomial in time through the last accepted states, evaluated at the increment's end, is a start
next to the solution: through two states (``predictor="linear"``)

    x_pred = x_k + r (x_k - x_(k-1)),   r = dt_(k+1) / dt_k,

through three (``"quadratic"``, the default) the Lagrange polynomial of :func:`lagrange_weights`.
It applies to every unknown of the cell problem: the nodal fluctuation u, the pressures, the
average gradient Fbar (its prescribed components are then set to the target, so the increment
starts with no jump left), and under a field the potential and the free components of Hbar. A
rigid body must stay rigid (its own strain is not an unknown, and a linear extrapolation of a
rotation strains it by ~ angle^2, at the particles' modulus): its nodes move by the best rigid fit
of the extrapolated motion, the finite rotation exp(w) about its centroid plus the centroid's
translation. The converged answer is the one Newton finds from the last state, within the
tolerances; only the iterations change.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..materials.kinematics import jacobians


def lagrange_weights(times, t):
    """Weights c_i with sum_i c_i x(times[i]) the polynomial through the points (times[i], x_i), at t."""
    c = np.ones(len(times))
    for i, ti in enumerate(times):
        for j, tj in enumerate(times):
            if j != i:
                c[i] *= (t - tj) / (ti - tj)
    return c


def extrapolate(problem, history, t_now, t_next, F_target):
    """Move ``problem``'s state (the last accepted one, at time t_now) to the prediction at t_next.

    ``history``: (time, state) of the accepted states before it, oldest first, each as the stepping
    keeps it (u, p, Fbar [, phi, Hbar]); with one of them the prediction is linear, with two
    quadratic. F_target: (3, 3) the next target, whose prescribed components Fbar takes. Returns
    False (state untouched) when the prediction would fold a point (det F <= 0), else True.
    """
    times = [h[0] for h in history] + [t_now]
    c = lagrange_weights(times, t_next)
    c[-1] -= 1.0  # increments from the current state: x_pred - x_now = sum_i c_i x_i - x_now
    states = [h[1] for h in history]

    def change(i, now):
        d = c[-1] * now
        for ci, st in zip(c[:-1], states):
            d = d + ci * st[i]
        return d
    u0, p0, F0 = problem.u.copy(), problem.p.copy(), problem.Fbar.copy()
    du = change(0, u0)
    dF = np.where(problem.free, change(2, F0), F_target - F0)
    u = u0 + du
    bodies = problem.bodies
    if bodies is not None and bodies.n_bodies:
        _rigid_motion(u, u0, F0, du, dF, bodies.rigid)
    if not _min_jacobian(problem, u, F0 + dF) > 0.0:
        return False
    problem.u[...] = u
    problem.p[...] = p0 + change(1, p0)
    problem.Fbar = F0 + dF
    if problem.has_phi:
        problem.phi[...] = problem.phi + change(3, problem.phi)
        problem.Hbar = np.where(problem.H_free, problem.Hbar + change(4, problem.Hbar), problem.Hbar)
    return True


def _rigid_motion(u, u0, F0, du, dF, rigid):
    """u on each cluster's nodes: its rigid motion closest to the increment (du, dF) from (u0, F0),
    the finite rotation of the least-squares fit (:meth:`RigidClusters.rotations`) and the
    centroid's translation."""
    uf, u0f, duf = u.reshape(3, -1), u0.reshape(3, -1), du.reshape(3, -1)
    for (flat, X), (w, y) in zip(rigid.clusters, rigid.rotations(u0, F0, du, dF)):
        t = duf[:, flat].mean(axis=1)  # X is centred: dF X adds nothing to the centroid's motion
        R = Rotation.from_rotvec(w).as_matrix()
        uf[:, flat] = (u0f[:, flat].T + t + y @ R.T - y - X @ dF.T).T


def _min_jacobian(problem, u, Fbar):
    """The smallest det F over the points of the state (u, Fbar); problem.F is the scratch (the next
    evaluation overwrites it anyway)."""
    F = problem.disc.gradient(u, problem.F)
    F += Fbar
    J = np.empty(F.shape[0] * F.shape[1])
    jacobians(F.reshape(-1, 3, 3), J)
    return float(J.min())
