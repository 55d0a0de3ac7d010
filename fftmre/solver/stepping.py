"""The time loop: increments, automatic cut-back and regrowth, accepted history.

``solve`` reads top to bottom: check the options (:mod:`fftmre.options`), set up the grid,
discretization, materials and preconditioner once (:func:`fftmre.cell.build_cell_problem`); then
for every nominal increment, interpolate the targets, run Newton (cutting the increment back on
failure) and record the converged state. Whatever was accepted stays in the result even when a later increment
fails for good.
"""
from __future__ import annotations

import logging
import time
import warnings

import numba
import numpy as np
from threadpoolctl import threadpool_limits

from ..cell import build_cell_problem
from ..materials import magnetic as mk
from ..grid import default_thread_count
from ..loading import LoadError, validate_steps
from ..materials.material import MU0, Material
from ..microstructure.contact import ContactWarning, closest_gap, contact_message, describe_F, first_contact
from ..options import validate_options
from ..result import Result
from .diagnosis import StabilityTrack, bifurcation_from_history, stop_cause
from .errors import ConvergenceError, NewtonFailure, Reason
from .increment import NewtonOptions, equilibrium_floor, krylov_hint, newton_solve
from .predictor import extrapolate

PREDICTOR_ORDER = {"linear": 1, "quadratic": 2}  # accepted states before the current one it uses

logger = logging.getLogger("fftmre")


def _phase_map(rve):
    phase = getattr(rve, "phase", rve)
    phase = np.asarray(phase)
    if phase.ndim != 3:
        raise ValueError(f"the RVE phase map must be 3-D, got shape {phase.shape}")
    if not np.issubdtype(phase.dtype, np.integer):
        raise ValueError(f"the RVE phase map must hold integer phase ids, got dtype {phase.dtype}")
    size = getattr(rve, "size", (1.0, 1.0, 1.0))
    return phase, size


def _check_materials(materials, phase):
    materials = list(materials)
    for i, m in enumerate(materials):
        if not isinstance(m, Material):
            raise TypeError(f"materials[{i}] is a {type(m).__name__}, expected fftmre.Material")
    ids = np.unique(phase)
    if ids.min() < 0 or ids.max() >= len(materials):
        raise ValueError(f"phase map uses ids {ids.tolist()} but only {len(materials)} materials were given; "
                         "pass one Material per phase id (materials[i] for phase i)")
    # a (matrix, particle) pair always fits (a cell may hold no particle); a material beyond the
    # largest id is a mistake (e.g. a mix-up of the phase map), never used
    n_used = max(int(ids.max()) + 1, 2)
    if len(materials) > n_used:
        raise ValueError(f"{len(materials)} materials for a phase map with ids {ids.tolist()}: "
                         f"materials[{n_used}:] match no phase and would never be used; pass one Material per "
                         "phase id (materials[i] for phase i), or check the phase map")
    return materials


def _check_fully_prescribed(steps, materials, phase):
    """With every phase incompressible, a fully prescribed Fbar must keep det = 1 at every increment."""
    if not all(materials[i].incompressible for i in np.unique(phase)):
        return
    F_prev = np.eye(3)
    known = True
    for n, s in enumerate(steps, 1):
        if s.F_given.all():
            for i in range(1, s.increments + 1):
                if not known and i < s.increments:
                    continue
                Ft = s.F_value if not known else F_prev + (s.F_value - F_prev) * i / s.increments
                d = np.linalg.det(Ft)
                if abs(d - 1.0) > 1e-9:
                    raise LoadError(
                        f"step {n}: every component of F is prescribed but det F = {d:.6g} != 1 at increment {i}, "
                        "which an incompressible RVE cannot follow; leave a component free (set it to 'x' and "
                        "prescribe P there), or give increments whose targets keep det F = 1",
                        step=n - 1, key="F")
            F_prev, known = s.F_value, True
        else:
            known = False


def solve(rve, materials, steps, *, discretization="fe", tol=1e-8, tol_J=1e-6, max_newton=30,
          max_krylov=2000, max_cutbacks=6, threads=None, fft_backend="auto", planner=None,
          fields=False, verbose=0, on_increment=None, incompressibility="mixed", penalty=50.0,
          viscous_update="backward_euler", restart=None, stress_measure="paper", coupling="monolithic",
          pressure_block="diagonal", reference_medium="auto", max_wall_time=None, particle_split=False,
          pressure_filter="auto", krylov_growth=4.0, rigid_particles="auto", predictor="quadratic",
          imperfection=None, pressure_stabilisation="auto"):
    """Solve the periodic cell problem of ``rve`` under the load ``steps``.

    Parameters
    ----------
    rve : RVE or (n1, n2, n3) integer array
        Phase map (0 = matrix, 1 = particles, ...) and cell size (m).
    materials : sequence of Material, indexed by phase id.
    steps : Step or list of Step
        Mixed macroscopic control; see :class:`fftmre.Step`.
    discretization : "fe" | "fourier"
        Trilinear voxel elements (default; robust at high contrast) or trigonometric collocation.
    tol : float
        Equilibrium and stress-control tolerance: rms strain of the reference-medium correction (-).
        An increment converges at ``max(tol, floor)``, the floor being the round-off of the
        residual at the stress and tangent the state reaches (50 eps max(mu_max, |p|) |F|^2 / mu0,
        :func:`fftmre.solver.increment.equilibrium_floor`, over the voxels outside rigid bodies;
        8.8e-7 at rest at contrast 8e7 when the particles deform, ~1e-14 when they are rigid bodies):
        ``result.info["equilibrium_floor"]`` holds, per row, the largest floor that applied.
    tol_J : float
        max |J - 1| in incompressible voxels. A MINRES solve that makes no progress at all switches
        on a coarse correction of the phases' mean pressures in the preconditioner for the rest of
        the solve and starts its increment again (``result.info["coarse_pressure"]``; e.g. an
        incompressible laminate at contrast 8e7 compressed normal to its layers, where the stiff
        layers alone resist the matrix's mean pressure; :meth:`fftmre.solver.increment.CellProblem.coarse_pressure`).
    max_newton, max_krylov : iteration bounds per increment and per Newton step (max_krylov: the
        starting bound, see ``krylov_growth``).
    krylov_growth : float >= 1 (default 4)
        A Krylov solve that stops at its bound while still converging (residual below 0.9 of its
        start) doubles the bound of the next ones, up to ``krylov_growth * max_krylov``; the bound
        stays raised for the rest of the solve (``result.info["krylov_cap"]``). A starved Newton step
        costs more than a longer solve: SC 20 %, 8^3, contrast 1e5, 20 % compression fails with
        max_krylov 400 and a fixed bound, converges with it and krylov_growth 4. 1: a fixed bound.
    pressure_stabilisation : "auto" (default) | float >= 0
        Weight delta of the pressure-jump term of ``"fe"`` with ``"mixed"`` incompressibility
        (docs/physics.md section 4.7): the constraint rows of the deformable incompressible phases
        become -(Jbar - 1) - sum over same-phase faces of delta / mu (p - p_neighbour). It removes the
        Q1-P0 pressure band that makes MINRES grow with the grid: SC 20 % at 8e7, the paper's 20
        increments to F33 = 0.8 at 32^3 take 2770 Krylov iterations instead of 14665. Homogeneous cells
        and laminates are unchanged; elsewhere the answer moves by O(h) toward the grid-converged one
        (bench/studies/STABILISED_PRESSURES.md). "auto": 1e-2 with "fe" and "mixed", else off; 0: plain
        Q1-P0 (then ``pressure_filter`` applies).
    penalty : float
        Augmented-Lagrangian modulus of the incompressibility constraint over the phase's shear
        modulus. It conditions the saddle-point system. With stabilised pressures (the default with
        "fe") it is not used: fftmre's fixed STAB_PENALTY = 10 conditions every incompressible phase,
        since a stabilised phase's converged J - 1 is not zero and gamma would enter its answer. With
        plain pressures, imposed in every voxel, it does not change the converged answer; with the pressure filter (``"auto"`` on
        even grids of an all-incompressible cell) the plane checkerboards of J - 1, which no
        filtered pressure controls, are held by the augmentation term alone, so the answer moves
        with it at ~1e-4 (SC 20 %, 8^3, 10 % shear: P13 -8.4e-5 relative from 50 to 10,
        bench/studies/RIGID_KNOBS.md); hence it counts as a physical setting in scene digests.
    max_cutbacks : int
        How many times an increment may be halved before the solve stops.
    max_wall_time : float or None
        Wall-clock budget of the whole solve (s; None: unbounded). Checked before every Newton
        iteration (each bounded by ``max_krylov``); when it runs out the solve stops at once with a
        ConvergenceError of reason "wall_time" whose result holds every converged increment (no
        cut-back: a smaller increment would not be cheaper). For ensembles and batch jobs, where
        one slow realisation must not hold up the others.
    threads : int, FFT and kernel threads (default: all cores from 48^3 voxels on, one below: fftmre.grid.PARALLEL_MIN_VOXELS).
    fft_backend, planner : see :class:`fftmre.grid.Grid`.
    fields : bool
        Keep the final local fields in ``Result.fields``: voxel-averaged F, P (Pa), pressure (Pa, the
        paper's convention P = mu F - p J F^-T), J, phase, and the displacement fluctuation u (m).
    verbose : 0, 1 (a line per increment) or 2 (a line per Newton iteration); uses logging "fftmre".
    on_increment : callable(result, k), called after every accepted nominal increment k; inside it
        ``result.current_fields()`` gives the local fields of the current state and
        ``result.checkpoint()`` a dict of arrays from which ``solve(..., restart=...)`` continues.
    viscous_update : "backward_euler" (the paper's update of Fv, default) | "exponential"
        (volume preserving). Used only in phases with mu_v > 0.
    stress_measure : "paper" (default) | "danas"
        The average stress that ``Step(P=...)`` prescribes and ``Result.P_mech`` reports under a
        field: "paper", <P_mech>, the average of the pointwise mechanical stress (docs/physics.md
        section 6); "danas", the total average stress minus the Maxwell stress of bbar in the
        surrounding vacuum, J (bbar (x) bbar - |bbar|^2 I / 2) / mu0 Fbar^-T. Without a field both
        equal the total average stress.
    coupling : "monolithic" (default) | "staggered"
        Under a field: one Newton-Krylov solve of the coupled (u, p, phi) system, or Newton steps
        alternating between the mechanical and the magnetic unknowns (for comparison).
    predictor : "quadratic" (default) | "linear" | "none"
        Start state of each increment after the first of a step: the polynomial in time through the
        step's last three (quadratic) or two (linear) accepted states, evaluated at the increment's
        end (every unknown; the prescribed Fbar components at their target; a rigid particle by its
        closest rigid motion, :mod:`fftmre.solver.predictor`), or the last accepted state ("none").
        The converged answer is the same within the tolerances; SC 20 % at 8e7, 20 increments to
        F33 = 0.8: 45-47 % fewer Krylov iterations at 16^3-32^3 (bench/studies/PREDICTOR.md). An
        increment whose predicted start fails is cut back like any failed one and solved again from
        the accepted state (``Result.info["predictor_misses"]`` counts them).
    imperfection : None (default), float in (0, 0.1], or {"amplitude": a, "seed": s}
        A load imperfection that lets a buckling follow its post-bifurcation path: a shear stress of
        magnitude ``a`` times the matrix's rest shear modulus (Pa / Pa; ``Material.rest_modulus`` of
        phase 0) added to the prescribed stress of every stress-controlled off-diagonal component
        (P_ij, i != j, free F_ij), along a direction drawn once from ``numpy.random.default_rng(s)``
        (seed 0 when only the amplitude is given; restricted to each step's free shear components and
        normalised there), ramped in over the first step that has one and held after it. Without it
        a perfect cell reaches the bifurcation on the symmetric path and either stops there (CG meets
        negative curvature; ``result.info["stop"]["bifurcation"]`` holds the bifurcation load) or carries on along the
        unstable symmetric branch (MINRES; ``result.info["bifurcation"]`` says where a shear
        compliance changed sign). With it the state leaves that path continuously; an increment whose
        converged state jumps to the opposite branch (the shear along the imperfection's direction
        changes sign) is rejected and cut back (reason ``"branch"`` if the cut-backs run out). SC 30 %,
        8^3, contrast 100, F33 -> 0.7 in 6 increments (mixed, P13 = 1e-3 mu prescribed):
        ``imperfection=0.01`` follows the buckled path to F13 = -0.39, F23 = 0.40, P33 = -5.6 kPa,
        where without it the symmetric branch reaches P33 = -21.5 kPa past a shear-compliance sign
        change at F33 = 0.9 (tests/test_stop_diagnosis.py).
        Requires a step with a stress-controlled shear component (OptionError otherwise).
    restart : dict from ``Result.checkpoint()`` of a run with the same rve, materials and steps;
        the solve continues after the checkpoint's increment (row 0 of the result is that state).

    Every keyword is checked against :data:`fftmre.options.OPTIONS` (allowed values, defaults, and
    whether the option changes the answer) before anything is built: a value outside them raises
    :class:`fftmre.options.OptionError`, a ValueError naming the option, the value and what is allowed.

    Returns
    -------
    Result. Raises ConvergenceError (with ``.result`` holding every accepted increment) when an
    increment cannot converge even after ``max_cutbacks`` halvings.

    Warns
    -----
    fftmre.microstructure.ContactWarning, before any solving, when near-rigid particles (at least
    CONTACT_CONTRAST = 1e4 times the matrix's modulus) of a sphere RVE in an incompressible matrix,
    moved affinely with the load's estimated Fbar, would touch at some increment
    (:func:`fftmre.microstructure.first_contact`): no matrix is left between them to carry the
    strain, and the solve will likely stop there (an SC 30 % lattice compressed to F33 = 0.8 meets
    its own periodic image at F33 = 2 r / a = 0.83). ``Result.info["contact_increment"]`` holds that
    increment (None without one); a ConvergenceError at or after it says so.
    """
    # every keyword above, checked against the one table of options before anything is built
    options = validate_options(**{k: v for k, v in locals().items() if k not in ("rve", "materials", "steps")})
    steps = validate_steps(steps)
    phase, size = _phase_map(rve)
    particles = (getattr(rve, "centres", None), getattr(rve, "radii", None))
    n_threads = options.run.threads or default_thread_count(phase.size, numba.config.NUMBA_NUM_THREADS)
    previous = numba.get_num_threads()
    # small grids: one thread; a parallel region costs more to synchronise than it saves there
    numba.set_num_threads(max(1, min(int(n_threads), numba.config.NUMBA_NUM_THREADS)))
    # the Krylov dot products are memory-bound: BLAS threads only compete with numba's and FFTW's
    # (measured 2-11x slower with multithreaded OpenBLAS) and make the last bits thread dependent
    blas = threadpool_limits(limits=1, user_api="blas")
    try:
        return _solve(phase, size, materials, steps, options, particles=particles)
    finally:
        blas.restore_original_limits()
        numba.set_num_threads(previous)


def _solve(phase, size, materials, steps, options, particles=(None, None)):
    """The solve of :func:`solve` with its ``options`` (fftmre.options.SolverOptions) checked."""
    form, nopt, kopt, run = options.formulation, options.newton, options.krylov, options.run
    discretization, stress_measure, viscous_update = form.discretization, form.stress_measure, form.viscous_update
    reference_medium, max_cutbacks = kopt.reference_medium, nopt.max_cutbacks
    predictor = nopt.predictor
    verbose, on_increment, restart = run.verbose, run.on_increment, run.restart
    t_setup = time.perf_counter()
    materials = _check_materials(materials, phase)
    # only the effects the load calls for: no magnetic keyword in any step, no magnetic solve
    has_field = any(s.magnetic is not None for s in steps)
    _check_fully_prescribed(steps, materials, phase)
    _imperfection_direction(form.imperfection, steps, materials, 1.0)  # its OptionError before any set-up
    contact = first_contact(*particles, size, steps, materials)
    if contact is not None:
        contact = (contact[0], contact_message(*contact))
        warnings.warn(ContactWarning(contact[1] + "; expect the solve to stop there unless the particles leave "
                                     "the affine path (buckling, rotation)"), stacklevel=3)
    if verbose and not logger.handlers:
        h = logging.StreamHandler()
        h.setFormatter(logging.Formatter("%(message)s"))
        logger.addHandler(h)
        logger.setLevel(logging.INFO)
    log = logger.info if verbose else None

    problem = build_cell_problem(phase, size, materials, options, magnetic=has_field)
    grid, model, precond, magnetic = problem.grid, problem.model, problem.precond, problem.magnetic
    if reference_medium == "auto":  # the deformed matrix's tangent pays where the particles are rigid bodies
        reference_medium = "tangent" if problem.bodies is not None and not has_field else "isotropic"
    sigma0 = model.scale
    opts = NewtonOptions(tol=nopt.tol, tol_J=nopt.tol_J, max_newton=nopt.max_newton, max_krylov=kopt.max_krylov,
                         coupling=nopt.coupling, krylov_growth=kopt.krylov_growth)
    if run.max_wall_time is not None:
        opts.deadline = t_setup + run.max_wall_time

    result = Result()
    result.info = {
        "discretization": discretization, "grid": grid.shape, "size": grid.size, "threads": grid.threads,
        "fft_backend": grid.backend, "plan_time": grid.plan_time, "stress_scale": sigma0,
        "physics": ["mechanics"] + (["incompressibility"] if model.inc_vox.size else [])
                   + ([f"viscosity ({viscous_update})"] if model.has_state else [])
                   + ([f"magnetic field (stress measure: {stress_measure})"] if has_field else []),
        "pressure_filter": problem.pfilter is not None,
        "pressure_stabilisation": problem.jumps_delta,
        "rigid_particles": problem.bodies is not None,
        "penalty": problem.model.penalty,
        "reference_medium": reference_medium,
        # particles closer than a voxel: regions joined into one body at shared nodes, and the matrix
        # voxels between two bodies whose incompressibility constraint is dropped (rigid_bodies.py)
        "rigid_bodies": None if problem.bodies is None else {
            "bodies": problem.bodies.n_bodies, "joined": problem.bodies.joined,
            "joined_nodes": problem.bodies.joined_nodes,
            "dropped_pressures": int(problem.bodies.between.sum()) if problem.has_p else 0},
        "contact_increment": contact[0] if contact is not None else None,
        "krylov_cap": opts.krylov_cap,
        "coarse_pressure": False,
    }
    units = (sigma0, magnetic.H0, magnetic.B0) if has_field else (sigma0, 1.0, 1.0)
    bias = _imperfection_direction(form.imperfection, steps, materials, sigma0)
    # the shear stress it adds in the first step (Pa), as the solve applies it
    result.info["imperfection"] = None if bias is None else {
        **form.imperfection, "P": (_imperfection_stress(bias, ~steps[0].F_given) * sigma0).tolist()}
    n_total = sum(s.increments for s in steps)
    k_restart = 0
    if restart is not None:
        k_restart = _apply_restart(problem, model, restart, n_total)
        result.info["restart_increment"] = k_restart  # row 0 of the result is this increment's state
    info0 = problem.evaluate(problem.u, problem.p, problem.Fbar)[1]  # its averages; the residual is not kept
    result.info["setup_time"] = time.perf_counter() - t_setup
    if verbose:
        logger.info(f"fftmre: {grid.shape} voxels, {discretization}, physics: {', '.join(result.info['physics'])}"
                    f"{' (pressure filter)' if problem.pfilter is not None else ''}; "
                    f"set-up {result.info['setup_time']:.2f} s (FFT plans {grid.plan_time:.2f} s)")
    t = float(restart["t"]) if restart is not None else 0.0
    P0 = np.asarray(restart["P_mech"]) if restart is not None else info0["Pmech"] * sigma0
    _record(result, problem, t, P0, dict(newton=0, krylov=0, cutbacks=0, time=0.0, norms=(0.0, 0.0, 0.0),
                                         floor=equilibrium_floor(problem)),
            units, info0, np.asarray(restart["P"]) if restart is not None else info0["Pbar"] * sigma0)
    here = {"F_start": problem.Fbar.copy(), "P_start": P0.copy(), "k": k_restart}
    stability = StabilityTrack(t, problem.Fbar, result.P[-1])  # where the tangent stops being definite
    last_st = None  # the statistics of the last accepted attempt
    result._fields_fn = lambda: _fields(problem, sigma0, phase, units)
    mag_prev = None  # (kind, scaled end value) of the last magnetic control
    result._checkpoint_fn = lambda: _checkpoint(problem, model, result, here, n_total)
    k_inc = 0
    reference_stale = True  # the tangent reference medium is not yet the start state's
    for n_step, step in enumerate(steps, 1):
        free = ~step.F_given
        k_first = k_inc + 1
        if k_inc + step.increments <= k_restart:  # the whole step is already done
            k_inc += step.increments
            if has_field and step.magnetic is not None:
                kind, value = step.magnetic
                mag_prev = (kind, value / (units[1] if kind == "H" else units[2]))
            continue
        if k_restart >= k_first:  # restarting inside this step: its start state is in the checkpoint
            F_start, P_start = np.asarray(restart["F_start"]), np.asarray(restart["P_start"]) / sigma0
        else:
            F_start = problem.Fbar.copy()
            P_start = result.P_mech[-1] / sigma0
        here["F_start"], here["P_start"] = F_start.copy(), P_start * sigma0
        F_end = np.where(step.F_given, step.F_value, 0.0)
        P_end = np.where(free, step.P_value / sigma0, 0.0) + _imperfection_stress(bias, free)
        t0, dur = t, step.duration
        if restart is not None and k_restart >= k_first:
            t0 = float(restart["t_start"])
        here["t_start"] = t0
        mag = None
        if has_field:
            mag, mag_prev = _magnetic_control(step, mag_prev, problem, units, result)
            if restart is not None and k_restart >= k_first:
                mag = (mag[0], np.asarray(restart["mag_start"]), mag[2])
            here["mag_start"] = mag[1]
        dt_nom = dur / step.increments
        dt_sub = dt_nom
        successes = 0
        # (time, state) of the accepted states of this step before the current one (the predictor's)
        history = _restart_history(restart) if restart is not None and k_restart >= k_first else []
        here["history"] = history
        for i in range(1, step.increments + 1):
            k_inc += 1
            if k_inc <= k_restart:
                continue
            t_goal = t0 + dur * i / step.increments
            agg = dict(newton=0, krylov=0, cutbacks=0, time=0.0, floor=0.0)
            while t < t_goal - 1e-12 * dur:
                t_next = min(t + dt_sub, t_goal)
                frac = (t_next - t0) / dur
                F_t = F_start + (F_end - F_start) * frac
                P_t = P_start + (P_end - P_start) * frac
                H_target = None
                if reference_medium == "tangent" and not has_field and reference_stale:
                    # the tangent of the state the increment starts from: evaluated here only at the
                    # solve's start; an accepted increment updates it from its own last evaluation
                    # (below), and a failed attempt leaves it as it was
                    problem.evaluate(problem.u, problem.p, problem.Fbar)
                    precond.update_reference(problem)
                    reference_stale = False
                if mag is None:
                    problem.set_control(free, np.where(free, P_t, 0.0), stress_measure=stress_measure)
                else:
                    kind, v0, v1 = mag
                    v_t = v0 + (v1 - v0) * frac
                    if kind == "H":
                        problem.set_control(free, np.where(free, P_t, 0.0), np.zeros(3, bool), None,
                                            stress_measure)
                        H_target = v_t
                    elif kind == "B":
                        problem.set_control(free, np.where(free, P_t, 0.0), np.ones(3, bool), v_t, stress_measure)
                    else:  # Eulerian b: <B> = det(Fbar) Fbar^-1 b, re-evaluated as Fbar moves
                        problem.set_control(free, np.where(free, P_t, 0.0), np.ones(3, bool),
                                            _lagrangian_induction(v_t), stress_measure)
                F_target = np.where(step.F_given, F_t, problem.Fbar)
                snapshot = _snapshot(problem)
                model.begin_increment(t_next - t)
                # a cut-back (opts.retry) starts its halves from the accepted state, not a prediction
                predicted = (predictor != "none" and history and not opts.retry
                             and extrapolate(problem, history[-PREDICTOR_ORDER[predictor]:], t, t_next, F_target))

                def stop_here(fail):
                    """The physical cause of a stop in this attempt (contact, a closing gap, a bifurcation)."""
                    # the last converged state, when a sub-increment converged inside the failing increment
                    last = None if t <= result.time[-1] else (t, problem.Fbar.copy(), last_st["Pbar"] * sigma0)
                    return _stop_cause(result, fail, opts, particles, grid, step, F_start, (t - t0) / dur,
                                       (t_next - t0) / dur, materials, contact, k_inc, last, stability)
                try:
                    st = newton_solve(problem, F_target, opts, log=log if verbose > 1 else None, H_target=H_target)
                    if bias is not None:
                        _check_branch(bias, free, snapshot[2], problem.Fbar, st)
                except NewtonFailure as fail:
                    result.info["krylov_cap"] = opts.krylov_cap
                    _restore(problem, snapshot)
                    if predicted and fail.reason != Reason.WALL_TIME:
                        # the path bent, or the increment is too large: again from the last accepted
                        # state, and at half the size (the cut-back below). A full-size retry cost a
                        # second failing attempt wherever the increment itself was too large (a field
                        # ramp closing a gap: ~25 min an attempt at 32^3; the 16^3 ramp reaches the same
                        # stop in 786 s CPU instead of 1025, bench/studies/PULL_IN.md), and halving where
                        # only the prediction was poor costs one sub-increment more
                        result.info["predictor_misses"] = result.info.get("predictor_misses", 0) + 1
                    if fail.reason == Reason.WALL_TIME:  # no cut-back: a smaller increment is not cheaper
                        # what made it slow, where the physics says (an increment into contact)
                        cause = stop_here(fail)
                        raise _stopped(result, t_setup, k_inc, fail,
                                       f"increment {k_inc} (t = {t:.6g} s, step {n_step}): {fail.message}",
                                       "raise max_wall_time or restart from result.checkpoint().", cause) from None
                    opts.retry = True
                    agg["cutbacks"] += 1
                    successes = 0
                    dt_sub *= 0.5
                    if verbose:
                        logger.info(f"increment {k_inc}: {fail.message}; cutting back to dt = {dt_sub:.3g} s")
                    if dt_sub < dt_nom / 2 ** max_cutbacks:
                        hint = fail.hint or (krylov_hint(opts.capped, opts.krylov_cap_max, opts.stalled)
                                             + "try smaller increments, a looser tol, or a capped particle "
                                             "stiffness.")
                        if contact is not None and k_inc >= contact[0]:
                            hint = (f"{contact[1]}: end the load before increment {contact[0]} (smaller "
                                    "increments do not help), or give the particles room (a lower volume "
                                    "fraction, or softer particles).")
                        else:
                            gap = _gap_hint(particles, grid, problem.Fbar, t)
                            hint = gap + (hint[0].upper() + hint[1:] if gap else hint)
                        reach = _progress_note(step, F_start, F_end, P_start * sigma0, P_end * sigma0,
                                               problem.Fbar, result.P_mech[-1], (t - t0) / dur,
                                               (t_next - t) / dur)
                        cause = stop_here(fail)
                        raise _stopped(result, t_setup, k_inc, fail,
                                       f"increment {k_inc} (t = {t:.6g} s, step {n_step}) did not converge after "
                                       f"{max_cutbacks} cut-backs: {fail.message}; {reach}", hint, cause) from None
                    continue
                result.info["krylov_cap"] = opts.krylov_cap
                result.info["coarse_pressure"] = problem.coarse_on
                history = (history + [(t, snapshot)])[-2:]
                here["history"] = history
                t = t_next
                if reference_medium == "tangent" and not has_field:
                    # Newton's last evaluation was at the accepted state: its tangent, before accept()
                    # moves Fv_old (re-evaluating it there cost a return map and a stress an increment)
                    precond.update_reference(problem)
                model.accept()
                if t >= t_goal - 1e-12 * dur:
                    opts.retry = False
                for key in ("newton", "krylov", "time"):
                    agg[key] += st[key]
                agg["norms"] = st["norms"]
                agg["floor"] = max(agg["floor"], st["floor"])
                agg["negative_curvature"] = agg.get("negative_curvature", 0) + st.get("negative_curvature", 0)
                last_st = st
                stability.accept(t, problem.Fbar, st["Pbar"] * sigma0, st.get("negative_curvature", 0))
                successes += 1
                if successes >= 2 and dt_sub < dt_nom:
                    dt_sub = min(2.0 * dt_sub, dt_nom)
                    successes = 0
            _record(result, problem, t, last_st["Pmech"] * sigma0, agg, units, last_st, last_st["Pbar"] * sigma0)
            here["k"] = k_inc
            if verbose:
                logger.info(f"increment {k_inc}/{n_total} t = {t:.4g} s: {agg['newton']} Newton, "
                            f"{agg['krylov']} Krylov, {agg['cutbacks']} cut-backs, {agg['time']:.2f} s, "
                            f"|J-1| {agg['norms'][1]:.1e}")
            if on_increment is not None:
                on_increment(result, k_inc)
    if run.fields:
        result.fields = _fields(problem, sigma0, phase, units)
    if model.has_state:
        result.info["max_det_Fv_error"] = model.max_det_Fv_error()
    result.info["total_time"] = time.perf_counter() - t_setup
    # a loss of stability passed on the way (negative curvature met and truncated, or a shear
    # compliance through zero): the bifurcation load, None without one
    result.info["bifurcation"] = bifurcation_from_history(result, track=stability)
    return result.finalize()


def _imperfection_direction(imperfection, steps, materials, sigma0):
    """The scaled shear stress (3, 3) of the ``imperfection`` option over all six off-diagonal
    components (restricted per step by :func:`_imperfection_stress`), or None without one."""
    if imperfection is None:
        return None
    from ..options import OptionError
    if not any((~s.F_given & ~np.eye(3, dtype=bool)).any() for s in steps):
        raise OptionError("imperfection", imperfection, "needs a step with a stress-controlled shear component "
                          "(a free off-diagonal F, its P prescribed)")
    rng = np.random.default_rng(imperfection["seed"])
    n = np.zeros((3, 3))
    n[~np.eye(3, dtype=bool)] = rng.standard_normal(6)
    return imperfection["amplitude"] * materials[0].rest_modulus / sigma0 * n / np.linalg.norm(n)


def _imperfection_stress(bias, free):
    """The imperfection's shear stress on the free off-diagonal components of a step (scaled), of the
    imperfection's magnitude there; zeros without an imperfection or a free shear component."""
    if bias is None:
        return np.zeros((3, 3))
    n = np.where(free & ~np.eye(3, dtype=bool), bias, 0.0)
    norm = float(np.linalg.norm(n))
    return n * (float(np.linalg.norm(bias)) / norm) if norm > 0 else n


def _check_branch(bias, free, F_before, F_after, st):
    """With an imperfection: a converged state whose shear along the imperfection's direction has
    changed sign since the last accepted state jumped from the branch the imperfection selects to
    the opposite one (or to the unstable symmetric path, past a bifurcation): rejected, to be cut
    back like a failed attempt."""
    n = np.where(free & ~np.eye(3, dtype=bool), bias, 0.0)
    before = float(np.sum(F_before * n))  # the shear work-conjugate to the imperfection's stress
    after = float(np.sum(F_after * n))
    if before > 0 > after:
        raise NewtonFailure(Reason.BRANCH, f"the converged state left the branch the imperfection selects (shear "
                            f"along its direction {before:.3e} -> {after:.3e}): an increment past the turn of the "
                            "post-bifurcation path", st["newton"],
                            hint="try smaller increments near the bifurcation, or a larger imperfection.")


def _progress_note(step, F_start, F_end, P_start, P_end, F_now, P_now, done, last_try):
    """How far the step got towards its target when it stopped, for the error message: the prescribed
    component that moves the most, its start, reached and end values, and the sub-increment that
    failed last. With nothing of the step converged, even the smallest sub-increment failed: the
    target is out of reach from the step's start, not merely too far for one increment."""
    dF = np.where(step.F_given, np.abs(F_end - F_start), -1.0)
    i, j = np.unravel_index(int(np.argmax(dF)), (3, 3))
    if dF[i, j] > 0:
        name, a, now, b, unit = f"F{i + 1}{j + 1}", F_start[i, j], F_now[i, j], F_end[i, j], ""
    else:
        dP = np.where(step.F_given, -1.0, np.abs(P_end - P_start))
        i, j = np.unravel_index(int(np.argmax(dP)), (3, 3))
        if not dP[i, j] > 0:
            return f"the step holds its mechanical targets (at {100 * done:.3g} % of its duration)"
        name, a, now, b, unit = f"P{i + 1}{j + 1}", P_start[i, j], P_now[i, j], P_end[i, j], " Pa"
    step_to = a + (b - a) * last_try
    if done <= 0:
        return (f"nothing of the step converged, not even its first {100 * last_try:.2g} % ({name} {a:.6g} -> "
                f"{step_to:.6g}{unit} on the way to the target {name} = {b:.6g}{unit}): the target is out of reach "
                "from the step's start state with these solver settings")
    return (f"{name} got from {a:.6g} to {now:.6g}{unit} ({100 * done:.3g} % of the step) on the way to the target "
            f"{b:.6g}{unit}; the last try, {100 * last_try:.2g} % of the step, failed")


def _stopped(result, t_setup, k_inc, fail, error, hint, cause=None):
    """Close ``result`` at its last converged increment; the ConvergenceError to raise. ``cause``: the
    (info, sentence) of :func:`_stop_cause`; the sentence goes into the message, the info into
    ``result.info["stop"]`` (always set: {"cause": "wall_time"} or "numerical" without one)."""
    stop, why = cause if cause is not None else ({"cause": "wall_time" if fail.reason == Reason.WALL_TIME
                                                  else "numerical", "increment": int(k_inc),
                                                  "reason": str(fail.reason)}, "")
    result.converged = False
    result.error = error + (f"; {why}" if why else "")
    result.info["stop_reason"] = fail.reason
    result.info["stop"] = stop
    result.info["total_time"] = time.perf_counter() - t_setup
    result.finalize()
    return ConvergenceError(f"{result.error}. The result holds every converged increment; {hint}", reason=fail.reason,
                            increment=k_inc, iteration=fail.iteration, voxel=fail.voxel, result=result)


def _stop_cause(result, fail, opts, particles, grid, step, F_start, done, tried, materials, contact, k_inc,
                last=None, stability=None):
    """(info, sentence) of the measured physical cause of a stop (:func:`fftmre.solver.diagnosis.stop_cause`):
    particle gaps at the last converged, the attempted and the extrapolated end-of-step Fbar, the
    contact load, the bifurcation load. A failure of the diagnosis itself must not hide the stop."""
    try:
        info, text = stop_cause(result, fail.reason, particles=particles, size=grid.size,
                          voxel=float(np.min(grid.voxel_size)), step=step, F_start=F_start, done=done, tried=tried,
                          incompressible=bool(materials[0].incompressible),
                          contact_increment=None if contact is None else contact[0], increment=k_inc,
                          negative_curvature_now=int(getattr(opts, "attempt", {}).get("negative_curvature", 0)),
                          last=last, track=stability)
        uzawa = int(getattr(opts, "attempt", {}).get("uzawa", 0))
        if info["cause"] == "numerical" and fail.reason == Reason.MAX_ITERATIONS and uzawa:
            # the penalty formulation's multiplier updates share the Newton bound
            info["multiplier_updates"] = uzawa
            text += (f" ({uzawa} of the {opts.max_newton} Newton iterations of the last attempt were multiplier "
                     "updates of the penalty formulation: raise max_newton, or use incompressibility='mixed')")
        return info, text
    except Exception as exc:  # pragma: no cover - the diagnosis is evidence; the stop is what matters
        logger.warning(f"fftmre: the diagnosis of the stop failed: {exc!r}")
        return {"cause": "numerical", "increment": int(k_inc), "reason": str(fail.reason),
                "diagnosis_error": repr(exc)}, ""


def _checkpoint(problem, model, result, here, n_total):
    """Everything needed to continue the solve after the last accepted increment."""
    state = {"u": problem.u.copy(), "p": problem.p.copy(), "Fbar": problem.Fbar.copy(),
             "t": np.float64(result.time[-1]), "increment": np.int64(here["k"]), "n_total": np.int64(n_total),
             "P_mech": np.array(result.P_mech[-1]), "F_start": here["F_start"].copy(),
             "P_start": np.array(here["P_start"]),
             "t_start": np.float64(here.get("t_start", 0.0)), "P": np.array(result.P[-1])}
    if problem.has_phi:
        state.update(phi=problem.phi.copy(), Hbar=problem.Hbar.copy(), mag_start=np.array(here["mag_start"]))
    history = here.get("history") or []
    if history:  # the predictor's states, so that a restarted solve takes the uninterrupted one's path
        state["history_t"] = np.array([h[0] for h in history])
        for i, name in enumerate(_HISTORY_KEYS[:len(history[0][1])]):
            state[f"history_{name}"] = np.stack([h[1][i] for h in history])
    state.update(model.state())
    return state


_HISTORY_KEYS = ("u", "p", "Fbar", "phi", "Hbar")  # the order of _snapshot


def _restart_history(restart):
    """The predictor's (time, state) list stored in a checkpoint (empty for one without it)."""
    if "history_t" not in restart:
        return []
    keys = [k for k in _HISTORY_KEYS if f"history_{k}" in restart]
    return [(float(t), [np.array(restart[f"history_{k}"][i]) for k in keys])
            for i, t in enumerate(np.atleast_1d(restart["history_t"]))]


def _apply_restart(problem, model, restart, n_total):
    need = ("u", "p", "Fbar", "t", "increment", "n_total", "P_mech", "F_start", "P_start", "t_start", "P")
    missing = [k for k in need if k not in restart]
    if missing:
        raise ValueError(f"restart checkpoint lacks {missing}; pass the dict of Result.checkpoint()")
    if int(restart["n_total"]) != n_total:
        raise ValueError(f"restart checkpoint is from a load of {int(restart['n_total'])} increments, "
                         f"this one has {n_total}: restart with the same steps")
    if np.shape(restart["u"]) != problem.u.shape:
        raise ValueError(f"restart checkpoint is for a {np.shape(restart['u'])[1:]} grid, "
                         f"this RVE is {problem.u.shape[1:]}")
    problem.u[...] = restart["u"]
    problem.p[...] = restart["p"]
    problem.Fbar = np.array(restart["Fbar"], dtype=float)
    if problem.has_phi:
        if "phi" not in restart:
            raise ValueError("restart checkpoint has no magnetic state but this load applies a field")
        problem.phi[...] = restart["phi"]
        problem.Hbar = np.array(restart["Hbar"], dtype=float)
    model.set_state(restart)
    return int(restart["increment"])


def _gap_hint(particles, grid, Fbar, t):
    """The start of a failure hint when the last converged state has left less than a voxel between two
    particles (moved affinely with its Fbar): the load itself is closing a gap the grid cannot resolve
    (a field pulling the particles together, a load the up-front contact estimate cannot foresee)."""
    gap = closest_gap(*particles, grid.size, Fbar)
    h = float(np.min(grid.voxel_size))
    if gap is None or not gap < h:
        return ""
    rest = closest_gap(*particles, grid.size, np.eye(3))
    if rest < h:  # the geometry, not the load: Q1 voxels between such particles lock
        return (f"the closest particles are {rest / h:.2f} voxel apart at rest ({gap / h:.2f} at the last converged "
                f"state, t = {t:.6g} s): the grid does not resolve the matrix between them, whose voxels then lock "
                "between the stiffer particles; refine the grid or draw the particles at least a voxel apart "
                "(fftmre.random_spheres with min_gap >= voxel edge / radius). ")
    return (f"at the last converged state (t = {t:.6g} s) the closest particles, moved affinely with Fbar ~ "
            f"{describe_F(Fbar)}, are {gap / h:.2f} voxel apart: the grid no longer resolves the matrix between "
            "them and the load is closing that gap (particles pulled into contact): end the load earlier or "
            "refine the grid. ")


def _record(result, problem, t, Pmech, agg, units, st, Ptotal=None):
    """Append the accepted state: Pmech (Pa) the controlled stress measure, Ptotal the total stress."""
    sigma0, H0, B0 = units
    row = dict(time=t, F=problem.Fbar.copy(), P=np.array(Pmech if Ptotal is None else Ptotal),
               P_mech=np.array(Pmech), newton_iterations=agg["newton"], krylov_iterations=agg["krylov"],
               cutbacks=agg["cutbacks"], wall_time=agg["time"], max_J_error=agg["norms"][1],
               residual=agg["norms"][0])
    result.info.setdefault("max_J_raw", []).append(float((st or {}).get("J_raw", agg["norms"][1])))
    result.info.setdefault("equilibrium_floor", []).append(float(agg.get("floor", 0.0)))
    # CG solves of the accepted attempts that met negative curvature (a tangent no longer positive
    # definite: the evidence of a loss of stability, fftmre.solver.diagnosis)
    result.info.setdefault("negative_curvature", []).append(int(agg.get("negative_curvature", 0)))
    if problem.has_phi and st is not None and "Bbar" in st:
        Fb = problem.Fbar
        J = np.linalg.det(Fb)
        Hs, Bs = np.asarray(st["Hbar"]), np.asarray(st["Bbar"])
        b = Fb @ Bs / J * B0
        h = np.linalg.solve(Fb.T, Hs) * H0
        row.update(H=Hs * H0, B=Bs * B0, b=b, h=h, m=b / MU0 - h)
    else:
        row.update(H=np.zeros(3), B=np.zeros(3), b=np.zeros(3), h=np.zeros(3), m=np.zeros(3))
    result.append(**row)


def _energy_density(problem):
    """Free energy density (scaled) per quadrature point (nv, nq) of the current state: each phase's
    elastic law and its viscous branch, plus the magnetic energy under a field."""
    model = problem.model
    Fp = problem.F.reshape(-1, 3, 3)
    J = np.linalg.det(Fp)
    W = np.full(J.shape, np.nan)
    for pid, mat, vox, pts in model.phases:
        W[pts] = model.laws[pid].energy(Fp[pts], mat, model.scale)
    for br in model.branches:
        pts = br["pts"]
        Fh = Fp[pts] * (J[pts] ** (-1.0 / 3.0))[:, None, None]
        Fe = Fh @ np.linalg.inv(br["Fv_old"])
        W[pts] += 0.5 * br["mat"].mu_v / model.scale * (np.einsum("mij,mij->m", Fe, Fe) - 3.0)
    if problem.has_phi:
        for pts, chi, ms in problem.magnetic.groups:
            W[pts] += mk.energy(Fp[pts], problem.H.reshape(-1, 3)[pts], chi, ms, 1.0)
    return W.reshape(problem.nv, problem.nq)


def _lagrangian_induction(b):
    """B target of an Eulerian b control (scaled), a function of the current Fbar."""
    b = np.array(b, dtype=float)
    return lambda Fbar: np.linalg.det(Fbar) * np.linalg.solve(Fbar, b.astype(Fbar.dtype))


def _magnetic_control(step, prev, problem, units, result):
    """(kind, start, end) of this step's magnetic control in scaled units, and the new 'last control'.

    A step without a magnetic keyword holds the last control; a change of kind starts from the
    current value of the new quantity, so every target is reached continuously.
    """
    sigma0, H0, B0 = units
    m = step.magnetic
    if m is None:
        if prev is None:  # no field yet: hold H = 0
            m = ("H", np.zeros(3))
        else:
            kind, v = prev
            return (kind, v, v), prev
    kind, value = m
    end = value / (H0 if kind == "H" else B0)
    if prev is not None and prev[0] == kind:
        start = prev[1]
    else:
        Hs = problem.Hbar.copy()
        Bs = np.asarray(result.B[-1]) / B0
        start = {"H": Hs, "B": Bs, "b": problem.Fbar @ Bs / np.linalg.det(problem.Fbar)}[kind]
    return (kind, np.array(start, float), end), (kind, end)


def _snapshot(problem):
    snap = [problem.u.copy(), problem.p.copy(), problem.Fbar.copy()]
    if problem.has_phi:
        snap += [problem.phi.copy(), problem.Hbar.copy()]
    return snap


def _restore(problem, snap):
    problem.u[...], problem.p[...], problem.Fbar = snap[0], snap[1], snap[2]
    if problem.has_phi:
        problem.phi[...], problem.Hbar = snap[3], snap[4]


def _fields(problem, sigma0, phase, units):
    problem.model.begin_increment(0.0)  # the accepted state itself: no further viscous flow
    R, _ = problem.evaluate(problem.u, problem.p, problem.Fbar)
    w = problem.w
    sh = problem.grid.shape
    Fv = np.tensordot(problem.F, w, axes=(1, 0))  # voxel averages (n_voxels, 3, 3)
    Pv = np.tensordot(problem.P, w, axes=(1, 0))
    if problem.bodies is not None:  # a rigid particle's stress is its reaction (its mean, per particle)
        Pv += problem.bodies.reaction_stress(R)
    Pv *= sigma0
    Jq = np.linalg.det(problem.F.reshape(-1, 3, 3)).reshape(problem.nv, problem.nq)
    J = Jq @ w
    # the reported pressure is the multiplier plus what each law's own stress form adds to it
    # (Law.pressure_shift, docs/physics.md section 4.5), per quadrature point averaged over the voxel
    model = problem.model
    Fp = problem.F.reshape(-1, 3, 3)
    shift = np.zeros(problem.nv * problem.nq)
    for pid, mat, vox, pts in model.phases:
        shift[pts] = model.laws[pid].pressure_shift(Fp[pts], mat, model.scale)
    p_paper = problem.p + shift.reshape(problem.nv, problem.nq) @ w
    p_paper[~problem.model.incompressible_mask] = 0.0
    if problem.bodies is not None:  # a rigid particle has no pressure of its own: its reaction's mean
        inside = problem.bodies.inside
        Pm = Pv[inside] / sigma0
        if problem.has_phi:  # the mechanical stress's: the field's stress there is evaluated at F = R
            Pm = Pm - np.tensordot(problem.magnetic.stress().reshape(problem.nv, problem.nq, 3, 3), w, axes=(1, 0))[inside]
        sig = np.einsum("nij,nkj->nik", Pm, Fv[inside]) / J[inside, None, None]
        # one value per body: its voxels differ only by their own stress, the round-off of F = R at
        # the particle's modulus (~1e-9 of the stress at 1e7)
        body = problem.bodies.voxel_body[inside]
        nb = problem.bodies.n_bodies
        mean = np.bincount(body, -np.trace(sig, axis1=1, axis2=2) / 3.0, nb) / np.maximum(np.bincount(body, None, nb), 1)
        p_paper[inside] = mean[body]
    energy = _energy_density(problem) @ w * sigma0
    out = {
        "F": Fv.reshape(*sh, 3, 3), "P": Pv.reshape(*sh, 3, 3), "pressure": (p_paper * sigma0).reshape(sh),
        "J": J.reshape(sh), "phase": np.asarray(phase).copy(), "u": np.moveaxis(problem.u.copy(), 0, -1),
        "energy": energy.reshape(sh),
    }
    if problem.has_phi:
        _, H0, B0 = units
        Fp = problem.F.reshape(-1, 3, 3)
        Hp = problem.H.reshape(-1, 3)
        Bp = problem.magnetic.B
        Jp = np.linalg.det(Fp)
        hq = np.linalg.solve(np.swapaxes(Fp, 1, 2), Hp[..., None])[..., 0] * H0
        bq = np.einsum("mij,mj->mi", Fp, Bp) / Jp[:, None] * B0
        vox = lambda a: np.tensordot(a.reshape(problem.nv, problem.nq, 3), w, axes=(1, 0)).reshape(*sh, 3)  # noqa: E731
        out.update(H=vox(Hp * H0), B=vox(Bp * B0), h=vox(hq), b=vox(bq), m=vox(bq / MU0 - hq))
    return out
