"""fftmre: FFT-based homogenization of soft magnetorheological elastomers on voxel RVEs.

Public API: microstructures (lattice, laminate, single_sphere, random_spheres),
materials (Material, paper_materials), loads (Step) and the solver (solve).
All quantities are SI: Pa, s, T, A/m, m.
"""
from .loading import LoadError, Step
from .materials import MU0, Material, paper_materials
from .result import Result
from .solver import ConvergenceError, solve

try:
    from .microstructure import RVE, laminate, lattice, random_spheres, single_sphere  # noqa: F401
except ImportError:  # pragma: no cover - while the microstructure package is incomplete
    pass

__version__ = "0.1.0"

__all__ = ["Step", "LoadError", "Material", "paper_materials", "MU0", "Result", "solve", "ConvergenceError",
           "RVE", "lattice", "laminate", "single_sphere", "random_spheres"]
