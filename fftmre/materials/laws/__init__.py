"""Elastic laws of the phases, one module each, and the registry that ``Material.law`` names.

To add a law: write a module here with a :class:`~fftmre.materials.laws.base.Law` subclass (its
energy, stress and tangent, rest bulk modulus, whether it is incompressible) and add one line to
:data:`LAWS`. A law may also be registered at run time with :func:`register`.
"""
from __future__ import annotations

from .base import Law
from .neohooke_compressible import CompressibleNeoHooke, NeoHookeFamily
from .neohooke_incompressible import IncompressibleNeoHooke
from .svk import SaintVenantKirchhoff


class LawRegistry(dict):
    """{name: Law}; shown as the tuple of its names, as error messages list the choices."""

    def __repr__(self):
        return repr(tuple(self))

    __str__ = __repr__


LAWS = LawRegistry({
    "neohooke": NeoHookeFamily(),
    "svk": SaintVenantKirchhoff(),
})


def register(law: Law, replace: bool = False) -> None:
    """Make ``law`` selectable as ``Material(law=law.name)``; ``replace=True`` to take over a name in use."""
    if not isinstance(law, Law) or not law.name:
        raise TypeError(f"register a Law instance with a name, got {law!r}")
    if law.name in LAWS and not replace:
        raise ValueError(f"a law named {law.name!r} is registered already: give the new law another name, "
                         "or pass replace=True")
    LAWS[law.name] = law


def law_of(material) -> Law:
    """The law object acting for ``material`` (its ``law`` name, resolved with its parameters)."""
    try:
        family = LAWS[material.law]
    except KeyError:
        raise ValueError(f"unknown law {material.law!r}: use one of {LAWS}") from None
    return family.for_material(material)


__all__ = ["LAWS", "Law", "LawRegistry", "register", "law_of", "IncompressibleNeoHooke",
           "CompressibleNeoHooke", "NeoHookeFamily", "SaintVenantKirchhoff"]
