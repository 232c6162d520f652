"""Materials of a melt-cast suspension: particle classes, the matrix, and blends of classes.

This is the vocabulary every other layer speaks. A :class:`ParticleClass` is one sieve/grade of
crystals (its size distribution, density and shape); a :class:`Blend` is a point of the ternary
simplex: the *mass* fractions of the coarse, medium and fine classes, always in the order
S-3 : S-2 : S-1 (coarse : medium : fine), as in the original study.

Conventions
-----------
- Blend fractions are **mass fractions of the solids** (the study weighed its grades). Volume
  fractions of the solids follow from the crystal densities (:meth:`Blend.volume_fractions`).
- The solids content of a suspension is a **mass fraction of the whole suspension**
  (``solids=0.7`` means 70 wt% HMX), converted to a volume fraction with
  :func:`mass_to_volume_fraction` when a model needs one.
- Particle sizes are in micrometres (``d50_um``) because that is how the field reports them;
  densities are in kg/m^3 (SI).
- The classes, their names and their number are data (:data:`HMX_CLASSES`, :data:`CLASS_NAMES`,
  :data:`CLASS_ROLES`); code that needs "the fine class" asks for a role, not for ``"S-1"``.

Rounding of compositions
------------------------
A composition may miss its total by up to :data:`SUM_TOLERANCE` (relative: 0.5 %, i.e. percentages
summing to 100 +- 0.5, or fractions to 1 +- 0.005), so that rounded figures such as
``33.3:33.3:33.3`` are accepted. Such a blend is renormalised to sum to 1 exactly, and says so:
:attr:`Blend.note` holds a one-line note and a :class:`~meltcast.errors.MeltcastWarning` is
issued (the command line prints it on stderr). Float round-off (a total within 1e-9 of exact) is
kept as given, without a note. A total further off, or a negative part, is an error.

Sources
-------
The HMX samples, their lognormal fits and the nine reference blends are from the study digested in
``shared/science.md`` (DNAN/HMX melt-cast rheology, Propellants Explos. Pyrotech.).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import numpy as np

from meltcast.errors import CompositionError, MeltcastError, MeltcastWarning
from meltcast.validation import Interval, check_params

__all__ = [
    "ParticleClass",
    "MeasuredPSD",
    "Matrix",
    "Blend",
    "S1",
    "S2",
    "S3",
    "HMX_CLASSES",
    "CLASS_NAMES",
    "CLASS_ROLES",
    "SUM_TOLERANCE",
    "class_order",
    "class_for_role",
    "DNAN",
    "REFERENCE_BLENDS",
    "HMX_DENSITY",
    "HMX_SURFACE_ENERGY",
    "mass_to_volume_fraction",
    "volume_to_mass_fraction",
]

#: Density of beta-HMX crystals, kg/m^3 (science.md: "about 1.905 g/cm3 (beta-HMX)").
HMX_DENSITY = 1905.0

#: Surface energy of HMX crystals as estimated here, J/m^2: the total surface free energy of
#: epsilon-CL-20, a nitramine like HMX, by thin-layer wicking, 42.65 mJ/m^2 (Du, Luo & Li,
#: Chinese J. Energetic Materials 15 (2007) 269); no HMX value was found in the sources
#: searched (``benchmarks/data/cohesion_refs.json``). An estimate for smooth surfaces: rough
#: crystals adhere less, which is what calibrating the DEM to tapped densities decides.
HMX_SURFACE_ENERGY = 0.043

#: Relative tolerance on the total of a composition (0.5 %): within it, a blend is renormalised
#: with a note; beyond it, refused. See "Rounding of compositions" above.
SUM_TOLERANCE = 0.005
#: Totals within this of exact are float round-off: kept as given, without a note.
_ROUNDOFF = 1e-9

#: What the fields of a :class:`ParticleClass` may be.
_CLASS_CONSTRAINTS = {
    "d50_um": Interval(0.0, None, closed="neither"),
    "sigma": Interval(0.0, None, closed="left"),
    "log_base": Interval(1.0, None, closed="neither"),
    "density": Interval(0.0, None, closed="neither"),
    "phi_mono": Interval(0.0, 1.0, closed="neither"),
}


@dataclass(frozen=True)
class ParticleClass:
    """One particle class (grade) of crystals with a lognormal size distribution.

    The size distribution is lognormal **by volume** (laser diffraction reports volume-weighted
    distributions): ``log_b(d)`` is normal with median ``log_b(d50_um)`` and standard deviation
    ``sigma``. ``d50_um`` is authoritative; the paper's fitted ``mu`` does not reproduce its d50 in
    any base, so ``mu`` is kept for the record only.

    Why base 10 by default: the paper's fitted ``mu`` values (0.884, 2.159, 3.102) only make sense
    as log10 of a size in micrometres (10**mu = 7.7, 144 and 1265 um against d50 of 24, 133 and
    999 um; in base e they would be 2.4, 8.7 and 22 um, an order of magnitude off every d50). A fit
    in base 10 therefore reports ``sigma`` in decades, and S-1 spans about two decades (+-2 sigma).
    The three measured tapped densities weigh the other way, but weakly: the shipped DEM bridge
    calibrated with the spreads read as ln has a leave-one-out error of 0.007 against 0.017 and a
    Bayes factor of 2.4 over log10 (``benchmarks/bridge.py spread-base``; docs/validation.md, "The
    base of the spreads, weighed"), too little to override the ``mu`` evidence. So the classes
    stay in base 10, and the shipped bridge averages both readings by their evidence at prior
    odds 3:1 for log10 (:class:`meltcast.models.bridge.BridgeMixture`, ``calibrate --ln-prior``).
    A measured distribution (:class:`MeasuredPSD`) removes the question.

    Parameters
    ----------
    name : str
        Label, e.g. ``"S-1"``.
    role : str
        What the class is in a blend, e.g. ``"coarse"``, ``"medium"`` or ``"fine"`` (the command
        line's ``--min-fine`` and the reports name classes by role; the roles of one set of
        classes must differ).
    d50_um : float
        Volume-median diameter, micrometres (> 0).
    sigma : float
        Standard deviation of ``log_base(d)`` (>= 0; 0 means monodisperse).
    log_base : float
        Base of the logarithm in which ``sigma`` is expressed (10 or e; > 1).
    density : float
        Crystal density, kg/m^3 (> 0).
    shape : str
        Shape spec: ``"sphere"``, ``"polyhedron"``, ``"ellipsoid:a:b:c"`` or an STL path (the DEM
        layers read it; the analytic packing models use ``phi_mono``).
    phi_mono : float
        Random close packing fraction of a *monosized* assembly of this shape under the dense
        (tapped) protocol, in (0, 1). It sets the class packing density of the analytic models.
    mu : float or None
        The paper's fitted lognormal location, for the record (not used).
    source : str
        Where the numbers come from.
    psd : MeasuredPSD or None
        A measured volume size distribution used as given instead of the lognormal
        (:mod:`meltcast.materials_file` reads it from a laser-diffraction CSV); ``d50_um`` and
        ``sigma`` are then its median and log spread, for the record and for the DEM scenes that
        scale sizes.
    surface_energy : float or None
        Surface energy of the crystals, J/m^2 (adhesion in the DEM); None: not given.
    """

    name: str
    role: str
    d50_um: float
    sigma: float
    log_base: float = 10.0
    density: float = HMX_DENSITY
    shape: str = "sphere"
    phi_mono: float = 0.64
    mu: float | None = None
    source: str = ""
    psd: "MeasuredPSD | None" = None
    surface_energy: float | None = None

    def __post_init__(self) -> None:
        # "S-1 d50_um -1.0 must be > 0": the class, the field, the value and the limit
        check_params({f"{self.name} {k}": getattr(self, k) for k in _CLASS_CONSTRAINTS},
                     {f"{self.name} {k}": c for k, c in _CLASS_CONSTRAINTS.items()})

    @property
    def sigma_ln(self) -> float:
        """Spread of ``ln(d)`` (natural-log units), whatever base ``sigma`` was given in."""
        return self.sigma * math.log(self.log_base)

    def size_bins(self, n_bins: int = 15, span: float = 2.5) -> tuple[np.ndarray, np.ndarray]:
        """Discretise the volume-weighted lognormal PSD into geometric size bins.

        The distribution is truncated at ``+-span`` standard deviations of ``ln d`` around the
        median and renormalised; the truncated volume is ``1 - erf(span / sqrt(2))`` (1.2 % at
        the default 2.5). Bin ``k`` carries the exact lognormal volume between its edges, and is
        represented by its geometric-centre diameter.

        Returns
        -------
        diameters_um : (n_bins,) float
            Representative diameters, micrometres, descending (coarsest first).
        volume_fractions : (n_bins,) float
            Fraction of the class's solid volume in each bin; sums to 1.
        """
        if self.psd is not None:
            return self.psd.size_bins(n_bins)
        if self.sigma == 0.0 or n_bins == 1:
            return np.array([self.d50_um]), np.array([1.0])
        from scipy.special import ndtr

        s = self.sigma_ln
        z_edges = np.linspace(span, -span, n_bins + 1)
        cdf = ndtr(z_edges)
        w = cdf[:-1] - cdf[1:]
        z_mid = 0.5 * (z_edges[:-1] + z_edges[1:])
        d = self.d50_um * np.exp(s * z_mid)
        return d, w / w.sum()

    def with_(self, **changes) -> "ParticleClass":
        """A copy with some fields changed (e.g. ``S1.with_(log_base=math.e)``)."""
        from dataclasses import replace

        return replace(self, **changes)


@dataclass(frozen=True)
class MeasuredPSD:
    """A measured volume size distribution: bin edges (micrometres, ascending) and the fraction
    of the solid volume in each bin (summing to 1). Within a bin the volume is taken as uniform in
    ``ln d`` (the assumption behind every laser-diffraction bin table)."""

    edges_um: tuple[float, ...]
    fractions: tuple[float, ...]

    def __post_init__(self) -> None:
        e, f = np.asarray(self.edges_um, float), np.asarray(self.fractions, float)
        if e.ndim != 1 or f.shape != (e.size - 1,) or f.size < 1:
            raise MeltcastError(f"a size distribution needs n+1 edges for n bins, got {e.size} and {f.size}")
        if not (np.all(np.isfinite(e)) and e[0] > 0 and np.all(np.diff(e) > 0)):
            raise MeltcastError("size-distribution edges must be positive and strictly increasing")
        if not (np.all(np.isfinite(f)) and np.all(f >= 0) and abs(f.sum() - 1.0) <= 1e-6):
            raise MeltcastError(f"size-distribution fractions must be >= 0 and sum to 1 (sum {f.sum():.6g})")

    def cumulative(self, d_um) -> np.ndarray:
        """Volume fraction finer than ``d_um`` (linear in ``ln d`` within a bin)."""
        e = np.log(np.asarray(self.edges_um, float))
        c = np.concatenate([[0.0], np.cumsum(self.fractions)])
        return np.interp(np.log(np.asarray(d_um, float)), e, c)

    def quantile(self, q: float) -> float:
        """The diameter (um) below which a fraction ``q`` of the volume lies."""
        e = np.log(np.asarray(self.edges_um, float))
        c = np.concatenate([[0.0], np.cumsum(self.fractions)])
        keep = np.concatenate([[True], np.diff(c) > 0])  # interp needs increasing x
        return float(np.exp(np.interp(q, c[keep], e[keep])))

    @property
    def d50_um(self) -> float:
        return self.quantile(0.5)

    @property
    def sigma_ln(self) -> float:
        """Standard deviation of ``ln d`` over the volume distribution (bins at their centres)."""
        e = np.log(np.asarray(self.edges_um, float))
        m = 0.5 * (e[:-1] + e[1:])
        f = np.asarray(self.fractions, float)
        mean = float(f @ m)
        return math.sqrt(max(float(f @ (m - mean) ** 2), 0.0))

    def size_bins(self, n_bins: int = 15) -> tuple[np.ndarray, np.ndarray]:
        """``n_bins`` geometric bins over the measured support (from the first to the last size
        with volume), each carrying the measured volume between its edges; diameters descending,
        as :meth:`ParticleClass.size_bins`."""
        f = np.asarray(self.fractions, float)
        nz = np.flatnonzero(f > 0)
        lo, hi = float(self.edges_um[nz[0]]), float(self.edges_um[nz[-1] + 1])
        if n_bins <= 1 or hi / lo < 1.0 + 1e-12:
            return np.array([self.d50_um]), np.array([1.0])
        edges = np.exp(np.linspace(math.log(hi), math.log(lo), n_bins + 1))
        cum = self.cumulative(edges)
        w = cum[:-1] - cum[1:]
        d = np.sqrt(edges[:-1] * edges[1:])
        keep = w > 0
        return d[keep], w[keep] / w[keep].sum()

    def scaled(self, ref_um: float, c: float) -> "MeasuredPSD":
        """The distribution with every size mapped ``d -> ref (d / ref)^c`` (size compression)."""
        e = ref_um * (np.asarray(self.edges_um, float) / ref_um) ** c
        return MeasuredPSD(tuple(float(v) for v in e), self.fractions)


@dataclass(frozen=True)
class Matrix:
    """The molten matrix (continuous phase) of the suspension.

    Parameters
    ----------
    name : str
    density : float
        Density of the **melt** at the casting temperature, kg/m^3.
    viscosity : float or None
        Melt viscosity at the casting temperature, Pa s; None where not known (the models in
        :mod:`meltcast.rheology` are relative viscosities and never need it).
    temperature_c : float
        Temperature the properties refer to, degrees Celsius.
    source : str
        Where each number comes from, with assumptions marked as such.
    """

    name: str
    density: float
    viscosity: float | None = None
    temperature_c: float = float("nan")
    source: str = ""


#: Fine HMX, S-1: d50 24 um, roughly spherical with a wide spread (science.md).
S1 = ParticleClass(
    "S-1", "fine", d50_um=24.0, sigma=0.514, mu=0.884, shape="sphere", phi_mono=0.64,
    source="science.md Materials table; phi_mono: random close packing of spheres, 0.64 "
    "(Scott & Kilgour 1969)",
)
#: Medium HMX, S-2: d50 133 um, polyhedra with surface dendrites (science.md).
S2 = ParticleClass(
    "S-2", "medium", d50_um=133.0, sigma=0.216, mu=2.159, shape="polyhedron", phi_mono=0.60,
    source="science.md Materials table; phi_mono 0.60 is an ASSUMPTION for angular, dendritic "
    "crystals (rough polyhedra pack looser than spheres)",
)
#: Coarse HMX, S-3: d50 999 um, near-spherical to ellipsoidal, smooth (science.md).
S3 = ParticleClass(
    "S-3", "coarse", d50_um=999.0, sigma=0.143, mu=3.102, shape="ellipsoid:1.25:1:1",
    phi_mono=0.66,
    source="science.md Materials table; phi_mono 0.66 is an ASSUMPTION for smooth, slightly "
    "elongated grains (ellipsoids of small aspect pack denser than spheres, Donev et al. 2004)",
)

#: The three HMX samples in blend order (coarse, medium, fine) = S-3 : S-2 : S-1.
HMX_CLASSES: tuple[ParticleClass, ...] = (S3, S2, S1)
#: Names of the default classes in blend order (the keys of :meth:`Blend.as_dict`, the columns of
#: campaign and measurement files): use this, not the literals.
CLASS_NAMES: tuple[str, ...] = tuple(c.name for c in HMX_CLASSES)
#: Roles of the default classes in blend order (``("coarse", "medium", "fine")``).
CLASS_ROLES: tuple[str, ...] = tuple(c.role for c in HMX_CLASSES)


def class_order(classes: Sequence[ParticleClass] = HMX_CLASSES) -> str:
    """The order a blend's parts are written in, e.g. ``"S-3:S-2:S-1"``."""
    return ":".join(c.name for c in classes)


def class_for_role(role: str, classes: Sequence[ParticleClass] = HMX_CLASSES) -> ParticleClass:
    """The class that plays ``role`` (``"fine"`` -> S-1 by default), for code that means a role
    and must not name a class."""
    for c in classes:
        if c.role == role:
            return c
    raise MeltcastError(f"no particle class has role {role!r}; the roles are "
                        f"{', '.join(c.role for c in classes)}")

#: Molten DNAN at the 105 C of the viscosity measurements.
DNAN = Matrix(
    "DNAN",
    density=1340.0,
    viscosity=None,
    temperature_c=105.0,
    source="science.md gives only the SOLID density (1520-1540 kg/m^3) and melting point "
    "(94-96 C). The melt density 1340 kg/m^3 is an ASSUMPTION (about 12 % expansion on "
    "melting, typical of nitroaromatics); set your measured value for the volume convention. "
    "Melt viscosity: not given (relative viscosities do not need it).",
)


def mass_to_volume_fraction(w, rho_p: float = HMX_DENSITY, rho_m: float = DNAN.density):
    """Volume fraction of solids from their mass fraction in a two-phase suspension.

    ``phi = (w / rho_p) / (w / rho_p + (1 - w) / rho_m)``

    Parameters
    ----------
    w : float or array
        Mass fraction of solids in the suspension, in [0, 1].
    rho_p, rho_m : float
        Densities of the particles and of the matrix melt, kg/m^3.
    """
    w = np.asarray(w, dtype=float)
    vp = w / rho_p
    out = vp / (vp + (1.0 - w) / rho_m)
    return out if out.ndim else float(out)


def volume_to_mass_fraction(phi, rho_p: float = HMX_DENSITY, rho_m: float = DNAN.density):
    """Mass fraction of solids from their volume fraction (inverse of
    :func:`mass_to_volume_fraction`)."""
    phi = np.asarray(phi, dtype=float)
    mp = phi * rho_p
    out = mp / (mp + (1.0 - phi) * rho_m)
    return out if out.ndim else float(out)


def _num(v: float) -> str:
    """A part or a total as the user would write it, with every digit that matters (12
    significant: enough to tell 100.0001 from 100, without float noise such as 100.00009999)."""
    return f"{v:.12g}"


def _pct(v: float) -> str:
    """A renormalised part, to 0.01 (``33.33``, ``50``)."""
    return f"{v:.2f}".rstrip("0").rstrip(".")


def _validate_fractions(values: Sequence[float], names: Sequence[str], *, scale: float = 1.0,
                        text: str | None = None) -> tuple[np.ndarray, str | None]:
    """Check a composition and bring it to fractions summing to 1.

    ``scale`` is what the parts should sum to (1 for fractions, 100 for percent); ``text`` is how
    the user wrote them, for the messages. Returns the fractions and a note (None when nothing
    was changed).
    """
    x = np.asarray(values, dtype=float)
    order = ":".join(names)
    if x.shape != (len(names),):
        raise CompositionError(f"a blend needs {len(names)} fractions ({order}), got {list(values)!r}")
    what = "fraction" if text is None else "part"
    for n, v in zip(names, x):
        if not math.isfinite(v):
            raise CompositionError(f"{what} of {n} is {v!r}; {what}s must be finite")
        if v < 0.0:
            raise CompositionError(f"{what} of {n} is {_num(v)}; {what}s must be >= 0")
    s = float(x.sum())
    shown = text if text is not None else ":".join(_num(v) for v in x)
    unit = "percent" if scale == 100.0 else "fractions"
    if not abs(s - scale) <= SUM_TOLERANCE * scale:
        raise CompositionError(
            f"{unit} {shown} sum to {_num(s)}, not {scale:g} (tolerance +-{_num(SUM_TOLERANCE * scale)}, "
            f"so {_num(scale * (1 - SUM_TOLERANCE))}..{_num(scale * (1 + SUM_TOLERANCE))})"
        )
    if abs(s - scale) <= _ROUNDOFF * scale:
        return x / scale if scale != 1.0 else x, None
    x = x / s
    note = (f"{shown} sums to {_num(s)}, not {scale:g}; renormalised to "
            f"{':'.join(_pct(100 * v) for v in x)} ({order}, percent)")
    return x, note


@dataclass(frozen=True)
class Blend:
    """A blend of particle classes by **mass fraction of the solids**.

    Fractions are validated: finite, non-negative and summing to 1 within
    :data:`SUM_TOLERANCE` (0.5 %). A total off by more than float round-off (1e-9) but within the
    tolerance is renormalised, never silently: :attr:`note` says what was done and a
    :class:`~meltcast.errors.MeltcastWarning` is issued. The default classes are
    :data:`HMX_CLASSES`, the HMX samples in the order S-3 : S-2 : S-1 (coarse : medium : fine).

    Attributes
    ----------
    note : str or None
        What was renormalised (e.g. ``"33.3:33.3:33.3 sums to 99.9, not 100; renormalised to
        33.33:33.33:33.33 (S-3:S-2:S-1, percent)"``), or None.

    Examples
    --------
    >>> Blend.parse("50:30:20").mass_fractions
    array([0.5, 0.3, 0.2])
    >>> Blend.reference("G-5") == Blend([0.5, 0.3, 0.2])
    True
    >>> Blend.parse("33.3:33.3:33.3").note
    '33.3:33.3:33.3 sums to 99.9, not 100; renormalised to 33.33:33.33:33.33 (S-3:S-2:S-1, percent)'
    """

    fractions: tuple[float, ...]
    classes: tuple[ParticleClass, ...] = field(default=HMX_CLASSES)
    name: str | None = field(default=None, compare=False)
    note: str | None = field(default=None, compare=False)

    def __init__(self, fractions, classes: Sequence[ParticleClass] = HMX_CLASSES, name: str | None = None,
                 *, _scale: float = 1.0, _text: str | None = None, _stacklevel: int = 2):
        classes = tuple(classes)
        names = [c.name for c in classes]
        if isinstance(fractions, Mapping):
            unknown = set(fractions) - set(names)
            if unknown:
                raise CompositionError(f"unknown particle class {sorted(unknown)[0]!r}; expected {names}")
            fractions = [fractions.get(n, 0.0) for n in names]
        x, note = _validate_fractions(list(fractions), names, scale=_scale, text=_text)
        object.__setattr__(self, "fractions", tuple(float(v) for v in x))
        object.__setattr__(self, "classes", classes)
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "note", note)
        if note:
            import warnings

            warnings.warn(note, MeltcastWarning, stacklevel=_stacklevel)

    # -- constructors -------------------------------------------------------------------------
    @classmethod
    def parse(cls, text: str, classes: Sequence[ParticleClass] = HMX_CLASSES) -> "Blend":
        """Parse ``"50:30:20"`` (percent, summing to 100) or ``"0.5:0.3:0.2"`` (fractions,
        summing to 1) in class order (S-3:S-2:S-1 by default), or a reference blend name such as
        ``"G-5"``. Either total may be off by :data:`SUM_TOLERANCE` (0.5 %): the blend is then
        renormalised and :attr:`note` says so."""
        t = text.strip()
        order = class_order(classes)
        if t.upper() in REFERENCE_BLENDS:
            if tuple(classes) != HMX_CLASSES:
                raise CompositionError(f"{t.upper()} is a blend of the study's HMX classes; give ratios in the order "
                                       f"{order}")
            return cls.reference(t.upper())
        parts = re.split(r"\s*:\s*", t)
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise CompositionError(
                f"cannot read blend {text!r}: expected ratios like 50:30:20 ({order}) or a name G-1..G-9"
            ) from None
        if len(vals) != len(classes):
            raise CompositionError(f"blend {text!r} has {len(vals)} parts; expected {len(classes)} ({order})")
        bad = [v for v in vals if not math.isfinite(v)]
        if bad:
            raise CompositionError(f"blend {text!r} has a part {bad[0]!r}; parts must be finite")
        s = sum(vals)
        tol = SUM_TOLERANCE
        if abs(s - 1.0) <= tol:
            scale = 1.0
        elif abs(s - 100.0) <= 100.0 * tol:
            scale = 100.0
        else:
            raise CompositionError(
                f"blend {text!r} sums to {_num(s)}; parts must sum to 100 (percent, "
                f"+-{_num(100 * tol)}) or 1 (fractions, +-{_num(tol)})"
            )
        # the note names the text as typed, and the warning points at the caller of parse
        b = cls(vals, classes, _scale=scale, _text=t, _stacklevel=3)
        return b

    @classmethod
    def reference(cls, name: str) -> "Blend":
        """One of the nine reference blends G-1..G-9 of the study (mass basis)."""
        key = name.strip().upper()
        if key not in REFERENCE_BLENDS:
            raise CompositionError(f"unknown reference blend {name!r}; expected one of {', '.join(REFERENCE_BLENDS)}")
        return cls(REFERENCE_BLENDS[key], name=key, _scale=100.0)

    @classmethod
    def references(cls) -> list["Blend"]:
        """All nine reference blends, G-1 first."""
        return [cls.reference(k) for k in REFERENCE_BLENDS]

    # -- views ----------------------------------------------------------------------------------
    @property
    def mass_fractions(self) -> np.ndarray:
        """(k,) float: mass fractions of the solids, in class order."""
        return np.array(self.fractions)

    @property
    def volume_fractions(self) -> np.ndarray:
        """(k,) float: volume fractions of the solids, from the class densities."""
        v = self.mass_fractions / np.array([c.density for c in self.classes])
        return v / v.sum()

    @property
    def density(self) -> float:
        """Mean crystal density of the solids, kg/m^3 (harmonic mean by mass)."""
        return float(1.0 / np.sum(self.mass_fractions / np.array([c.density for c in self.classes])))

    def as_dict(self) -> dict[str, float]:
        """Mass fractions keyed by class name (``{"S-3": f, "S-2": f, "S-1": f}`` by default)."""
        return {c.name: f for c, f in zip(self.classes, self.fractions)}

    def label(self) -> str:
        """``"50:30:20"``-style percentages (rounded to 0.1 wt%)."""
        return ":".join(f"{100 * f:.1f}".rstrip("0").rstrip(".") for f in self.fractions)

    def __str__(self) -> str:
        return f"{self.name} {self.label()}" if self.name else self.label()


#: The nine reference blends, wt% S-3 : S-2 : S-1 (science.md).
REFERENCE_BLENDS: dict[str, tuple[int, int, int]] = {
    "G-1": (40, 50, 10),
    "G-2": (40, 40, 20),
    "G-3": (40, 30, 30),
    "G-4": (50, 40, 10),
    "G-5": (50, 30, 20),
    "G-6": (50, 20, 30),
    "G-7": (60, 30, 10),
    "G-8": (60, 20, 20),
    "G-9": (60, 10, 30),
}


def as_fraction_array(blends: Iterable[Blend] | np.ndarray) -> np.ndarray:
    """(n, k) float mass fractions from blends or from an array already of that shape."""
    if isinstance(blends, np.ndarray):
        return np.atleast_2d(blends).astype(float)
    return np.array([b.mass_fractions for b in blends], dtype=float)
