"""Spatial discretizations of the periodic cell problem behind one interface.

A discretization maps a periodic displacement (or potential) fluctuation to its
gradient at quadrature points and back (the weighted transpose, i.e. the discrete
divergence), and gives the Fourier symbols of that gradient so that
reference-medium Green operators can be built exactly for it.

- ``"fourier"``: trigonometric collocation (Moulinec-Suquet / de Geus et al.):
  one point per voxel centre, spectral derivative, a real symbol on the Nyquist lines.
- ``"fe"``: trilinear (Q1) voxel finite elements with 2x2x2 Gauss points;
  nodes at voxel corners; real-space stencils (Ladecky et al. 2023).
"""
from .base import Discretization
from .fourier import FourierCollocation
from .fe import TrilinearFE

SCHEMES = {"fourier": FourierCollocation, "fe": TrilinearFE}


def make_discretization(name, grid):
    """The discretization called ``name`` ("fourier" or "fe") on ``grid``."""
    try:
        cls = SCHEMES[name]
    except KeyError:
        raise ValueError(f"unknown discretization {name!r}: use one of {sorted(SCHEMES)}") from None
    return cls(grid)


__all__ = ["Discretization", "FourierCollocation", "TrilinearFE", "make_discretization", "SCHEMES"]
