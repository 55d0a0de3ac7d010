"""fftmre: FFT-based homogenization of soft magnetorheological elastomers on voxel RVEs.

Public API: microstructures (lattice, laminate, single_sphere, random_spheres, particle_chain),
materials (Material, paper_materials), loads (Step), the solver (solve), the magnetic-only solve
(solve_magnetic), Monte-Carlo ensembles (ensemble), scenes (Scene, load_scene, scenes), outputs
(read_result) and analysis (relaxation_time, held_field_response). All quantities are SI: Pa, s, T, A/m, m.
"""
import os

# numba's OpenMP threads must sleep, not spin, between parallel regions: each Krylov iteration
# alternates numba kernels with FFTW's own threads and serial vector updates, and a spinning OpenMP
# thread takes the core they need (SC 20 % at 64^3 on 2 threads: fe 61 ms an iteration spinning,
# 41 ms sleeping, 69 ms on one thread; bench/CORE.md). Read when the OpenMP runtime starts, so it is
# set before anything imports numba; a value the user set is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from . import scenes  # noqa: E402
from ._version import __version__  # noqa: F401  (fftmre.__version__)
from .analysis import relaxation_time
from .calibrate import calibrate_matrix
from .ensemble import EnsembleResult, ensemble
from .loading import LoadError, Step
from .magnetostatics import solve_magnetic
from .materials import MU0, Material, paper_materials
from .microstructure import RVE, laminate, lattice, particle_chain, random_spheres, single_sphere
from .output import read_result
from .pull_in import held_field_response
from .result import Result
from .scene import Scene, SceneError, SceneStep, load_scene
from .solver import ConvergenceError, Reason, solve


__all__ = ["Step", "LoadError", "Material", "paper_materials", "MU0", "Result", "solve", "ConvergenceError",
           "Reason", "RVE", "lattice", "laminate", "single_sphere", "random_spheres", "particle_chain",
           "solve_magnetic", "ensemble", "EnsembleResult", "Scene", "SceneStep", "SceneError", "load_scene",
           "scenes", "read_result", "relaxation_time", "calibrate_matrix", "held_field_response"]
