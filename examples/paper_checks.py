"""Small-grid versions of the reference study's RVE results (figures 5-12) with automatic checks of
their qualitative conclusions (issue #7, item 7).

    python examples/paper_checks.py                    # default: small grids, capped contrast (minutes)
    python examples/paper_checks.py --only fig8,fig12  # some studies (or check ids, see --list)
    python examples/paper_checks.py --size tiny        # the CI size (tests/test_paper_checks.py)
    python examples/paper_checks.py --full             # paper scale: Table 1 particles (contrast ~8e7),
                                                       # 32^3-64^3 grids, paper fields (hours to days)
    python examples/paper_checks.py --list             # the checks and what they compare

Every study is built from the ready-made scenes of ``fftmre.scenes`` and solved with
``fftmre.solve``. The checks (paper section -> what is compared):

  fig8_contraction     4.4  magnetostriction of a stress-free SC RVE under b3: contraction along the
                            field, F33 < 1, at the end of the hold, for every ramp rate
  fig8_ramp_end        4.4  |F33 - 1| at the end of the ramp lower for faster ramps (viscous lag)
  fig8_steady          4.4  the same steady state for every rate (spread of F33 - 1 below 2 %)
  fig9_rate            4.5  magnetic relaxation at F = I (BCC): the stress history during the ramp, on
                            the ramp's own time scale, nearly rate independent (spread below 10 % of
                            the end-of-ramp value, while the magnetostriction of fig8 differs by far more)
  fig10_sc_stiffens    4.6  SC 30 % under b3 = 50 mT: the secant shear stiffness larger than without the
                            field (default and tiny sizes: first quarter cycle, (P23(Fmax) - P23(0)) / Fmax,
                            because the shear increments under a field are expensive; --full: 3 periods,
                            peak-to-peak secant (P23(+Fmax) - P23(-Fmax)) / (2 Fmax) of the last one)
  fig10_fcc_softens    4.6  FCC: smaller than without the field
  fig11_sc_m_drops     4.6  SC: m3 at maximum |F23| below m3 at the end of the field ramp
  fig11_fcc_m_rises    4.6  FCC: above it
  fig12_chain_rotates  5    a 3-particle chain tilted from x3 rotates toward the vertical field: its
                            deformed tilt (from the particles' mean displacements and Fbar) is
                            smaller than the initial one (default and tiny sizes: the matrix at its
                            long-time modulus, mu_v = 0, as the claim is about the relaxed state)

and, reported without affecting the exit code (not among the issue's qualitative checks):

  fig5_rate_stiffening   4.2  uniaxial compression (SC 20 %): |P33| at the end larger for the faster rate
  fig5_filler_stiffening 4.2  ... and larger with particles than for the matrix alone
  fig7_relaxation_time   4.3  relaxation time of P33 (fftmre.relaxation_time) larger with particles
                              (the study over volume fractions is bench/studies/viscous_study.py)

The exit code is 0 when every check passes, 1 when a check fails (a case that does not converge
fails its checks, with the solver's message), 2 on bad arguments. A table of the checks is printed
at the end and written with the measured histories to ``--out`` (default
``examples/paper_checks_out/``) as ``checks.json`` and ``checks.md``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import sys
import threading
import time
import traceback
import warnings
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field

import numpy as np

import fftmre
from fftmre import scenes
from fftmre.scene import SceneStep

HERE = os.path.dirname(os.path.abspath(__file__))

# ------------------------------------------------------------------------------------------ sizes
# Each size gives the grids, the capped particle modulus (contrast x matrix mu; None = Table 1),
# the increments and the fields. "default" runs in minutes on a 2-core machine; "tiny" is the CI size
# (its per-solve budget leaves room for a machine shared with other jobs: the tilted chain, whose spheres
# sit less than a voxel apart, took 78-300 s before the pressure filter and takes about 11 s with it);
# "full" the paper's scale (scenes' full=True values).

SIZES = {
    "tiny": dict(
        contrast=1e2, ms_n=6, ms_rates=[0.015, 1.5], ms_ramp_inc=2, ms_hold_inc=5, ms_b=15e-3, hold_min=20.0,
        mr_n=6, mr_rates=[0.015, 1.5],
        sh_n=6, sh_vf=0.3, sh_b=50e-3, sh_fmax=0.1, sh_per=8, sh_shear_inc=2, sh_periods=[1.0], sh_ramp_inc=2,
        ch_n=10, ch_b=15e-3, ch_tilt=15.0, ch_ramp_inc=2, ch_hold=1.0, ch_hold_inc=1, ch_viscous=False,
        uc_n=6, uc_strain=0.05, uc_rates=[0.05, 0.5], uc_inc=2,
        cr_n=6, cr_inc=3, cr_hold_inc=16, budget=400.0),
    "default": dict(
        contrast=1e2, ms_n=8, ms_rates=[0.015, 0.15, 1.5], ms_ramp_inc=5, ms_hold_inc=8, ms_b=15e-3, hold_min=20.0,
        mr_n=8, mr_rates=[0.015, 0.15, 1.5],
        sh_n=8, sh_vf=0.3, sh_b=50e-3, sh_fmax=0.1, sh_per=8, sh_shear_inc=2, sh_periods=[1.0], sh_ramp_inc=4,
        ch_n=10, ch_b=15e-3, ch_tilt=15.0, ch_ramp_inc=3, ch_hold=2.0, ch_hold_inc=3, ch_viscous=False,
        uc_n=8, uc_strain=0.05, uc_rates=[0.05, 0.5], uc_inc=4,
        cr_n=8, cr_inc=5, cr_hold_inc=12, budget=1500.0),
    "full": dict(
        contrast=None, ms_n=32, ms_rates=[0.015, 0.15, 1.5], ms_ramp_inc=20, ms_hold_inc=40, ms_b=15e-3,
        hold_min=20.0, mr_n=32, mr_rates=[0.015, 0.15, 1.5],
        sh_n=32, sh_vf=0.3, sh_b=50e-3, sh_fmax=0.1, sh_per=40, sh_shear_inc=120, sh_periods=[1.0, 0.1],
        sh_ramp_inc=20,
        ch_n=48, ch_b=50e-3, ch_tilt=15.0, ch_ramp_inc=20, ch_hold=10.0, ch_hold_inc=30, ch_viscous=True,
        uc_n=32, uc_strain=0.2, uc_rates=[0.01, 0.1], uc_inc=40,
        cr_n=32, cr_inc=20, cr_hold_inc=40, budget=None),
}

STUDIES = ("fig5", "fig7", "fig8", "fig9", "fig10", "fig12")
CHECK_STUDY = {"fig8_contraction": "fig8", "fig8_ramp_end": "fig8", "fig8_steady": "fig8", "fig9_rate": "fig9",
               "fig10_sc_stiffens": "fig10", "fig10_fcc_softens": "fig10", "fig11_sc_m_drops": "fig10",
               "fig11_fcc_m_rises": "fig10", "fig12_chain_rotates": "fig12",
               "fig5_rate_stiffening": "fig5", "fig5_filler_stiffening": "fig5", "fig7_relaxation_time": "fig7"}
INFO_ONLY = ("fig5_rate_stiffening", "fig5_filler_stiffening", "fig7_relaxation_time")
STEADY_TOL = 0.02   # fig8_steady: relative spread of the steady magnetostriction
RATE_TOL = 0.10     # fig9_rate: spread of the ramp stress over the end-of-ramp value


@dataclass
class Check:
    id: str
    figure: str
    claim: str
    measured: str = ""
    passed: bool | None = None   # None: not evaluated (a case failed before)
    gating: bool = True
    detail: str = ""
    command: str = ""

    @property
    def status(self):
        if self.passed is None:
            return "ERROR"
        return "PASS" if self.passed else "FAIL"


@dataclass
class Context:
    size: str
    cfg: dict
    echo: object = print
    records: dict = field(default_factory=dict)
    budget: float | None = None   # wall-clock seconds per solve (None: unbounded)

    def command(self, study):
        flag = "--full" if self.size == "full" else f"--size {self.size}"
        return f"python examples/paper_checks.py {flag} --only {study}"


# ---------------------------------------------------------------------------------------- helpers

def _contrast_kw(cfg):
    if cfg["contrast"] is None:
        return {"full": True}
    return {"contrast": cfg["contrast"]}


def _hold(duration, first, increments, F, P, **mag):
    return scenes.hold(duration, first, increments, F=F, P=P, **mag)


class BudgetExceeded(Exception):
    """The wall-clock budget of one solve ran out (raised by SIGALRM between two Python statements)."""


@contextmanager
def time_budget(seconds):
    """Raise BudgetExceeded in this (main) thread after ``seconds``; no-op without SIGALRM or off the main
    thread, or when ``seconds`` is None / 0."""
    if not seconds or not hasattr(signal, "SIGALRM") or threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise BudgetExceeded(f"wall-clock budget of {seconds:g} s exceeded")

    old = signal.signal(signal.SIGALRM, handler)
    signal.setitimer(signal.ITIMER_REAL, float(seconds))
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, old)


def solve_scene(scene, ctx, label, *, fields=False, **options):
    """Solve a scene (its active physics, steps and materials as Scene.run would pass them).

    Returns (result, error message or ""); a ConvergenceError keeps the converged increments, and so
    does a solve stopped by the per-solve wall-clock budget (``--budget``)."""
    physics = scene.active_physics()
    rve = scene.build_rve()
    steps = scene.solver_steps(physics)
    n_total = sum(s.increments for s in steps)
    t0 = time.perf_counter()
    ctx.echo(f"  [{label}] {rve.shape[0]}^3, {n_total} increments, "
             f"{', '.join(k for k in ('magnetic', 'viscous') if getattr(physics, k)) or 'elastic'} ...")
    last = {"res": None, "k": 0}

    def on_increment(r, k):
        last["res"], last["k"] = r, k

    try:
        with warnings.catch_warnings(), time_budget(ctx.budget):
            warnings.simplefilter("ignore")
            res = fftmre.solve(rve, scene.solver_materials(physics), steps, fields=fields,
                               on_increment=on_increment, **options)
        err = ""
    except fftmre.ConvergenceError as exc:
        res, err = exc.result, str(exc)
    except BudgetExceeded as exc:
        res = last["res"]
        if res is not None:
            res.finalize()
        err = (f"{exc} in increment {last['k'] + 1} of {n_total} (the solver was still iterating; "
               f"{last['k']} increments converged)")
    ctx.echo(f"  [{label}] {'done' if not err else 'FAILED'} in {time.perf_counter() - t0:.0f} s"
             + (f": {err}" if err else ""))
    rec = {"scene": scene.name, "grid": list(rve.shape), "voxel_fraction": float(rve.volume_fraction),
           "wall": time.perf_counter() - t0, "error": err}
    if res is not None:
        rec.update(time=np.asarray(res.time).tolist(), F=np.asarray(res.F).tolist(),
                   P_mech=np.asarray(res.P_mech).tolist(), m=np.asarray(res.m).tolist(),
                   b=np.asarray(res.b).tolist(), newton=np.asarray(res.newton_iterations).tolist(),
                   krylov=np.asarray(res.krylov_iterations).tolist())
    ctx.records[label] = rec
    return res, err


def _failed(checks, err):
    for c in checks:
        c.passed = None
        c.measured = "not evaluated"
        c.detail = f"did not finish: {err}"
    return checks


def _spread(values):
    v = np.asarray(values, float)
    ref = np.max(np.abs(v))
    return float((v.max() - v.min()) / ref) if ref > 0 else 0.0


# ------------------------------------------------------------------------------- fig. 8 and fig. 9

def _ramp_hold_scene(kind, rate, cfg, n):
    """Magnetostriction (SC 20 %) or magnetic relaxation (BCC 20 %) with a ramp of ``rate`` s, held
    max(100 x ramp, hold_min) so that every rate reaches its steady state."""
    hold = max(100.0 * rate, cfg["hold_min"])
    fn = scenes.magnetostriction if kind == "ms" else scenes.magnetic_relaxation
    micro = "sc" if kind == "ms" else "bcc"
    sc = fn(b=cfg["ms_b"], ramp_time=rate, hold_factor=hold / rate, microstructure=micro, volume_fraction=0.2, n=n,
            increments=cfg["ms_ramp_inc"], **_contrast_kw(cfg))
    F, P = scenes.stress_free() if kind == "ms" else scenes.fixed_F()
    sc.steps[1] = _hold(hold, rate / 5.0, cfg["ms_hold_inc"], F, P, b=[0.0, 0.0, cfg["ms_b"]])
    return sc


def study_fig8(ctx):
    cfg = ctx.cfg
    cmd = ctx.command("fig8")
    checks = [Check("fig8_contraction", "8", "stress-free SC RVE contracts along the field (F33 < 1 at the end)",
                    command=cmd),
              Check("fig8_ramp_end", "8", "|F33 - 1| at the end of the ramp lower for faster ramps", command=cmd),
              Check("fig8_steady", "8", f"same steady state for every rate (spread of F33 - 1 < {STEADY_TOL:.0%})",
                    command=cmd)]
    ends, finals = [], []
    for rate in cfg["ms_rates"]:
        res, err = solve_scene(_ramp_hold_scene("ms", rate, cfg, cfg["ms_n"]), ctx, f"fig8 ramp {rate:g} s")
        if err:
            return _failed(checks, err)
        k = cfg["ms_ramp_inc"]
        ends.append(float(res.F[k][2, 2]))
        finals.append(float(res.F[-1][2, 2]))
    rates = cfg["ms_rates"]
    c = checks[0]
    c.passed = all(f < 1.0 for f in finals)
    c.measured = "F33 final " + ", ".join(f"{f:.5f}" for f in finals)
    c.detail = f"ramp times {rates} s, b3 = {cfg['ms_b'] * 1e3:g} mT"
    c = checks[1]
    order = sorted(range(len(rates)), key=lambda i: rates[i])  # fastest (shortest ramp) first
    mags = [abs(ends[i] - 1.0) for i in order]
    c.passed = len(mags) >= 2 and all(b > a for a, b in zip(mags, mags[1:]))
    c.measured = "|F33 - 1| at ramp end " + ", ".join(f"{m:.2e}" for m in mags) + " (fastest first)"
    c = checks[2]
    strains = [f - 1.0 for f in finals]
    sp = _spread(strains)
    c.passed = sp < STEADY_TOL
    c.measured = f"F33 - 1 final {', '.join(f'{s:.4e}' for s in strains)}; spread {sp:.2%}"
    c.detail = (f"hold max(100 t_ramp, {cfg['hold_min']:g} s) in {cfg['ms_hold_inc']} increments growing from "
                f"t_ramp / 5 (backward Euler)")
    ctx.records["fig8_summary"] = {"rates": rates, "F33_ramp_end": ends, "F33_final": finals,
                                   "ramp_end_spread": _spread([e - 1 for e in ends])}
    return checks


def _gauge_free(P):
    """Gauge-invariant axial stress P33 - (P11 + P22) / 2 (docs/physics.md section 4.4, F fully prescribed)."""
    P = np.asarray(P)
    return P[..., 2, 2] - 0.5 * (P[..., 0, 0] + P[..., 1, 1])


def study_fig9(ctx):
    cfg = ctx.cfg
    cmd = ctx.command("fig9")
    check = Check("fig9_rate", "9", f"magnetic relaxation (F = I, BCC): stress during the ramp nearly rate "
                                    f"independent (spread < {RATE_TOL:.0%} of the end-of-ramp value)", command=cmd)
    curves, finals = [], []
    k = cfg["ms_ramp_inc"]
    for rate in cfg["mr_rates"]:
        res, err = solve_scene(_ramp_hold_scene("mr", rate, cfg, cfg["mr_n"]), ctx, f"fig9 ramp {rate:g} s")
        if err:
            return _failed([check], err)
        s = _gauge_free(res.P_mech)
        curves.append(s[1:k + 1])  # the ramp's increments, at the same fractions of the ramp for every rate
        finals.append(float(s[-1]))
    curves = np.asarray(curves)
    end = np.max(np.abs(curves[:, -1]))
    spread_ramp = float(np.max(curves.max(axis=0) - curves.min(axis=0)) / end)
    spread_final = _spread(finals)
    check.passed = spread_ramp < RATE_TOL and spread_final < STEADY_TOL
    ms = ctx.records.get("fig8_summary")
    contrast = (f"; for comparison the fig8 magnetostriction at the end of the ramp differs by "
                f"{ms['ramp_end_spread']:.0%} between rates" if ms else "")
    check.measured = (f"ramp spread {spread_ramp:.2%}, steady spread {spread_final:.2%} "
                      f"(P33 - (P11+P22)/2 at ramp end {', '.join(f'{c:.2f}' for c in curves[:, -1])} Pa)")
    check.detail = f"ramp times {cfg['mr_rates']} s{contrast}"
    ctx.records["fig9_summary"] = {"rates": cfg["mr_rates"], "ramp_curves": curves.tolist(), "final": finals}
    return [check]


# ------------------------------------------------------------------------------ fig. 10 and fig. 11

def _shear_scene(micro, b, period, cfg):
    """Field ramp (2 s) then ``sh_shear_inc`` increments of F23 = F_max sin(2 pi t / T) sampled with
    ``sh_per`` increments per period (``sh_shear_inc = sh_per / 4`` stops at the first peak)."""
    sc = scenes.cyclic_shear(period=period, F_max=cfg["sh_fmax"], b=b, cycles=1, ramp_time=2.0,
                             microstructure=micro, volume_fraction=cfg["sh_vf"], n=cfg["sh_n"],
                             increments_per_period=cfg["sh_per"], **_contrast_kw(cfg))
    if b:
        s0 = sc.steps[0]
        sc.steps[0] = SceneStep(F=s0.F, P=s0.P, duration=s0.duration, increments=cfg["sh_ramp_inc"],
                                label=s0.label, b=s0.b)
    sh = sc.steps[-1]
    n_inc = int(cfg["sh_shear_inc"])
    sc.steps[-1] = SceneStep(F=sh.F, P=sh.P, duration=float(f"{period * n_inc / cfg['sh_per']:.12g}"),
                             increments=n_inc, label="shear", waveform="sine", period=period,
                             **({"b": sh.b} if b else {}))
    return sc


def _shear_measures(res, cfg, with_field):
    """Secant shear stiffness and m3 at max |F23| / m3 at the start of the shear.

    With at least one full period sampled: the peak-to-peak secant of the last period,
    (P23(+Fmax) - P23(-Fmax)) / (2 Fmax); otherwise the secant from the start of the shear to the
    first peak, (P23(Fmax) - P23(0)) / Fmax."""
    n_shear = int(cfg["sh_shear_inc"])
    per = int(cfg["sh_per"])
    F23 = np.asarray(res.F)[:, 1, 2]
    P23 = np.asarray(res.P_mech)[:, 1, 2]
    m3 = np.asarray(res.m)[:, 2]
    start = len(F23) - 1 - n_shear  # the row at the start of the shear step
    if n_shear >= per:
        last = slice(len(F23) - per, len(F23))
        i_hi = last.start + int(np.argmax(F23[last]))
        i_lo = last.start + int(np.argmin(F23[last]))
        how = "peak-to-peak secant of the last period"
    else:
        i_hi = start + 1 + int(np.argmax(F23[start + 1:]))
        i_lo = start
        how = "secant from the start of the shear to the first peak"
    k = (P23[i_hi] - P23[i_lo]) / (F23[i_hi] - F23[i_lo])
    out = {"stiffness": float(k), "how": how, "F23": F23[start:].tolist(), "P23": P23[start:].tolist()}
    if with_field:
        m0 = m3[start]
        at_max = [i for i in range(start + 1, len(F23)) if abs(abs(F23[i]) - cfg["sh_fmax"]) < 1e-9]
        out["m_ratio_at_max"] = [float(m3[i] / m0) for i in at_max]
        out["m_ratio"] = (m3[start:] / m0).tolist()
    return out


def study_fig10(ctx):
    cfg = ctx.cfg
    cmd = ctx.command("fig10")
    b = cfg["sh_b"]
    checks = {
        "sc_k": Check("fig10_sc_stiffens", "10", f"SC {cfg['sh_vf']:.0%}: shear stiffness higher under "
                                                 f"{b * 1e3:g} mT than without field", command=cmd),
        "fcc_k": Check("fig10_fcc_softens", "10", f"FCC {cfg['sh_vf']:.0%}: shear stiffness lower under "
                                                  f"{b * 1e3:g} mT than without field", command=cmd),
        "sc_m": Check("fig11_sc_m_drops", "11", "SC: m3 at maximum shear below its value at the end of the field "
                                                "ramp", command=cmd),
        "fcc_m": Check("fig11_fcc_m_rises", "11", "FCC: m3 at maximum shear above its value at the end of the "
                                                  "field ramp", command=cmd),
    }
    summary = {}
    for micro in ("sc", "fcc"):
        for period in cfg["sh_periods"]:
            tag = f"{micro} T = {period:g} s"
            r0, e0 = solve_scene(_shear_scene(micro, 0.0, period, cfg), ctx, f"fig10 {tag} b = 0")
            r1, e1 = (None, "") if e0 else solve_scene(_shear_scene(micro, b, period, cfg), ctx,
                                                        f"fig10 {tag} b = {b * 1e3:g} mT")
            err = e0 or e1
            kc, mc = checks[f"{micro}_k"], checks[f"{micro}_m"]
            if err:
                _failed([kc, mc], f"{tag}: {err}")
                summary[tag] = {"error": err}
                break
            s0, s1 = _shear_measures(r0, cfg, False), _shear_measures(r1, cfg, True)
            summary[tag] = {"no_field": s0, "field": s1}
            rel = s1["stiffness"] / s0["stiffness"] - 1.0
            want_up = micro == "sc"
            ok_k = rel > 0 if want_up else rel < 0
            ms = s1["m_ratio_at_max"]
            ok_m = bool(ms) and (all(x < 1 for x in ms) if want_up else all(x > 1 for x in ms))
            kc.passed = ok_k if kc.passed is None else (kc.passed and ok_k)
            mc.passed = ok_m if mc.passed is None else (mc.passed and ok_m)
            kc.measured = (kc.measured + "; " if kc.measured else "") + \
                (f"T = {period:g} s: k = {s1['stiffness']:.2f} Pa (field) vs {s0['stiffness']:.2f} Pa ({rel:+.2%})")
            mc.measured = (mc.measured + "; " if mc.measured else "") + \
                (f"T = {period:g} s: m3/m3(ramp end) at max |F23| = {', '.join(f'{x:.5f}' for x in ms)}")
            kc.detail = mc.detail = (f"F23 = {cfg['sh_fmax']:g} sin(2 pi t / T), {cfg['sh_shear_inc']} increments "
                                     f"({cfg['sh_per']} per period) after a 2 s field ramp in "
                                     f"{cfg['sh_ramp_inc']} increments; k = {s0['how']}")
    ctx.records["fig10_summary"] = summary
    return list(checks.values())


# ----------------------------------------------------------------------------------------- fig. 12

def particle_displacements(rve, u):
    """Mean displacement fluctuation of every particle: nodal u (n1, n2, n3, 3) of the fe grid averaged to
    voxel centres, then over the voxels nearest to each particle centre (periodic)."""
    u = np.asarray(u)
    uc = u.copy()
    for ax in range(3):  # the trilinear field at the voxel centre: mean of the voxel's 8 nodes
        uc = 0.5 * (uc + np.roll(uc, -1, axis=ax))
    n = np.asarray(rve.shape)
    L = np.asarray(rve.size, float)
    h = L / n
    idx = np.argwhere(rve.phase > 0)
    X = (idx + 0.5) * h
    d = X[:, None, :] - np.asarray(rve.centres)[None, :, :]
    d -= L * np.round(d / L)
    owner = np.argmin(np.einsum("vpk,vpk->vp", d, d), axis=1)
    return np.array([uc[tuple(idx[owner == p].T)].mean(axis=0) for p in range(len(rve.centres))])


def chain_tilt(rve, Fbar=None, u=None):
    """Tilt (degrees) from x3 of the line through the first and last particle of the chain, deformed
    by Fbar and the particles' mean displacement fluctuations (reference tilt without them)."""
    c = np.asarray(rve.centres, float)  # in chain order (fftmre.particle_chain)
    L = np.asarray(rve.size, float)
    steps = np.diff(c, axis=0)
    steps -= L * np.round(steps / L)  # neighbours are closer than half a cell; the whole chain may not be
    d = steps.sum(axis=0)
    if d[2] < 0:
        d = -d
        first, last = len(c) - 1, 0
    else:
        first, last = 0, len(c) - 1
    if Fbar is not None:
        d = np.asarray(Fbar) @ d
        if u is not None:
            up = particle_displacements(rve, u)
            d = d + (up[last] - up[first])
    return math.degrees(math.atan2(math.hypot(d[0], d[1]), d[2]))


def study_fig12(ctx):
    cfg = ctx.cfg
    cmd = ctx.command("fig12")
    check = Check("fig12_chain_rotates", "12", f"a 3-particle chain tilted {cfg['ch_tilt']:g} deg from x3 rotates "
                                               f"toward the vertical field", command=cmd)
    sc = scenes.chain_alignment(tilt_deg=cfg["ch_tilt"], b=cfg["ch_b"], ramp_time=1.0, hold_time=cfg["ch_hold"],
                                n=cfg["ch_n"], increments=cfg["ch_ramp_inc"], **_contrast_kw(cfg))
    if not cfg["ch_viscous"]:
        # the claim is about the relaxed state, where the viscous matrix acts as its long-time elastic
        # part (mu); the viscous chain is a hard case at small sizes (bench/STABILITY.md: Newton
        # stagnates near 1e-5 at 10^3 with the backward-Euler branch)
        sc = sc.with_(materials=[dataclasses.replace(m, mu_v=0.0) for m in sc.materials])
    F, P = scenes.stress_free()
    sc.steps[1] = _hold(cfg["ch_hold"], 1.0 / max(cfg["ch_ramp_inc"], 1), cfg["ch_hold_inc"], F, P,
                        b=[0.0, 0.0, cfg["ch_b"]])
    res, err = solve_scene(sc, ctx, f"fig12 chain {cfg['ch_tilt']:g} deg, {cfg['ch_b'] * 1e3:g} mT", fields=True)
    if err:
        return _failed([check], err)
    rve = sc.build_rve()
    t0 = chain_tilt(rve)
    t_macro = chain_tilt(rve, res.F[-1])
    t1 = chain_tilt(rve, res.F[-1], res.fields["u"])
    check.passed = t1 < t0
    check.measured = (f"tilt {t0:.4f} -> {t1:.4f} deg ({t1 - t0:+.2e} deg; Fbar alone {t_macro - t0:+.2e} deg, "
                      f"F13 = {res.F[-1][0, 2]:+.2e})")
    check.detail = (f"b3 = {cfg['ch_b'] * 1e3:g} mT in 1 s, held {cfg['ch_hold']:g} s, stress free"
                    + ("" if cfg["ch_viscous"] else "; matrix at its long-time modulus (mu_v = 0)"))
    ctx.records["fig12_summary"] = {"tilt_reference": t0, "tilt_final": t1, "tilt_Fbar_only": t_macro,
                                    "F_final": np.asarray(res.F[-1]).tolist()}
    return [check]


# ---------------------------------------------------------------------------------- fig. 5 and 7

def study_fig5(ctx):
    cfg = ctx.cfg
    cmd = ctx.command("fig5")
    rate_c = Check("fig5_rate_stiffening", "5", "uniaxial compression (SC 20 %): |P33| at the end larger at the "
                                               "faster rate", gating=False, command=cmd)
    fill_c = Check("fig5_filler_stiffening", "5", "... and larger with particles than for the matrix alone",
                   gating=False, command=cmd)
    strain = cfg["uc_strain"]
    ends = {}
    for vf in (0.0, 0.2):
        for rate in cfg["uc_rates"]:
            sc = scenes.uniaxial_compression(strain=strain, rate=rate, microstructure="sc",
                                             volume_fraction=vf if vf else 0.2, n=cfg["uc_n"],
                                             increments=cfg["uc_inc"], **_contrast_kw(cfg))
            if vf == 0.0:
                sc = sc.with_(rve=fftmre.RVE.from_phase_map(np.zeros((cfg["uc_n"],) * 3, dtype=np.int8)))
            res, err = solve_scene(sc, ctx, f"fig5 vf {vf:.0%} rate {rate:g} 1/s")
            if err:
                return _failed([rate_c, fill_c], err)
            ends[(vf, rate)] = float(res.P_mech[-1][2, 2])
    slow, fast = min(cfg["uc_rates"]), max(cfg["uc_rates"])
    rate_c.passed = all(abs(ends[(vf, fast)]) > abs(ends[(vf, slow)]) for vf in (0.0, 0.2))
    rate_c.measured = "; ".join(f"vf {vf:.0%}: P33 {ends[(vf, slow)]:.1f} Pa ({slow:g}/s) vs {ends[(vf, fast)]:.1f} Pa "
                                f"({fast:g}/s)" for vf in (0.0, 0.2))
    fill_c.passed = all(abs(ends[(0.2, r)]) > abs(ends[(0.0, r)]) for r in cfg["uc_rates"])
    fill_c.measured = "; ".join(f"{r:g}/s: {ends[(0.0, r)]:.1f} Pa (matrix) vs {ends[(0.2, r)]:.1f} Pa (SC 20 %)"
                                for r in cfg["uc_rates"])
    rate_c.detail = fill_c.detail = f"F33 to {1 - strain:g}, lateral faces stress free"
    return [rate_c, fill_c]


def study_fig7(ctx):
    cfg = ctx.cfg
    cmd = ctx.command("fig7")
    check = Check("fig7_relaxation_time", "7", "relaxation time of P33 after a 5 % compression ramp in 0.1 s larger "
                                               "with particles (BCC 20 %) than for the matrix alone", gating=False,
                  command=cmd)
    out = {}
    for vf in (0.0, 0.2):
        sc = scenes.compression_relaxation(strain=0.05, ramp_time=0.1, hold_time=2.0, microstructure="bcc",
                                           volume_fraction=0.2, n=cfg["cr_n"], increments=cfg["cr_inc"],
                                           **_contrast_kw(cfg))
        F, P = scenes.uniaxial_F(0.95)
        sc.steps[1] = _hold(2.0, 0.1 / 4.0, cfg["cr_hold_inc"], F, P)
        if vf == 0.0:
            sc = sc.with_(rve=fftmre.RVE.from_phase_map(np.zeros((cfg["cr_n"],) * 3, dtype=np.int8)))
        res, err = solve_scene(sc, ctx, f"fig7 vf {vf:.0%}")
        if err:
            return _failed([check], err)
        try:
            out[vf] = fftmre.relaxation_time(res.time, np.asarray(res.P_mech)[:, 2, 2], hold_start=0.1)
        except ValueError as exc:
            return _failed([check], f"relaxation_time: {exc}")
    a, b = out[0.0], out[0.2]
    check.passed = b.t_relax > a.t_relax
    check.measured = (f"t_relax {a.t_relax:.4f} -> {b.t_relax:.4f} s ({b.t_relax / a.t_relax - 1:+.1%}), tau "
                      f"{a.tau:.4f} -> {b.tau:.4f} s ({b.tau / a.tau - 1:+.1%})")
    check.detail = "paper: up to ~40 % growth; bench/studies/viscous_study.py scans 0-30 % for SC, BCC, random"
    return [check]


STUDY_FN = {"fig5": study_fig5, "fig7": study_fig7, "fig8": study_fig8, "fig9": study_fig9, "fig10": study_fig10,
            "fig12": study_fig12}


# -------------------------------------------------------------------------------------- reporting

def table(checks):
    head = ["check", "fig.", "status", "measured", "claim"]
    rows = [[c.id, c.figure, c.status + ("" if c.gating else " (info)"), c.measured, c.claim] for c in checks]
    widths = [max(len(str(r[i])) for r in rows + [head]) for i in range(3)]
    lines = ["  ".join(str(h).ljust(w) for h, w in zip(head[:3], widths)) + "  measured"]
    for r in rows:
        lines.append("  ".join(str(v).ljust(w) for v, w in zip(r[:3], widths)) + "  " + r[3])
    return "\n".join(lines)


def markdown(checks, ctx, wall):
    out = [f"# Paper checks ({ctx.size})", "", f"`python examples/paper_checks.py "
           f"{'--full' if ctx.size == 'full' else '--size ' + ctx.size}` - {wall:.0f} s", "",
           "| check | fig. | status | measured | claim | details | reproduce |", "|---|---|---|---|---|---|---|"]
    for c in checks:
        out.append(f"| {c.id} | {c.figure} | {c.status}{'' if c.gating else ' (info)'} | {c.measured} | {c.claim} | "
                   f"{c.detail} | `{c.command}` |")
    return "\n".join(out) + "\n"


def _selection(only):
    """(studies to run, check ids to report or None) from --only (study names or check ids)."""
    if not only:
        return list(STUDIES), None
    items = [s.strip() for s in only.split(",") if s.strip()]
    studies, ids = [], set()
    for it in items:
        if it in STUDY_FN:
            studies.append(it)
            ids.update(k for k, v in CHECK_STUDY.items() if v == it)
        elif it in CHECK_STUDY:
            studies.append(CHECK_STUDY[it])
            ids.add(it)
        else:
            raise ValueError(f"unknown study or check {it!r}; studies: {', '.join(STUDIES)}; "
                             f"checks: {', '.join(CHECK_STUDY)}")
    return [s for s in STUDIES if s in studies], ids


def run_checks(size="default", only=None, echo=print, budget="size"):
    """Run the selected studies at ``size``; returns (checks, context). ``budget``: wall-clock seconds
    per solve ("size": the size's default; None or 0: unbounded)."""
    if size not in SIZES:
        raise ValueError(f"size must be one of {', '.join(SIZES)}, got {size!r}")
    studies, ids = _selection(only)
    cfg = dict(SIZES[size])
    ctx = Context(size=size, cfg=cfg, echo=echo, budget=cfg["budget"] if budget == "size" else budget)
    checks = []
    # fig8 before fig9 (fig9 quotes the fig8 rate spread); the order of STUDIES guarantees it
    for st in studies:
        echo(f"{st}:")
        try:
            got = STUDY_FN[st](ctx)
        except Exception as exc:  # a bug or an unexpected solver error: report it as a failed study
            tb = traceback.format_exc(limit=3)
            got = [Check(cid, CHECK_STUDY[cid].replace("fig", ""), "", passed=None, gating=cid not in INFO_ONLY,
                         measured="not evaluated", detail=f"{type(exc).__name__}: {exc}",
                         command=ctx.command(st)) for cid, s in CHECK_STUDY.items() if s == st]
            echo(tb)
        checks += [c for c in got if ids is None or c.id in ids]
    return checks, ctx


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog="See the module docstring "
                                 "(python -c 'import runpy' ...) or --list for the checks.")
    ap.add_argument("--full", action="store_true", help="paper scale (same as --size full)")
    ap.add_argument("--size", choices=list(SIZES), default="default")
    ap.add_argument("--only", default="", help="comma-separated studies (fig5, fig7, fig8, fig9, fig10, fig12) or "
                                               "check ids")
    ap.add_argument("--out", default=os.path.join(HERE, "paper_checks_out"),
                    help="directory for checks.json and checks.md ('' for none)")
    ap.add_argument("--budget", type=float, default=None,
                    help="wall-clock seconds per solve before it is stopped and its checks fail (default: "
                         "180 tiny, 1500 default, none full; 0: unbounded)")
    ap.add_argument("--list", action="store_true", help="list the checks and exit")
    args = ap.parse_args(argv)
    if args.list:
        print(__doc__[__doc__.index("  fig8_contraction"):__doc__.index("The exit code")].rstrip())
        return 0
    size = "full" if args.full else args.size
    try:
        _selection(args.only)
    except ValueError as exc:
        ap.error(str(exc))
    os.environ.setdefault("FFTMRE_FFT_PLANNER", "estimate")
    t0 = time.perf_counter()
    checks, ctx = run_checks(size, args.only, budget="size" if args.budget is None else args.budget)
    wall = time.perf_counter() - t0
    print()
    print(table(checks))
    gating = [c for c in checks if c.gating]
    bad = [c for c in gating if c.passed is not True]
    info = len(checks) - len(gating)
    print(f"\n{len(gating) - len(bad)}/{len(gating)} checks passed" + (f" (+{info} info rows)" if info else "")
          + f" ({size}, {wall:.0f} s)"
          + ("" if not bad else "; failed: " + ", ".join(f"{c.id} ({c.status})" for c in bad)))
    for c in bad:
        print(f"  {c.id}: {c.detail}\n    reproduce: {c.command}")
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "checks.json"), "w") as fh:
            json.dump({"size": size, "config": ctx.cfg, "wall": wall,
                       "checks": [dict(asdict(c), status=c.status) for c in checks], "records": ctx.records},
                      fh, indent=1)
        with open(os.path.join(args.out, "checks.md"), "w") as fh:
            fh.write(markdown(checks, ctx, wall))
        print(f"wrote {os.path.join(args.out, 'checks.json')} and checks.md")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
