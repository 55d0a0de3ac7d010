"""Effects a load does not need are switched off without changing the answer."""
import numpy as np

import fftmre
from fftmre import Material, Step

MATRIX = Material(mu=1.0e3, mu_v=1.5e3, tau_v=0.2e3)
PARTICLE = Material(mu=1.0e4, chi=30.0, mu0_ms=2.5)
LOAD = dict(F=[["x", "x", "x"], [0, "x", "x"], [0, 0, 0.97]], P=[[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]])


def test_zero_field_equals_no_field():
    """A zero field solved in full gives the purely mechanical answer (to solver tolerance)."""
    rve = fftmre.lattice("sc", 0.2, 6)
    mats = [MATRIX.with_(mu_v=0.0), PARTICLE]
    off = fftmre.solve(rve, mats, [Step(increments=1, **LOAD)], tol=1e-10)
    on = fftmre.solve(rve, mats, [Step(b=[0, 0, 0], increments=1, **LOAD)], tol=1e-10)
    assert any("magnetic" in p for p in on.info["physics"])
    assert not any("magnetic" in p for p in off.info["physics"])
    assert np.allclose(on.P_mech, off.P_mech, rtol=1e-8, atol=1e-8 * MATRIX.mu)
    assert np.allclose(on.F, off.F, atol=1e-10)


def test_relaxed_branch_equals_no_branch():
    """A branch given time to relax fully (a step far longer than its relaxation time) adds nothing:
    the scene layer drops it for quasi-static steps."""
    rve = fftmre.lattice("sc", 0.2, 6)
    step = dict(duration=1e6, increments=1, **LOAD)
    visc = fftmre.solve(rve, [MATRIX, PARTICLE.with_(chi=0.0)], [Step(**step)], tol=1e-10)
    elastic = fftmre.solve(rve, [MATRIX.with_(mu_v=0.0), PARTICLE.with_(chi=0.0)], [Step(**step)], tol=1e-10)
    assert any("viscosity" in p for p in visc.info["physics"])
    assert np.allclose(visc.P_mech, elastic.P_mech, rtol=1e-7, atol=1e-7 * MATRIX.mu)


def test_scene_reports_and_drops_unneeded_effects():
    scene = fftmre.load_scene("""
[rve]
kind = "lattice"
lattice = "sc"
n = 6
volume_fraction = 0.2

[[steps]]
F = [["x", "x", "x"], [0, "x", "x"], [0, 0, 0.97]]
P = [[0, 0, 0], ["x", 0, 0], ["x", "x", "x"]]
b = [0, 0, 0]
duration = inf
""")
    act = scene.active_physics()
    assert not act.magnetic and not act.viscous
    text = act.report()
    assert "magnetic" in text and "off" in text
