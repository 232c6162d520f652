"""meltcast: inverse design of low-viscosity HMX/DNAN melt-cast explosive formulations.

Public API (heavy modules are imported lazily, so ``import meltcast`` stays fast)::

    from meltcast import optimize, Blend, relative_viscosity, max_packing_density

- :class:`Blend` -- a blend of the particle classes by mass, by default the HMX classes
  S-3 : S-2 : S-1 (:mod:`meltcast.materials`; their names are :data:`CLASS_NAMES`)
- :func:`max_packing_density` -- Phi_m of a blend (:mod:`meltcast.models`)
- :func:`relative_viscosity` -- mu_r of a suspension (:mod:`meltcast.rheology`)
- :func:`optimize` -- an Optuna study for the best blend (:mod:`meltcast.study`)
- :func:`load_materials` -- a user's matrix and 2-5 classes from a TOML file
  (:mod:`meltcast.materials_file`); ``optimize(materials=...)``, ``get_model(name, materials=...)``
- :func:`suggest` -- the next blends to measure (:mod:`meltcast.study.suggest`)
"""

from __future__ import annotations

from meltcast._version import __version__

_LAZY = {
    "Blend": ("materials", "Blend"),
    "ParticleClass": ("materials", "ParticleClass"),
    "REFERENCE_BLENDS": ("materials", "REFERENCE_BLENDS"),
    "HMX_CLASSES": ("materials", "HMX_CLASSES"),
    "CLASS_NAMES": ("materials", "CLASS_NAMES"),
    "max_packing_density": ("models", "max_packing_density"),
    "get_model": ("models", "get_model"),
    "relative_viscosity": ("rheology", "relative_viscosity"),
    "ModifiedModelFit": ("rheology", "ModifiedModelFit"),
    "optimize": ("study", "optimize"),
    "load_materials": ("materials_file", "load_materials"),
    "suggest": ("study.suggest", "suggest"),
    "OptimizeResult": ("study", "OptimizeResult"),
    "MeltcastError": ("errors", "MeltcastError"),
    "InfeasibleSolidsError": ("errors", "InfeasibleSolidsError"),
    "CompositionError": ("errors", "CompositionError"),
    "MeltcastWarning": ("errors", "MeltcastWarning"),
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        mod, attr = _LAZY[name]
        value = getattr(importlib.import_module(f".{mod}", __name__), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'meltcast' has no attribute {name!r}")


def __dir__():
    return sorted(__all__)
