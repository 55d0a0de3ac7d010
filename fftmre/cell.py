"""The one set-up of the periodic cell problem: grid, discretization, material model, preconditioners.

:func:`fftmre.solve` builds its cell problem here, and so do the benchmarks and the tests that drive
the Newton loop or the Krylov solves directly: a study of the preconditioner measures the problem
``solve`` solves, not a copy of its set-up.
"""
from __future__ import annotations

import numpy as np

from .discretization import SCHEMES, make_discretization
from .grid import Grid
from .materials.magnetic_model import MagneticModel
from .materials.model import MechanicsModel
from .options import SolverOptions, validate_options
from .preconditioner import MagneticPreconditioner, MechanicalPreconditioner
from .solver.increment import CellProblem

__all__ = ["build_cell_problem"]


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
    if model.inc_vox.size:  # incompressible matrix: deviatoric reference + gamma on the mean dilatation
        lam0, gamma0 = -2.0 / 3.0, beta
    else:  # compressible phases only: a plain isotropic reference with the softest phase's ratio
        lam0, gamma0 = _reference_lambda(materials, present, sigma0), 0.0
    precond = MechanicalPreconditioner(disc, 1.0, model.ref_modulus * model.incompressible_mask,
                                       lam0=lam0, gamma0=gamma0, pressure_block=options.krylov.pressure_block)
    mag = mprecond = None
    if magnetic:
        mag = MagneticModel(model.phases, grid.n_voxels * disc.nq, sigma0)
        mprecond = MagneticPreconditioner(disc, mag.reference_permeability())
    return CellProblem(disc, model, precond, mu0=1.0, mixed=form.incompressibility == "mixed",
                       particle_split=options.krylov.particle_split, pressure_filter=form.pressure_filter,
                       magnetic=mag, magnetic_precond=mprecond, rigid_particles=form.rigid_particles)


def _reference_lambda(materials, present, sigma0):
    """Lame lambda (scaled) of the softest present phase, as the reference medium's."""
    soft = min((materials[i] for i in present), key=lambda m: m.rest_modulus)
    bulk = soft.elastic_law.rest_bulk(soft)
    return max(bulk - 2.0 * soft.mu / 3.0, 0.0) / sigma0
