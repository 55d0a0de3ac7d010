"""Shared check of the rigid-body Newton operator against finite differences of its residual."""
import numpy as np


def directional_derivative(pb, xi, eps=1e-5):
    """(central difference of Z^T R along Z xi, Z^T A Z xi) at the problem's current state.

    The difference follows the path the solver's update takes: the bodies rotate finitely
    (their clusters' ``correction``), so Z^T A Z must include the geometric stiffness to match."""
    bodies, s = pb.bodies, pb.slices
    u0, p0, F0 = pb.u.copy(), pb.p.copy(), pb.Fbar.copy()
    dx = bodies.Z(xi)
    du = dx[s[0]].reshape(u0.shape)
    dF = np.zeros(9)
    dF[pb.free_idx] = dx[s[2]]
    dF = dF.reshape(3, 3)
    fits = bodies.rigid.rotations(u0, F0, du, dF)

    def residual(e):
        u = u0 + e * du + bodies.rigid.correction(fits, e, pb.zu)
        return pb.newton_residual(u, p0 + e * dx[s[1]], F0 + e * dF)[0]

    fd = (residual(eps) - residual(-eps)) / (2 * eps)
    pb.newton_residual(u0, p0, F0)  # back to the linearization point
    return fd, bodies.apply(xi)
