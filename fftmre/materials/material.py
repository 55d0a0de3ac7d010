"""Material parameters of a phase (SI units) and the paper's material table."""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

from .laws import LAWS, law_of

MU0 = 4.0e-7 * math.pi  # vacuum permeability (H/m)


class MaterialError(ValueError):
    """A Material parameter that cannot be used, found at construction.

    Attributes
    ----------
    key : str or None
        The parameter at fault, as the caller named it (``"mu"``, ``"eta_v"`` or ``"tau_v"``, ...;
        ``"law"`` for what the law itself refuses): a scene points its error at this key.
    label : str
        How the message names the material (its name, else its moduli).
    """

    def __init__(self, message, key=None, label=""):
        super().__init__(message)
        self.key = key
        self.label = label


@dataclass(frozen=True, init=False)
class Material:
    """One phase of the composite.

    Parameters
    ----------
    mu : float
        Elastic shear modulus (Pa).
    mu_v : float
        Shear modulus of the viscous (Maxwell) branch (Pa); 0 means no branch.
    eta_v : float
        Viscosity of the branch (Pa s), a viscosity and not a time: the branch relaxes in
        eta_v / (sqrt(2) mu_v) seconds at small strain. Default 1 Pa s (only used when mu_v > 0).
        ``tau_v`` is its former name: ``Material(tau_v=...)`` and the third positional argument
        still set it (giving both names is an error), and the value is stored, compared and hashed
        as the attribute ``tau_v`` (``m.eta_v`` and ``m.tau_v`` are the same number).
    chi : float
        Magnetic susceptibility (-); 0 means non-magnetizable (vacuum permeability only).
    mu0_ms : float
        Saturation magnetization times mu0 (T); only used when chi > 0.
    kappa : float or None
        Bulk modulus (Pa). None (default) makes the phase incompressible (J = 1 held by a
        per-voxel pressure); a finite value gives a compressible neo-Hookean phase with
        energy mu/2 (J^-2/3 I1 - 3) + kappa/2 (ln J)^2.
    law : "neohooke" | "svk" | a name in :data:`fftmre.materials.laws.LAWS`
        "svk" is Saint-Venant-Kirchhoff (lambda/2 (tr E)^2 + mu E:E with lambda = K - 2 mu / 3),
        a test material for comparisons with other codes; it needs ``K`` (bulk modulus). A name
        not in the registry is an error here.
    K : float or None
        Bulk modulus for the "svk" law (Pa).
    name : str
        Label used in logs, files and error messages.
    """

    mu: float
    mu_v: float = 0.0
    tau_v: float = 1.0
    chi: float = 0.0
    mu0_ms: float = 0.0
    kappa: float | None = None
    law: str = "neohooke"
    K: float | None = None
    name: str = ""

    # written by hand (init=False) to take the viscosity as eta_v or by its former name tau_v; the
    # positional order of the generated one (mu, mu_v, tau_v, chi, ...) is kept for existing calls
    def __init__(self, mu, mu_v=0.0, tau_v=None, chi=0.0, mu0_ms=0.0, kappa=None, law="neohooke", K=None,
                 name="", *, eta_v=None):
        if eta_v is not None and tau_v is not None:
            label = _label(name, mu, mu_v)
            raise MaterialError(f"{label}: give the viscosity once, as eta_v (Pa s); tau_v is its former name "
                                f"(got eta_v = {eta_v!r} and tau_v = {tau_v!r})", "eta_v", label)
        visc = eta_v if eta_v is not None else (tau_v if tau_v is not None else 1.0)
        for key, v in (("mu", mu), ("mu_v", mu_v), ("tau_v", visc), ("chi", chi), ("mu0_ms", mu0_ms),
                       ("kappa", kappa), ("law", law), ("K", K), ("name", name)):
            object.__setattr__(self, key, v)
        # errors name the viscosity as the caller did
        self._validate("tau_v" if tau_v is not None else "eta_v")

    @property
    def eta_v(self) -> float:
        """Viscosity of the viscous branch (Pa s); the same number as ``tau_v``, its former name."""
        return self.tau_v

    def _validate(self, viscosity_name):
        def bad(key, msg):
            label = _label(self.name, self.mu, self.mu_v)
            raise MaterialError(f"{label}: {msg}", key, label)

        for key in ("mu", "mu_v", "tau_v", "chi", "mu0_ms"):
            v = getattr(self, key)
            name = viscosity_name if key == "tau_v" else key
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                bad(name, f"{name} must be a finite number, got {v!r}")
        if not isinstance(self.law, str) or self.law not in LAWS:
            bad("law", f"unknown law {self.law!r}: use one of {LAWS}")
        if self.mu <= 0:
            bad("mu", f"shear modulus mu must be > 0 Pa, got {self.mu}")
        if self.mu_v < 0:
            bad("mu_v", f"viscous modulus mu_v must be >= 0 Pa, got {self.mu_v}")
        if self.mu_v > 0 and self.tau_v <= 0:
            bad(viscosity_name, f"viscosity {viscosity_name} must be > 0 Pa s when mu_v > 0, got {self.tau_v}")
        if self.chi < 0:
            bad("chi", f"susceptibility chi must be >= 0, got {self.chi}")
        if self.chi > 0 and self.mu0_ms <= 0:
            bad("mu0_ms", f"saturation mu0_ms must be > 0 T for a magnetizable phase (chi = {self.chi}), "
                          f"got {self.mu0_ms}")
        if self.kappa is not None and not (math.isfinite(self.kappa) and self.kappa > 0):
            bad("kappa", f"bulk modulus kappa must be > 0 Pa or None (incompressible), got {self.kappa}")
        for problem in LAWS[self.law].problems(self):
            # a law names the parameter as (key, message), or gives a message about itself
            key, msg = problem if isinstance(problem, tuple) else ("law", problem)
            bad(key, msg)

    @property
    def elastic_law(self):
        """The :class:`fftmre.materials.laws.Law` acting for this phase (its energy, stress, tangent)."""
        return law_of(self)

    @property
    def incompressible(self) -> bool:
        return self.elastic_law.incompressible

    @property
    def viscous(self) -> bool:
        return self.mu_v > 0

    @property
    def magnetizable(self) -> bool:
        return self.chi > 0

    @property
    def ms(self) -> float:
        """Saturation magnetization (A/m)."""
        return self.mu0_ms / MU0

    @property
    def rest_modulus(self) -> float:
        """Instantaneous shear modulus mu + mu_v (Pa), the stiffness a fast load sees."""
        return self.elastic_law.rest_shear(self) + self.mu_v

    def with_(self, **changes) -> "Material":
        """A copy with some parameters changed (the viscosity as ``eta_v`` or ``tau_v``)."""
        if "eta_v" in changes:
            if "tau_v" in changes:
                label = _label(self.name, self.mu, self.mu_v)
                raise MaterialError(f"{label}: give the viscosity once, as eta_v (Pa s); tau_v is its former name",
                                    "eta_v", label)
            # passed under its name, so that an error names the viscosity as the caller did
            return replace(self, tau_v=None, **changes)
        return replace(self, **changes)


def _label(name, mu, mu_v):
    """How an error names a material: its name, else its moduli (a Material made in Python often has none)."""
    if name:
        return f"Material {name}"
    try:
        return f"Material(mu={float(mu):g} Pa" + (f", mu_v={float(mu_v):g} Pa" if mu_v else "") + ")"
    except (TypeError, ValueError):
        return f"Material(mu={mu!r})"


def paper_materials(rounded: bool = True):
    """(matrix, particle) of the reference study's Table 1.

    PDMS matrix: mu = 1.03 kPa, mu_v = 1.52 kPa, viscosity eta_v = 0.22 kPa s, chi = 0.
    CIP particles: mu = 81.78 GPa, chi = 30, mu0 ms = 2.5 T; both incompressible.
    ``rounded=False`` gives the unrounded matrix values 1.034, 1.515, 0.217 kPa (s).
    """
    if rounded:
        matrix = Material(mu=1.03e3, mu_v=1.52e3, eta_v=0.22e3, name="matrix")
    else:
        matrix = Material(mu=1.034e3, mu_v=1.515e3, eta_v=0.217e3, name="matrix")
    particle = Material(mu=81.78e9, chi=30.0, mu0_ms=2.5, name="particle")
    return matrix, particle
