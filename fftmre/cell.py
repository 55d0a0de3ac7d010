"""The one set-up of the periodic cell problem: grid, discretization, material model, preconditioners.

:func:`fftmre.solve` builds its cell problem here, and so do the benchmarks and the tests that drive
the Newton loop or the Krylov solves directly: a study of the preconditioner measures the problem
``solve`` solves, not a copy of its set-up.
"""
from __future__ import annotations

import math

import numpy as np

from .discretization import SCHEMES, make_discretization
from .discretization.fe.pressure_jumps import PressureJumps
from .grid import Grid
from .materials.magnetic_model import MagneticModel
from .materials.model import MechanicsModel
from .options import SolverOptions, validate_options
from .preconditioner import MagneticPreconditioner, MechanicalPreconditioner
from .solver.increment import CellProblem

__all__ = ["build_cell_problem", "DEFAULT_DELTA", "STAB_PENALTY", "LOCKED_PENALTY"]

#: the pressure-jump weight of 'fe' with 'mixed' incompressibility (fe/pressure_jumps.py): the
#: smallest that made SC 20 %'s MINRES count flat in the grid at rest
#: (bench/studies/PRESSURE_STABILISATION.md); it moves SC 20 %'s modulus by -0.59 % at 32^3, toward
#: the grid-converged value (bench/studies/STABILISED_PRESSURES.md)
DEFAULT_DELTA = 1e-2
#: the augmentation modulus / shear modulus of every incompressible phase with stabilised pressures
#: (``penalty`` sets it for plain ones): SC 20 % at 8e7, 12^3 / 24^3 at rest, 67 / 90 MINRES iterations
#: against 76 / 98 without augmentation and 135 / 188 at 50; without it a laminate under a field
#: converges to a slightly deformed state (1e-5 off its closed form)
STAB_PENALTY = 10.0
#: the augmentation of the matrix voxels whose J stiff particles set (their pressures stay plain)
LOCKED_PENALTY = 1000.0


def build_cell_problem(phase, size, materials, options=None, *, magnetic=False):
    """The cell problem of ``solve`` at rest (u = 0, Fbar = I), before any load.

    Parameters
    ----------
    phase : (n1, n2, n3) integer array of phase ids, each with a material.
    size : (3,) cell edge lengths (m).
    materials : sequence of fftmre.Material indexed by phase id, as :func:`fftmre.solve` has
        checked them (type, one per id).
    options : fftmre.options.SolverOptions, a dict of :func:`fftmre.solve` keywords, or None
        (the defaults). Of them, the formulation, ``penalty``, ``pressure_block``,
        ``particle_split``, ``rigid_particles``, ``threads`` (FFT threads), ``fft_backend`` and ``planner`` shape the set-up.
    magnetic : bool
        Add the magnetic model and its preconditioner (a load with a field).

    Returns
    -------
    fftmre.solver.increment.CellProblem; ``problem.model.scale`` is the stress unit (Pa): the
    softest present phase's rest modulus, in which the problem is written.
    """
    if not isinstance(options, SolverOptions):
        options = validate_options(**(options or {}))
    form, run = options.formulation, options.run
    phase = np.asarray(phase)
    present = np.unique(phase)
    sigma0 = min(materials[i].rest_modulus for i in present)  # stress unit: the softest phase
    grid = Grid(phase.shape, size, threads=run.threads, backend=run.fft_backend, planner=run.planner)
    if grid.backend == "pyfftw":
        grid.prepare(*SCHEMES[form.discretization].fft_components)  # the components its preconditioners transform
    disc = make_discretization(form.discretization, grid)
    beta = options.formulation.penalty
    model = MechanicsModel(materials, phase, disc.nq, disc.weights, sigma0, penalty=beta,
                           viscous_update=form.viscous_update)
    delta = _stabilisation(form, model, disc)
    local = model.ref_modulus * model.incompressible_mask  # the pressure block's scaling (per voxel)
    locked = None
    if model.inc_vox.size and delta:
        # stabilised pressures: one fixed augmentation STAB_PENALTY in every incompressible phase,
        # not the user's penalty. J - 1 = -G p at the solution of a stabilised phase, so gamma enters its
        # answer (the jump term acts as c G (I + gamma c G)^-1): a fixed gamma keeps the discrete problem
        # one (SC 20 %, 12^3, 2 % compression: P33 moved by 1.2 % from penalty 10 to 1000 with the
        # user's), on the equilibrium shear modulus there so that a relaxed viscous branch is no branch
        model.penalty = STAB_PENALTY
        model.gamma[model.inc_vox] *= STAB_PENALTY / beta
        for pid, vox in PressureJumps.phases(model):
            mat = materials[pid]
            model.gamma[vox] = STAB_PENALTY * mat.elastic_law.rest_shear(mat) / sigma0
        # the matrix voxels the term leaves out because stiff particles set their J (a gap under a
        # voxel) keep a plain pressure whose Schur complement the particles' stiffness makes tiny: a
        # large augmentation with the matching pressure scaling conditions them (J = 1 exactly there,
        # so it does not change the answer). 12^3, contrast 1e3, 0.42-voxel gaps: 27482 MINRES
        # iterations instead of 99537 (plain pressures: 47892). Not where rigid bodies drop the
        # pressure (_release_dropped)
        clusters = disc.rigid_clusters(model.ref_modulus.reshape(grid.shape))
        if clusters is not None:
            locked = np.zeros(model.n_voxels, bool)
            for _, vox in PressureJumps.phases(model):
                locked[vox] = True
            locked &= disc.locked_voxels(clusters).ravel()
            model.gamma[locked] *= LOCKED_PENALTY / STAB_PENALTY
            local[locked] *= (LOCKED_PENALTY + 4.0 / 3.0) / (STAB_PENALTY + 4.0 / 3.0)
        lam0, gamma0 = -2.0 / 3.0, STAB_PENALTY
    elif model.inc_vox.size:  # incompressible matrix: deviatoric reference + gamma on the mean dilatation
        lam0, gamma0 = -2.0 / 3.0, beta
    else:  # compressible phases only: a plain isotropic reference with the softest phase's ratio
        lam0, gamma0 = _reference_lambda(materials, present, sigma0), 0.0
    precond = MechanicalPreconditioner(disc, 1.0, local, lam0=lam0, gamma0=gamma0,
                                       pressure_block=options.krylov.pressure_block)
    mag = mprecond = None
    if magnetic:
        mag = MagneticModel(model.phases, grid.n_voxels * disc.nq, sigma0)
        mprecond = MagneticPreconditioner(disc, mag.reference_permeability())
    problem = CellProblem(disc, model, precond, mu0=1.0, mixed=form.incompressibility == "mixed",
                          particle_split=options.krylov.particle_split, pressure_filter=form.pressure_filter,
                          pressure_stabilisation=delta,
                          magnetic=mag, magnetic_precond=mprecond, rigid_particles=form.rigid_particles)
    if locked is not None and problem.bodies is not None:
        _release_dropped(problem, locked)
    return problem


def _release_dropped(problem, locked):
    """Back to STAB_PENALTY on the locked voxels whose pressure the rigid bodies drop.

    There J = 1 is no longer a constraint (the bodies' relative motion sets J) and the augmentation is
    the voxel's only resistance to a change of volume: LOCKED_PENALTY made it a near-incompressible
    voxel again, the locking the dropped constraint removes, and the answer depended on it. The paper's
    20 spheres with one-voxel gaps at 16^3, 8e7, F33 = 0.91: P33 -1588 Pa at 1000, -968 at 10, -694 on
    the same spheres at 32^3 (gaps >= 2 voxels); F33 reached 0.91 and 0.82
    (bench/studies/LOCKED_PENALTY.md).
    """
    dropped = locked & problem.bodies.between
    if not dropped.any():
        return
    problem.model.gamma[dropped] *= STAB_PENALTY / LOCKED_PENALTY
    f = (STAB_PENALTY + 4.0 / 3.0) / (LOCKED_PENALTY + 4.0 / 3.0)  # the pressure block's scaling with it
    problem.precond.s.reshape(-1)[dropped] *= math.sqrt(f)
    problem.precond.pdiag[dropped] *= f


def _stabilisation(form, model, disc):
    """The pressure-jump weight delta of the cell (0: none): 'auto' gives DEFAULT_DELTA where the
    scheme's pressures have a spurious band (fe), the constraint is mixed and an incompressible
    phase exists."""
    delta = form.pressure_stabilisation
    applies = (form.incompressibility == "mixed" and model.inc_vox.size > 0
               and disc.pressure_jumps is not None)
    if delta == "auto":
        return DEFAULT_DELTA if applies else 0.0
    if delta and not applies:
        raise ValueError("pressure_stabilisation > 0 needs discretization 'fe', incompressibility 'mixed' and an "
                         "incompressible phase; pass pressure_stabilisation=0")
    return float(delta)


def _reference_lambda(materials, present, sigma0):
    """Lame lambda (scaled) of the softest present phase, as the reference medium's."""
    soft = min((materials[i] for i in present), key=lambda m: m.rest_modulus)
    bulk = soft.elastic_law.rest_bulk(soft)
    return max(bulk - 2.0 * soft.mu / 3.0, 0.0) / sigma0
