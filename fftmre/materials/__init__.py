"""Phase materials and their constitutive kernels."""
from .material import MU0, Material, paper_materials

__all__ = ["MU0", "Material", "paper_materials"]
