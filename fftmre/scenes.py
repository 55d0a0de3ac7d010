"""Ready-made scenes: the load cases of the reference study (its sections 4.2-4.6 and 5).

Each function returns a :class:`fftmre.scene.Scene`; ``examples/<name>.toml`` holds the same scene
(``examples/<name>_full.toml`` its ``full=True`` variant). Run one with ``scene.run("out.h5")`` or
``fftmre run examples/<name>.toml``.

Default resolution is small (12^3-16^3 voxels, particle shear modulus capped at ``contrast`` = 1e3
times the matrix's) so that a run takes minutes on a laptop; ``full=True`` gives the paper's
particle modulus (81.78 GPa, contrast ~8e7) on 32^3-64^3 grids with finer time steps.

Mixed control (``"x"`` = free): with stress-free lateral faces the lower triangle of F is fixed to
0 (no rigid rotation) and the stresses of the upper triangle and the diagonal are 0.
"""
from __future__ import annotations

from .materials.material import paper_materials
from .scene import Scene, SceneStep, graded_growth

__all__ = ["uniaxial_compression", "compression_relaxation", "magnetostriction", "magnetic_relaxation",
           "cyclic_shear", "chain_alignment", "random_ensemble", "random_magnetostriction_ensemble", "all_scenes", "uniaxial_F", "stress_free", "fixed_F", "simple_shear",
           "hold"]

X = "x"
DEFAULT_CONTRAST = 1e3


# ------------------------------------------------------------------------- mixed-control masks


def uniaxial_F(F33):
    """(F, P) of eq. 34: F33 prescribed, lateral faces stress free, lower triangle of F zero."""
    return ([[X, X, X], [0, X, X], [0, 0, F33]],
            [[0, 0, 0], [X, 0, 0], [X, X, X]])


def stress_free():
    """(F, P) of eq. 35: every stress of the upper triangle and diagonal zero, lower triangle of F zero."""
    return ([[X, X, X], [0, X, X], [0, 0, X]],
            [[0, 0, 0], [X, 0, 0], [X, X, 0]])


def fixed_F(F=((1, 0, 0), (0, 1, 0), (0, 0, 1))):
    """(F, P) of eq. 36: every component of F prescribed (default F = I)."""
    return ([list(r) for r in F], [[X, X, X], [X, X, X], [X, X, X]])


def simple_shear(F23):
    """(F, P) of eq. 37: F23 prescribed, F13 = F21 = F31 = F32 = 0, F33 = 1, P11 = P12 = P22 = 0."""
    return ([[X, X, 0], [0, X, F23], [0, 0, 1]],
            [[0, 0, X], [X, 0, X], [X, X, X]])


def hold(duration, first, increments, *, F, P, label="hold", **magnetic):
    """A hold step of ``duration`` s whose increments grow geometrically from ``first`` s: fine where
    a relaxation is fast, coarse where it has settled."""
    g = float(f"{graded_growth(duration, first, increments):.6g}")
    return SceneStep(F=F, P=P, duration=float(f"{duration:.12g}"), increments=increments, label=label,
                     growth=g, **magnetic)


# ----------------------------------------------------------------------------------- helpers


def _rve(microstructure, volume_fraction, n, particles=20, seed=0):
    m = str(microstructure).lower()
    if m in ("sc", "bcc", "fcc"):
        return {"kind": "lattice", "lattice": m, "volume_fraction": volume_fraction, "n": n}
    if m == "random":
        return {"kind": "random", "volume_fraction": volume_fraction, "n": n, "particles": particles,
                "min_gap": 0.1, "seed": seed}
    raise ValueError(f"microstructure must be 'sc', 'bcc', 'fcc' or 'random', got {microstructure!r}")


def _grid(microstructure, n, full):
    if n is not None:
        return n
    random = str(microstructure).lower() == "random"
    return (64 if random else 32) if full else (16 if random else 12)


def _materials(full, contrast):
    matrix, particle = paper_materials()
    if not full:
        particle = particle.with_(mu=contrast * matrix.mu)
    return [matrix, particle]


def _name(base, full):
    return base + ("_full" if full else "")


def _scale(note, full, contrast):
    if full:
        return f"{note}\nPaper scale: particle modulus of Table 1 (contrast ~8e7)."
    return f"{note}\nSmall default: particle modulus capped at {contrast:g} x the matrix's (full=True: paper scale)."


# --------------------------------------------------------------------------------- the scenes


def uniaxial_compression(strain=0.2, rate=0.1, *, microstructure="sc", volume_fraction=0.2, n=None,
                         increments=None, contrast=DEFAULT_CONTRAST, full=False):
    """Uniaxial compression at a constant nominal strain rate (eq. 34, figures 5, 6, A.1, A.2).

    F33 goes from 1 to 1 - ``strain`` in ``strain / rate`` seconds with stress-free lateral faces.
    ``rate`` (1/s): the paper compares three rates; run one scene per rate and overlay them with
    ``fftmre plot a.h5 b.h5 c.h5``.
    """
    if not (0 < strain < 1) or not rate > 0:
        raise ValueError(f"need 0 < strain < 1 and rate > 0, got strain = {strain}, rate = {rate}")
    F, P = uniaxial_F(1.0 - strain)
    inc = increments or (40 if full else 10)
    return Scene(
        name=_name("uniaxial_compression", full),
        description=_scale(f"Uniaxial compression by {strain:g} at {rate:g} 1/s, stress-free lateral faces "
                           f"(reference study eq. 34, figs. 5-6). Check: the stress-stretch curve stiffens "
                           f"with the rate and with the particle content.", full, contrast),
        rve=_rve(microstructure, volume_fraction, _grid(microstructure, n, full)),
        materials=_materials(full, contrast),
        steps=[SceneStep(F=F, P=P, duration=float(f"{strain / rate:.12g}"), increments=inc, label="ramp")],
        output={"fields": "all", "every": 0})


def compression_relaxation(strain=0.05, ramp_time=0.1, hold_time=2.0, *, microstructure="bcc",
                           volume_fraction=0.2, n=None, increments=None, contrast=DEFAULT_CONTRAST, full=False):
    """Compression ramp then hold at fixed stretch (section 4.3, figure 7).

    F33 to 1 - ``strain`` in ``ramp_time``, lateral faces stress free, then held for ``hold_time``
    (default 2 s, ~20 small-strain relaxation times of the matrix) in steps that double in length.
    Check: the characteristic relaxation time of P33 grows with the particle content (up to ~40 %).
    """
    F, P = uniaxial_F(1.0 - strain)
    ramp_inc = increments or (20 if full else 5)
    hold_step = hold(hold_time, ramp_time / (8 if full else 4), 40 if full else 12, F=F, P=P)
    return Scene(
        name=_name("compression_relaxation", full),
        description=_scale(f"Compression by {strain:g} in {ramp_time:g} s, then hold for {hold_time:g} s "
                           f"(reference study sec. 4.3, fig. 7). Check: the relaxation time of P33 grows "
                           f"with the particle volume fraction.", full, contrast),
        rve=_rve(microstructure, volume_fraction, _grid(microstructure, n, full)),
        materials=_materials(full, contrast),
        steps=[SceneStep(F=F, P=P, duration=ramp_time, increments=ramp_inc, label="ramp")] + [hold_step],
        output={"fields": "all", "every": 0})


def magnetostriction(b=15e-3, ramp_time=0.15, hold_factor=100.0, *, microstructure="sc", volume_fraction=0.2,
                     n=None, increments=None, contrast=DEFAULT_CONTRAST, full=False):
    """Stress-free RVE under an Eulerian field ramp then hold (eq. 35, figures 8, A.4).

    b = (0, 0, ``b`` t / ``ramp_time``) (T) with every mechanical stress of the upper triangle and
    diagonal zero; then ``b`` is held for ``hold_factor * ramp_time``.
    Check: the RVE contracts along the field; the stretch at the end of the ramp is lower for faster
    ramps and the steady state is the same for all rates.
    """
    F, P = stress_free()
    ramp_inc = increments or (20 if full else 10)
    hold_step = hold(hold_factor * ramp_time, ramp_time / (10 if full else 5), 40 if full else 14, F=F, P=P,
                     b=[0.0, 0.0, b])
    return Scene(
        name=_name("magnetostriction", full),
        description=_scale(f"Magnetostriction: b3 ramped to {b * 1e3:g} mT in {ramp_time:g} s, held "
                           f"{hold_factor:g} x as long, stress free (reference study eq. 35, fig. 8). Check: "
                           f"contraction along the field, lower stretch at the end of faster ramps, the same "
                           f"steady state for every rate.", full, contrast),
        rve=_rve(microstructure, volume_fraction, _grid(microstructure, n, full)),
        materials=_materials(full, contrast),
        steps=[SceneStep(F=F, P=P, duration=ramp_time, increments=ramp_inc, label="ramp", b=[0.0, 0.0, b])]
        + [hold_step],
        output={"fields": "all", "every": 0})


def magnetic_relaxation(b=15e-3, ramp_time=0.15, hold_factor=100.0, *, microstructure="bcc", volume_fraction=0.2,
                        n=None, increments=None, contrast=DEFAULT_CONTRAST, full=False):
    """Field ramp then hold at F = I (eq. 36, figures 9, A.5).

    b = (0, 0, ``b`` t / ``ramp_time``) with every component of F fixed to the identity, then hold.
    Check: the stress history is nearly independent of the ramp rate.
    """
    F, P = fixed_F()
    ramp_inc = increments or (20 if full else 10)
    hold_step = hold(hold_factor * ramp_time, ramp_time / (10 if full else 5), 40 if full else 14, F=F, P=P,
                     b=[0.0, 0.0, b])
    return Scene(
        name=_name("magnetic_relaxation", full),
        description=_scale(f"Magnetic relaxation: b3 ramped to {b * 1e3:g} mT in {ramp_time:g} s at F = I, "
                           f"held {hold_factor:g} x as long (reference study eq. 36, fig. 9). Check: the "
                           f"stress is nearly rate independent.", full, contrast),
        rve=_rve(microstructure, volume_fraction, _grid(microstructure, n, full)),
        materials=_materials(full, contrast),
        steps=[SceneStep(F=F, P=P, duration=ramp_time, increments=ramp_inc, label="ramp", b=[0.0, 0.0, b])]
        + [hold_step],
        output={"fields": "all", "every": 0})


def cyclic_shear(period=1.0, F_max=0.1, b=None, *, cycles=3, ramp_time=2.0, microstructure="sc",
                 volume_fraction=0.3, n=None, increments_per_period=None, contrast=DEFAULT_CONTRAST, full=False):
    """Slow field ramp, then shear cycles F23 = ``F_max`` sin(2 pi t / ``period``) (eq. 37, figs. 10-11).

    b = (0, 0, ``b``) is reached in ``ramp_time`` (slow against the ~0.1 s relaxation time) and held
    while ``cycles`` shear periods are applied, each sampled by ``increments_per_period`` increments.
    ``b`` defaults to 50 mT (15 mT for random microstructures, as in the paper); the paper uses periods
    of 1 s and 0.1 s; ``b=0`` gives the field-free reference loop.
    Check: under 50 mT SC stiffens and FCC softens in shear; the magnetization of SC drops and that of
    FCC rises at maximum shear.
    """
    if b is None:
        b = 15e-3 if str(microstructure).lower() == "random" else 50e-3
    per = increments_per_period or (40 if full else 16)
    steps = []
    mag = {"b": [0.0, 0.0, float(b)]} if b else {}
    F0, P0 = simple_shear(0.0)
    if b:
        steps.append(SceneStep(F=F0, P=P0, duration=ramp_time, increments=20 if full else 8, label="field ramp",
                               **mag))
    F1, P1 = simple_shear(F_max)
    steps.append(SceneStep(F=F1, P=P1, duration=float(f"{cycles * period:.12g}"), increments=cycles * per, label="shear",
                           waveform="sine", period=period, **mag))
    tag = f"{period:g}s".replace(".", "p")
    return Scene(
        name=_name(f"cyclic_shear_{tag}", full),
        description=_scale(f"Cyclic shear: b3 ramped to {b * 1e3:g} mT in {ramp_time:g} s, then {cycles} cycles "
                           f"of F23 = {F_max:g} sin(2 pi t / {period:g} s) (reference study eq. 37, figs. "
                           f"10-11). Check: SC stiffens and FCC softens under the field; the magnetization of "
                           f"SC drops and of FCC rises at maximum shear.", full, contrast),
        rve=_rve(microstructure, volume_fraction, _grid(microstructure, n, full)),
        materials=_materials(full, contrast),
        steps=steps,
        output={"fields": "all", "every": max(1, per // 4)})


def chain_alignment(tilt_deg=15.0, b=50e-3, *, ramp_time=1.0, hold_time=10.0, particles=3, volume_fraction=0.05,
                    n=None, increments=None, contrast=DEFAULT_CONTRAST, full=False):
    """A tilted chain of ``particles`` spheres under a vertical field, stress free (section 5, figure 12).

    The chain is tilted by ``tilt_deg`` from x3 towards x1 (the paper: 5 to 30 degrees); b3 is
    ramped to ``b`` in ``ramp_time`` and held for ``hold_time``.
    Check: the chain rotates toward the field (see the displacement field u of the snapshots).
    """
    F, P = stress_free()
    nn = n or (48 if full else 16)
    inc = increments or (20 if full else 10)
    mag = {"b": [0.0, 0.0, float(b)]}
    hold_step = hold(hold_time, ramp_time / (10 if full else 5), 30 if full else 10, F=F, P=P, **mag)
    return Scene(
        name=_name("chain_alignment", full),
        description=_scale(f"A chain of {particles} spheres tilted {tilt_deg:g} deg from x3, b3 ramped to "
                           f"{b * 1e3:g} mT in {ramp_time:g} s and held {hold_time:g} s, stress free (reference "
                           f"study sec. 5, fig. 12). Check: the chain rotates toward the field.", full, contrast),
        rve={"kind": "chain", "volume_fraction": volume_fraction, "n": nn, "particles": particles,
             "tilt_deg": float(tilt_deg), "axis": 2, "gap": 0.1},
        materials=_materials(full, contrast),
        steps=[SceneStep(F=F, P=P, duration=ramp_time, increments=inc, label="ramp", **mag)] + [hold_step],
        output={"fields": "all", "every": max(1, inc // 2)})


def random_ensemble(strain=0.2, rate=0.1, *, realisations=None, particles=None, volume_fraction=0.2, min_gap=None,
                    n=None, increments=None, base_seed=0, full=False):
    """The Monte-Carlo study of random RVEs: ``realisations`` random packings under the paper's
    uniaxial compression (``strain`` at ``rate`` 1/s, eq. 34), at the paper's particle modulus.

    Scene with an ``[ensemble]`` table (seeds from :func:`fftmre.ensemble.default_seeds` of
    ``base_seed``); ``fftmre run`` writes one ensemble HDF5 file with every realisation's histories
    and ``fftmre info`` prints the mean, std, cv and 95 % CI per quantity.
    ``full=True``: the paper's study, 16 realisations of 20 spheres, c = 0.2, minimum surface gap
    0.1 r, 32^3 voxels, 40 increments. Default: 4 realisations of 4 spheres at 12^3 with a gap of
    0.4 r (1.1 voxel), 5 increments, a minute on one core.
    """
    k, particles, gap, nn, note = _ensemble_geometry(realisations, particles, volume_fraction, min_gap, n, full)
    F, P = uniaxial_F(1.0 - strain)
    inc = increments or (40 if full else 5)
    return Scene(
        name=_name("random_ensemble", full),
        description=(f"Monte-Carlo ensemble: {k} random RVEs under uniaxial compression by {strain:g} at {rate:g} 1/s "
                     f"(reference study eq. 34, random microstructures). Check: the spread (cv, 95 % CI) of P33 "
                     f"over the realisations.\n{note}"),
        rve={"kind": "random", "volume_fraction": volume_fraction, "n": nn, "particles": particles, "min_gap": gap},
        materials=_materials(True, DEFAULT_CONTRAST),
        steps=[SceneStep(F=F, P=P, duration=float(f"{strain / rate:.12g}"), increments=inc, label="ramp")],
        ensemble={"realisations": k, "base_seed": base_seed})


def random_magnetostriction_ensemble(b=15e-3, ramp_time=0.15, hold_factor=100.0, *, realisations=None,
                                     particles=None, volume_fraction=0.2, min_gap=None, n=None, base_seed=0,
                                     full=False):
    """The Monte-Carlo study of random RVEs under the paper's stress-free magnetostriction (eq. 35,
    figures 8-9): b3 ramped to ``b`` (T) in ``ramp_time`` s, then held ``hold_factor`` x as long.

    Same realisations as :func:`random_ensemble` (same seeds and geometry); the paper's claim to
    check is a scatter under 10 % of the magnetization. ``full=True``: 16 realisations of 20
    spheres, c = 0.2, gap 0.1 r, 32^3, 20 ramp and 40 hold increments.
    """
    k, particles, gap, nn, note = _ensemble_geometry(realisations, particles, volume_fraction, min_gap, n, full)
    F, P = stress_free()
    hold_step = hold(hold_factor * ramp_time, ramp_time / (10 if full else 5), 40 if full else 5, F=F, P=P,
                     b=[0.0, 0.0, b])
    return Scene(
        name=_name("random_magnetostriction_ensemble", full),
        description=(f"Monte-Carlo ensemble: {k} random RVEs, stress free, b3 ramped to {b * 1e3:g} mT in "
                     f"{ramp_time:g} s and held {hold_factor:g} x as long (reference study eq. 35, figs. 8-9, "
                     f"random microstructures). Check: the spread (cv, 95 % CI) of m3 and F33 over the "
                     f"realisations (the paper: under 10 % in magnetization).\n{note}"),
        rve={"kind": "random", "volume_fraction": volume_fraction, "n": nn, "particles": particles, "min_gap": gap},
        materials=_materials(True, DEFAULT_CONTRAST),
        steps=[SceneStep(F=F, P=P, duration=ramp_time, increments=20 if full else 5, label="ramp",
                         b=[0.0, 0.0, b]), hold_step],
        ensemble={"realisations": k, "base_seed": base_seed})


def _ensemble_geometry(realisations, particles, volume_fraction, min_gap, n, full):
    """Realisations, spheres, gap (in r), grid and the scale note of the ensemble scenes."""
    k = realisations or (16 if full else 4)
    particles = particles or (20 if full else 4)
    gap = min_gap if min_gap is not None else (0.1 if full else 0.4)
    nn = n or (32 if full else 12)
    if full:
        note = (f"Paper scale: {k} realisations of {particles} spheres, c = {volume_fraction:g}, gap >= {gap:g} r, "
                f"{nn}^3 voxels, particle modulus of Table 1 (contrast ~8e7); the gaps are under two voxels at "
                f"this grid, so the voxels cut by particle surfaces become partial-volume phases (rve "
                f"voxelisation = \"auto\"; bench/studies/SUBVOXEL_GAPS.md).")
    else:
        note = (f"Small default: {k} realisations of {particles} spheres at {nn}^3, gap >= {gap:g} r, particle "
                f"modulus of Table 1 (real contrast, rigid particles); full=True: the paper's study.")
    return k, particles, gap, nn, note


def all_scenes(full=False):
    """Every ready-made scene at its defaults ({file stem: Scene}), as written to examples/."""
    out = {}
    for s in (uniaxial_compression(full=full), compression_relaxation(full=full), magnetostriction(full=full),
              magnetic_relaxation(full=full), cyclic_shear(period=1.0, full=full),
              cyclic_shear(period=0.1, full=full), chain_alignment(full=full), random_ensemble(full=full),
              random_magnetostriction_ensemble(full=full)):
        out[s.name] = s
    return out
