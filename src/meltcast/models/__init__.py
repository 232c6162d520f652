"""Maximum packing density Phi_m of particle blends: every model, and the registry on top.

Every Phi_m model is an object with one small interface (:class:`~meltcast.models.base.PhiModel`),
so that ``optimize`` and the reports never care which one they hold:

- ``name`` : str, the key users select it by (``"dem"``, ``"gp"``, ``"cpm"``, ``"farr-groot"``);
- ``classes`` : the particle classes whose mass fractions it takes;
- ``predict(X, return_std=False)`` : ``X`` is ``(n, k) float`` mass fractions of the solids in
  class order (rows on the simplex); returns ``(n,) float`` Phi_m (solid volume fraction), and
  with ``return_std=True`` also a ``(n,) float`` standard deviation (0 for analytic models).

Layout (lower never imports higher): :mod:`.cpm` and :mod:`.farr_groot` are the numerical
kernels; :mod:`.base` wraps them as models; :mod:`.surrogate` (the DEM-trained GP) and
:mod:`.calibration` (corrections to measurements) and :mod:`.bridge` (the DEM-calibrated CPM,
the default) build on :mod:`.base`; this module, the
registry, sits above them all and imports the heavy ones only when asked for.
"""

from __future__ import annotations

from meltcast.errors import MeltcastError
from meltcast.materials import Blend
from meltcast.models.base import CPMModel, FarrGrootModel, PhiModel

__all__ = ["PhiModel", "CPMModel", "FarrGrootModel", "get_model", "max_packing_density", "MODEL_NAMES",
           "check_materials", "model_fingerprint"]


def _gp(path=None, **settings):
    from meltcast.models.surrogate import load_surrogate

    return load_surrogate(path, **settings)


def _dem(path=None):
    from meltcast.models.bridge import load_bridge

    return load_bridge(path)


_FACTORIES = {"dem": _dem, "gp": _gp, "cpm": CPMModel, "farr-groot": FarrGrootModel}
MODEL_NAMES = tuple(_FACTORIES)


#: How to build a fitted model of each kind for other materials (the refusal's second half).
_HOW_TO_BUILD = {
    "gp": "build one for them: meltcast campaign --materials {file} --dataset RUNS.csv, then meltcast surrogate "
          "--materials {file} --dataset RUNS.csv -o FILE.json, and --surrogate FILE.json",
    "dem": "calibrate one for them: meltcast calibrate --materials {file} --measured MEASURED.csv --runs shipped "
           "-o FILE.json, then --surrogate FILE.json",
}


def get_model(name: str = "cpm", materials=None, **settings) -> PhiModel:
    """Build a Phi_m model by name: ``"dem"`` (the shipped calibrated DEM bridge, or ``path=`` a
    saved one: :mod:`meltcast.models.bridge`), ``"gp"`` (the GP on the size-compressed DEM
    campaign, or ``path=`` a saved one), ``"cpm"`` or ``"farr-groot"``.

    ``materials`` (a :class:`~meltcast.materials_file.Materials`, default the shipped HMX/DNAN):
    the analytic models are built on its classes at once; a fitted model (``dem``, ``gp``) must
    have been fitted for the same classes (its recorded fingerprint), else one line refuses and
    says how to build one."""
    key = name.strip().lower()
    if key not in _FACTORIES:
        raise MeltcastError(f"unknown Phi_m model {name!r}; expected one of {', '.join(_FACTORIES)}")
    if key in ("cpm", "farr-groot"):
        if materials is not None:
            settings.setdefault("classes", materials.classes)
        return _FACTORIES[key](**settings)
    model = _FACTORIES[key](**settings)
    if materials is not None:
        check_materials(model, materials)
    return model


def model_fingerprint(model) -> str:
    """The classes' fingerprint a model was built or fitted for (:mod:`meltcast.materials_file`)."""
    from meltcast.materials_file import materials_fingerprint

    base = getattr(model, "base", None)  # a calibrated model: its base's classes
    if base is not None:
        return model_fingerprint(base)
    fp = getattr(model, "materials_fingerprint_", None)
    return fp or materials_fingerprint(model.classes)


def check_materials(model, materials) -> None:
    """Refuse (one line) a fitted model whose classes are not those of ``materials``."""
    fp = model_fingerprint(model)
    if fp == materials.classes_fingerprint:
        return
    kind = model.name.split("+")[0]
    src = materials.path or "these materials"
    how = _HOW_TO_BUILD.get(kind, "").format(file=src)
    raise MeltcastError(f"the {kind} model was fitted for other particle classes (fingerprint {fp}), not those of "
                        f"{src} ({materials.classes_fingerprint}); {how}; --model cpm or farr-groot work on any "
                        f"materials at once")


def max_packing_density(blend: Blend | str, model: str | PhiModel = "cpm") -> float:
    """Maximum packing density Phi_m (solid volume fraction) of a blend.

    Parameters
    ----------
    blend : Blend or str
        A :class:`~meltcast.materials.Blend`, or text such as ``"50:30:20"`` or ``"G-5"``.
    model : str or PhiModel
        ``"cpm"`` (default) or ``"farr-groot"``, or a model object.
    """
    if isinstance(blend, str):
        blend = Blend.parse(blend)
    m = get_model(model) if isinstance(model, str) else model
    return m.phi_m(blend)
