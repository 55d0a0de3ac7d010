"""Phase materials and their constitutive kernels."""
from .material import MU0, Material, MaterialError, paper_materials

__all__ = ["MU0", "Material", "MaterialError", "paper_materials"]
