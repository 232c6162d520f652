"""Reports of saved studies: plotly figures (HTML, dashboard) and matplotlib PNGs.

A study saved by :func:`meltcast.study.optimize` carries its settings, the Phi_m model's
description and every trial's blend; everything here is rebuilt from those, so a report can be
made from the study file alone (plus the shipped surrogate it names).

Figures
-------
- ``ternary``: surrogate Phi_m (mean; and std) over the simplex, with the DEM runs the surrogate
  learned from, the trials, the nine reference blends and the optimum;
- ``viscosity_solids``: mu_r against the solids content for the optimum, G-5 and named blends at
  the study's shear rate; each curve diverges at its Phi_m (dotted line);
- ``viscosity_shear``: mu_r against the shear rate at the study's solids content;
- ``history``: the optimisation history; ``verification``: predicted against DEM Phi_m;
- ``castable``: the largest solids content castable under a viscosity limit ``mu_max``, per blend
  (bars from 0, so their heights compare).

Conventions shared by every figure (plotly HTML, matplotlib PNG and the figures stored with a
study for the dashboard):

- **one ternary orientation**, that of :func:`meltcast.simplex.ternary_xy`: the first class
  (S-3, coarse) at the bottom left, the second (S-2, medium) at the bottom right, the third
  (S-1, fine) at the top; tick labels give each class's fraction along its grid lines;
- **one colour per blend** (:func:`blend_colour`): the optimum is red, each of G-1..G-9 and each
  ``--blend`` extra keeps its own colour in the ternary, the viscosity curves and the bars.

Opening a study never modifies its file: SQLite files are opened read-only
(:func:`meltcast.study.storage.open_study`), without a temporary copy.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np

from meltcast.paths import writable_dir, writable_file
from meltcast.materials import HMX_CLASSES, Blend
from meltcast.simplex import ternary_xy
from meltcast.study.storage import artifact_dir, save_study

__all__ = ["StudyView", "write_html", "write_pngs", "study_note", "note_html", "blend_colour",
           "annotate_study", "figures", "ternary_spec", "viscosity_solids_spec"]

# ---- output paths: checked before any work ---------------------------------------------------

# ---- colours ----------------------------------------------------------------------------------

#: Colour of the recommended blend in every figure.
OPTIMUM_COLOUR = "#d62728"
# G-1..G-9 in order: the tab10 palette without its red (kept for the optimum); extras (``--blend``)
# take the dark tab20b shades, so no two named blends share a colour in one report.
_REFERENCE_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
                      "#bcbd22", "#17becf")
_EXTRA_COLOURS = ("#393b79", "#637939", "#8c6d31", "#843c39", "#7b4173", "#3182bd", "#31a354")


def blend_colour(name: str, extras: Sequence[str] = ()) -> str:
    """The colour of a blend in every figure: ``"optimum"`` red, ``G-k`` (also ``"G-5 (today)"``)
    the k-th reference colour, an extra blend its place in ``extras``; anything else grey."""
    key = name.split(" (", 1)[0].strip()
    if key == "optimum":
        return OPTIMUM_COLOUR
    refs = [b.name for b in Blend.references()]
    if key in refs:
        return _REFERENCE_COLOURS[refs.index(key) % len(_REFERENCE_COLOURS)]
    if name in extras:
        return _EXTRA_COLOURS[list(extras).index(name) % len(_EXTRA_COLOURS)]
    return "#444444"

def _num(v) -> float:
    """A stored number, or nan where it was undefined (stored as null)."""
    return float("nan") if v is None else float(v)


def _model_from_settings(ms: dict, materials=None):
    """The Phi_m model a study used, rebuilt from its stored description (and its materials)."""
    from meltcast.models import get_model

    name = ms.get("name", "cpm")
    classes = materials.classes if materials is not None else HMX_CLASSES
    if name.endswith("+cal"):
        from meltcast.models.calibration import CalibratedModel

        base = _model_from_settings(ms["base"], materials)
        rows = ms.get("measurements", [])
        X = np.array([[r[c.name] for c in classes] for r in rows])
        y = np.array([r["phi_m"] for r in rows])
        kw = {"noise": ms["noise"]} if "noise" in ms else {}  # studies saved before it was recorded: default
        return CalibratedModel(base, form=ms.get("form", "auto"), **kw).fit(X, y, source=ms.get("source", ""))
    if name in ("gp", "dem"):
        p = ms.get("path")
        return get_model(name, materials=materials,
                         path=None if p in (None, "") or str(p).startswith("shipped:") else p)
    return get_model(name, materials=materials)


class StudyView:
    """Everything a report needs from one study, as arrays."""

    def __init__(self, study, extra_blends: Sequence[str] = ()):
        import optuna

        self.study = study
        a = study.user_attrs
        self.settings = {k: a.get(k) for k in ("objective", "solids", "shear", "model", "convention",
                                               "viscosity_model", "bounds", "kappa", "seed", "version")}
        self.model_settings = a.get("model_settings", {"name": a.get("model", "cpm")})
        from meltcast.materials_file import Materials, default_materials

        md = a.get("materials_file")
        self.materials = Materials.from_dict(md) if md else default_materials()
        self.classes = self.materials.classes
        #: the study's own HMX classes: the reference blends G-1..G-9 and the ternary key apply
        self.hmx = md is None
        self.model = _model_from_settings(self.model_settings, self.materials)
        self.names = [c.name for c in self.classes]
        done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE and "blend" in t.user_attrs]
        self.trials = done
        self.X_trials = np.array([[t.user_attrs["blend"][n] for n in self.names] for t in done])
        best = study.best_trial
        self.best = np.array([best.user_attrs["blend"][n] for n in self.names])
        self.best_trial = best
        base = getattr(self.model, "base", self.model)
        self.X_dem = getattr(base, "X_train_", np.zeros((0, len(self.names))))
        self.y_dem = getattr(base, "y_train_", np.zeros(0))
        self.verification = a.get("verification", [])
        self.extra = [Blend.parse(b, self.classes) for b in extra_blends]
        self.extra_names = [b.name or b.label() for b in self.extra]

    def colour(self, name: str) -> str:
        """This blend's colour in every figure of the report (:func:`blend_colour`)."""
        return blend_colour(name, self.extra_names)

    @property
    def solids(self) -> float:
        return float(self.settings["solids"])

    @property
    def shear(self) -> float:
        return float(self.settings["shear"])

    def _mu(self, w, phi_m, g):
        from meltcast.rheology import relative_viscosity

        return relative_viscosity(w, phi_m, g, model=self.settings.get("viscosity_model") or "paper",
                                  convention=self.settings.get("convention") or "mass")

    def references(self) -> list:
        """G-1..G-9 where the study is on the study's HMX classes, else none."""
        return Blend.references() if self.hmx else []

    def curve_blends(self) -> list[tuple[str, np.ndarray]]:
        out = [("optimum", self.best)]
        if self.hmx:
            out.append(("G-5 (today)", Blend.parse("G-5").mass_fractions))
        out += [(n, b.mass_fractions) for n, b in zip(self.extra_names, self.extra)]
        return out

    def phi(self, X):
        return self.model.predict(np.atleast_2d(X), return_std=True)

    def grid(self, n: int = 41):
        """Blends on a simplex grid with the model's mean and std (computed once per ``n``)."""
        from meltcast.simplex import SimplexMap

        cache = self.__dict__.setdefault("_grids", {})
        if n not in cache:
            G = SimplexMap(names=self.names).grid(n)
            cache[n] = (G, *self.phi(G))
        return cache[n]

    def solids_curves(self) -> list[tuple]:
        """``(name, phi_m, w_max, w, mu_r)`` per curve blend: mu_r against the solids mass
        fraction ``w`` at the study's shear rate, up to just below ``w_max`` (where it diverges)."""
        from meltcast.rheology import max_feasible_solids

        out = []
        for name, x in self.curve_blends():
            pm = float(self.phi(x)[0][0])
            wmax = float(max_feasible_solids(pm, self.settings.get("convention") or "mass"))
            w = np.linspace(0.2, wmax * (1 - 1e-4), 200)
            out.append((name, pm, wmax, w, self._mu(w, np.full_like(w, pm), np.full_like(w, self.shear))))
        return out

    def shear_curves(self) -> list[tuple]:
        """``(name, shear rates, mu_r)`` per curve blend at the study's solids content (NaN where
        the blend cannot flow)."""
        g = np.logspace(-1, 2, 60)
        out = []
        for name, x in self.curve_blends():
            pm = float(self.phi(x)[0][0])
            mu = self._mu(np.full_like(g, self.solids), np.full_like(g, pm), g)
            out.append((name, g, np.where(np.isfinite(mu), mu, np.nan)))
        return out

    def objective_values(self) -> np.ndarray:
        """Objective value of every completed trial (NaN where not finite)."""
        return np.array([t.value if t.value is not None and math.isfinite(t.value) else np.nan for t in self.trials])

    def max_castable(self, mu_max: float):
        from meltcast.rheology import max_castable_solids

        rows = [("optimum", self.best)] + [(b.name, b.mass_fractions) for b in self.references()]
        rows += [(n, b.mass_fractions) for n, b in zip(self.extra_names, self.extra)]
        X = np.array([x for _, x in rows])
        m, _ = self.phi(X)
        w = max_castable_solids(m, mu_max, self.shear, model=self.settings.get("viscosity_model") or "paper",
                                convention=self.settings.get("convention") or "mass")
        return [(n, float(p), float(v)) for (n, _), p, v in zip(rows, m, w)]


# ---- plotly -----------------------------------------------------------------------------------

# Plotly draws its ternary with the a axis at the top corner, b at the bottom left and c at the
# bottom right; these are the blend columns that put the corners where ternary_xy puts them
# (column 0 bottom left, 1 bottom right, 2 top), so the HTML, the PNGs and the dashboard agree.
PLOTLY_ABC = (2, 0, 1)


def _tern(X):
    X = np.atleast_2d(X)
    a, b, c = PLOTLY_ABC
    return dict(a=X[:, a], b=X[:, b], c=X[:, c])


def _class_titles(classes=HMX_CLASSES) -> list[str]:
    return [f"{c.name} ({c.role})" for c in classes]


def _hover(classes=HMX_CLASSES) -> str:
    """Hover text with the fractions in blend order (plotly's a, b, c mapped back)."""
    names = [c.name for c in classes]
    letter = {col: "abc"[i] for i, col in enumerate(PLOTLY_ABC)}
    return " ".join(f"{names[j]} %{{{letter[j]}:.1%}}" for j in range(3))


def _lists(X, decimals: int = 5) -> list:
    """An array as JSON-ready nested lists, rounded: 1e-5 of a mass fraction or of Phi_m is far
    below what a figure shows, and the stored figure is a third of the size."""
    return np.round(np.asarray(X, float), decimals).tolist()


def _ternary_layout(title, classes=HMX_CLASSES) -> dict:
    t = _class_titles(classes)
    ax = dict(tickformat=".0%", dtick=0.2, showgrid=True, ticks="outside")
    return dict(title=dict(text=title), height=560, legend=dict(orientation="h", y=-0.12),
                ternary=dict(sum=1, aaxis=dict(title=dict(text=t[PLOTLY_ABC[0]]), **ax),
                             baxis=dict(title=dict(text=t[PLOTLY_ABC[1]]), **ax),
                             caxis=dict(title=dict(text=t[PLOTLY_ABC[2]]), **ax)))


def _ternary_trace(X, **kw) -> dict:
    return dict(type="scatterternary", **{k: _lists(c) for k, c in _tern(X).items()}, **kw)


def ternary_spec(v: StudyView, what: str = "mean") -> dict:
    """The ternary map as plotly's figure structure (plain dicts and lists, ``{"data": [...],
    "layout": {...}}``): what :func:`fig_ternary` wraps and :func:`annotate_study` stores as JSON
    without building plotly objects (their validation costs more than the whole figure)."""
    G, m, s = v.grid()
    z = m if what == "mean" else s
    lab = "Phi_m" if what == "mean" else "std of Phi_m"
    data = [_ternary_trace(G, mode="markers", name=f"surrogate {lab}",
                           marker=dict(color=_lists(z), colorscale="Viridis" if what == "mean" else "Magma",
                                       size=7, symbol="hexagon", colorbar=dict(title=dict(text=lab))),
                           hovertemplate=_hover(v.classes) + f"<br>{lab} %{{marker.color:.4f}}<extra></extra>")]
    if len(v.X_dem):
        data.append(_ternary_trace(v.X_dem, mode="markers", name="DEM runs",
                                   marker=dict(color="white", line=dict(color="black", width=1), size=6)))
    if len(v.X_trials):
        data.append(_ternary_trace(v.X_trials, mode="markers", name="trials",
                                   marker=dict(color="rgba(255,255,255,0.6)", size=4,
                                               line=dict(color="rgba(90,90,90,0.7)", width=0.5))))
    refs = v.references()
    if refs:
        R = np.array([b.mass_fractions for b in refs])
        data.append(_ternary_trace(R, mode="markers+text", name="G-1..G-9", text=[b.name for b in refs],
                                   textposition="top center",
                                   marker=dict(color=[v.colour(b.name) for b in refs], symbol="diamond", size=10,
                                               line=dict(color="black", width=1))))
    for n, b in zip(v.extra_names, v.extra):
        data.append(_ternary_trace(b.mass_fractions, mode="markers", name=n,
                                   marker=dict(color=v.colour(n), symbol="square", size=10,
                                               line=dict(color="black", width=1))))
    data.append(_ternary_trace(v.best, mode="markers", name="optimum",
                               marker=dict(color=v.colour("optimum"), symbol="star", size=16,
                                           line=dict(color="black", width=1))))
    return {"data": data, "layout": _ternary_layout(f"{lab} over the simplex ({v.model.name})", v.classes)}


def fig_ternary(v: StudyView, what: str = "mean"):
    import plotly.graph_objects as go

    return go.Figure(ternary_spec(v, what))


def _vline(x: float, **line) -> dict:
    """A vertical line across the plot at ``x`` (what plotly's ``add_vline`` adds)."""
    return dict(type="line", xref="x", yref="paper", x0=x, x1=x, y0=0, y1=1, line=line)


def viscosity_solids_spec(v: StudyView) -> dict:
    """mu_r against the solids content as plotly's figure structure (see :func:`ternary_spec`)."""
    data, shapes = [], []
    for name, pm, wmax, w, mu in v.solids_curves():
        # an infinite mu_r is no point (JSON has no inf); plotly leaves a gap at null
        y = [None if not math.isfinite(x) else x for x in _lists(mu, 6)]
        data.append(dict(type="scatter", x=_lists(w), y=y, name=f"{name} (Phi_m {pm:.3f})",
                         line=dict(color=v.colour(name))))
        shapes.append(_vline(wmax, dash="dot", color=v.colour(name)))
    shapes.append(_vline(v.solids, color="grey"))
    layout = dict(title=dict(text=f"Relative viscosity at {v.shear:g} 1/s"),
                  xaxis=dict(title=dict(text="solids (mass fraction)")),
                  yaxis=dict(title=dict(text="mu_r"), type="log", range=[0, 6]), height=450, shapes=shapes,
                  annotations=[dict(x=v.solids, y=1, xref="x", yref="paper", text="study solids", showarrow=False,
                                    xanchor="left", yanchor="top")])
    return {"data": data, "layout": layout}


def fig_viscosity_solids(v: StudyView):
    import plotly.graph_objects as go

    return go.Figure(viscosity_solids_spec(v))


def fig_viscosity_shear(v: StudyView):
    import plotly.graph_objects as go

    fig = go.Figure()
    for name, g, mu in v.shear_curves():
        fig.add_trace(go.Scatter(x=g, y=mu, name=name, line=dict(color=v.colour(name))))
    fig.update_layout(title=f"Relative viscosity at {v.solids:g} solids (mass)", xaxis_title="shear rate (1/s)",
                      yaxis_title="mu_r", xaxis_type="log", yaxis_type="log", height=450)
    return fig


def fig_history(v: StudyView):
    import plotly.graph_objects as go

    vals = v.objective_values()
    num = [t.number for t in v.trials]
    minimize = v.settings.get("objective") != "packing"
    best = (np.fmin if minimize else np.fmax).accumulate(np.where(np.isnan(vals), np.inf if minimize else -np.inf, vals))
    fig = go.Figure([go.Scatter(x=num, y=vals, mode="markers", name="trial"),
                     go.Scatter(x=num, y=best, mode="lines", name="best so far")])
    fig.update_layout(title="Optimisation history", xaxis_title="trial", height=400,
                      yaxis_title="mu_r (objective)" if minimize else "Phi_m lower bound (objective)",
                      yaxis_type="log" if minimize else "linear")
    return fig


def fig_verification(v: StudyView):
    import plotly.graph_objects as go

    rows = v.verification
    if not rows:
        rows = [{"trial": "-", "blend": {}, "predicted_phi_m": None, "predicted_std": None}]
    cells = [[r["trial"] for r in rows],
             [":".join(f"{100 * r['blend'].get(n, 0):.1f}" for n in v.names) if r["blend"] else "not verified" for r in rows],
             [f"{r['predicted_phi_m']:.4f} ± {r['predicted_std']:.4f}" if r.get("predicted_phi_m") is not None else "" for r in rows],
             [f"{r['dem_phi_m']:.4f} ± {r['dem_std']:.4f}" if "dem_phi_m" in r else r.get("error", "") for r in rows]]
    fig = go.Figure(go.Table(header=dict(values=["trial", ":".join(v.names) + " (wt%)", "predicted Phi_m", "DEM Phi_m"]),
                             cells=dict(values=cells)))
    fig.update_layout(title="Verification by direct DEM (optimize --verify K)", height=300)
    return fig


def fig_castable(v: StudyView, mu_max: float):
    import plotly.graph_objects as go

    rows = v.max_castable(mu_max)
    fig = go.Figure(go.Bar(x=[r[0] for r in rows], y=[r[2] for r in rows], marker_color=[v.colour(r[0]) for r in rows],
                           text=[f"{r[2]:.3f}" for r in rows], textposition="outside"))
    # bars start at 0: a bar's height is its castable solids content, not a difference
    top = max([r[2] for r in rows if math.isfinite(r[2])] + [0.0])
    fig.update_layout(title=f"Largest castable solids content, mu_r <= {mu_max:g} at {v.shear:g} 1/s",
                      yaxis_title="solids (mass fraction)", yaxis_range=[0, min(1.0, top + 0.1)], height=400)
    return fig


def blend_map_spec(v: StudyView) -> dict:
    """The blend-space map as plotly's figure structure, for any number of classes: the ternary
    (:func:`ternary_spec`) for 3; Phi_m (mean and +-1 std band) against the first class's
    fraction for 2; for 4 and 5 a matrix of pairwise maps (plotly ``splom``): every pair of
    class fractions, the trials coloured by Phi_m, the optimum marked."""
    k = len(v.names)
    if k == 3:
        return ternary_spec(v)
    if k == 2:
        G, m, sd = v.grid(201)
        order = np.argsort(G[:, 0])
        x = G[order, 0]
        data = [dict(type="scatter", x=_lists(x), y=_lists(m[order] + sd[order]), mode="lines",
                     line=dict(width=0), showlegend=False, hoverinfo="skip"),
                dict(type="scatter", x=_lists(x), y=_lists(m[order] - sd[order]), mode="lines", line=dict(width=0),
                     fill="tonexty", fillcolor="rgba(31,119,180,0.2)", name="+-1 std"),
                dict(type="scatter", x=_lists(x), y=_lists(m[order]), mode="lines", name=f"Phi_m ({v.model.name})")]
        if len(v.X_trials):
            data.append(dict(type="scatter", x=_lists(v.X_trials[:, 0]), y=_lists(v.phi(v.X_trials)[0]),
                             mode="markers", marker=dict(size=4, color="grey"), name="trials"))
        data.append(dict(type="scatter", x=[float(v.best[0])], y=[float(v.phi(v.best)[0][0])], mode="markers",
                         marker=dict(symbol="star", size=16, color=v.colour("optimum")), name="optimum"))
        return {"data": data, "layout": {"title": {"text": f"Phi_m against the {v.names[0]} fraction "
                                                           f"(the rest {v.names[1]})"},
                                         "xaxis": {"title": {"text": f"{v.names[0]} (mass fraction)"}},
                                         "yaxis": {"title": {"text": "Phi_m"}}}}
    X = v.X_trials if len(v.X_trials) else v.best[None, :]
    phi = v.phi(X)[0]
    dims = [dict(label=n, values=_lists(X[:, i])) for i, n in enumerate(v.names)]
    data = [dict(type="splom", dimensions=dims, name="trials", showupperhalf=False, diagonal=dict(visible=False),
                 marker=dict(size=4, color=_lists(phi), colorscale="Viridis", showscale=True,
                             colorbar=dict(title=dict(text="Phi_m")))),
            dict(type="splom", dimensions=[dict(label=n, values=[float(v.best[i])]) for i, n in enumerate(v.names)],
                 name="optimum", showupperhalf=False, diagonal=dict(visible=False),
                 marker=dict(symbol="star", size=14, color=v.colour("optimum"), line=dict(width=1, color="black")))]
    return {"data": data, "layout": {"title": {"text": f"Pairwise maps of the {k} class fractions: trials "
                                                       f"coloured by Phi_m ({v.model.name}), the star the optimum"},
                                     "height": 200 * k}}


def figures(v: StudyView, mu_max: float = 1000.0) -> dict:
    import plotly.graph_objects as go

    maps = ({"ternary": fig_ternary(v, "mean"), "ternary_std": fig_ternary(v, "std")} if len(v.names) == 3
            else {"blend_map": go.Figure(blend_map_spec(v))})
    return {**maps,
            "viscosity_solids": fig_viscosity_solids(v), "viscosity_shear": fig_viscosity_shear(v),
            "history": fig_history(v), "verification": fig_verification(v), "castable": fig_castable(v, mu_max)}


def _best_line(v: StudyView) -> str:
    bt = v.best_trial.user_attrs
    x = bt["blend"]
    std = f" ± {bt['phi_std']:.4f}" if "phi_std" in bt else ""
    mu = bt.get("mu_r")
    flow = f"mu_r = {mu:,.1f}" if mu is not None else "not flowable"
    return (f"**Best blend** (trial {v.best_trial.number}) {':'.join(v.names)} = "
            + " : ".join(f"{100 * x[n]:.1f}" for n in v.names)
            + f" wt%, Phi_m = {bt['phi_m']:.4f}{std}, {flow}")


def study_note(v: StudyView) -> str:
    """Markdown summary for the dashboard and the report.

    The best blend comes first, under the title: optuna-dashboard's "Best Trial" card shows the
    sampler's parameters (``u1``, ``u2`` of :class:`meltcast.simplex.SimplexMap`), and the note is
    the first thing on the study's page.
    """
    s, ms = v.settings, v.model_settings
    lines = [f"# {v.study.study_name}", "", _best_line(v), "",
             f"**Objective** {s.get('objective')} at **{s.get('solids')}** solids (mass fraction) and "
             f"**{s.get('shear')} 1/s**; viscosity model `{s.get('viscosity_model')}`, "
             f"{s.get('convention')} convention; lower-bound weight kappa = {s.get('kappa', 0)}.", "",
             f"**Phi_m model** `{ms.get('name')}`"]
    base = ms.get("base", ms)
    if base.get("name") == "gp":
        lines.append(f"- GP surrogate: {base.get('transform')} transform, {base.get('prior')} prior, "
                     f"{base.get('n_train')} DEM runs ({base.get('dataset', 'shipped dataset')}, code "
                     f"{base.get('version', '?')}), CV RMSE {base.get('cv_rmse', float('nan')):.4f}")
    if base.get("name") == "dem" and "posterior" in base:
        pp, ps = base["posterior"]["params"], base["posterior"]["std"]
        lines.append(f"- DEM bridge (CPM at true sizes, DEM residual packing per size bin), calibrated to "
                     f"{base.get('n_measured')} measured blends: surface energy {pp['surface_energy']:.2g} J/m^2 "
                     f"(log10 +- {ps['log10_surface_energy']:.2f}), friction {pp['friction']:.2f} +- "
                     f"{ps['friction']:.2f}; {base.get('n_runs', '?')} DEM runs, code {base.get('version', '?')}")
    if "form" in ms:
        lines.append(f"- calibrated to {len(ms.get('measurements', []))} measurements ({ms.get('source')}), "
                     f"form `{ms['form']}`, LOO RMSE {_num(ms.get('loo_rmse', {}).get(ms['form'])):.4f}"
                     + (f" (GP on residuals, length scale {ms['gp']['length_scale']:g} in mass fraction)"
                        if "gp" in ms else ""))
    c = v.classes
    if not v.hmx:
        lines += ["", f"**Materials** {v.materials.path or '(recorded)'} (fingerprint {v.materials.fingerprint}): "
                  f"matrix {v.materials.matrix.name}; classes " + ", ".join(f"{k.name} ({k.role})" for k in c)]
    if len(c) == 3:
        lines += ["", f"Ternary map: {c[0].name} ({c[0].role}) bottom left, {c[1].name} ({c[1].role}) bottom right, "
                  f"{c[2].name} ({c[2].role}) top; white circles the DEM runs, small dots the trials"
                  + (", diamonds G-1..G-9" if v.hmx else "") + ", the red star the best blend."]
    us = ", ".join(f"u{i + 1}" for i in range(len(c) - 1))
    lines += ["", f"{len(v.trials)} trials (the sampler draws {us} in [0, 1]; each trial's blend is "
              f"its user attribute `blend`); seed {s.get('seed')}; meltcast {s.get('version')}."]
    if v.verification:
        lines += ["", "**Verification by direct DEM**", "", f"| trial | blend ({':'.join(v.names)}, wt%) | predicted | DEM |",
                  "|---|---|---|---|"]
        for r in v.verification:
            b = ":".join(f"{100 * r['blend'][n]:.1f}" for n in v.names)
            dem = f"{r['dem_phi_m']:.4f} ± {r['dem_std']:.4f}" if "dem_phi_m" in r else r.get("error", "")
            lines.append(f"| {r['trial']} | {b} | {r['predicted_phi_m']:.4f} ± {r['predicted_std']:.4f} | {dem} |")
    return "\n".join(lines)


def note_html(markdown: str) -> str:
    """The study note (markdown) as HTML: CommonMark plus tables, raw HTML escaped (a study name
    is the user's text, not markup)."""
    from markdown_it import MarkdownIt

    return MarkdownIt("commonmark", {"html": False}).enable("table").render(markdown)


_ERROR_HOOK = """<script>window.__meltcastErrors=[];window.addEventListener('error',function(e){
window.__meltcastErrors.push(String(e.message));document.body.setAttribute('data-js-errors',
window.__meltcastErrors.join(' | '));});</script>"""


def write_html(v: StudyView, path: str | Path, mu_max: float = 1000.0) -> Path:
    """Self-contained HTML report (plotly.js inlined: works offline)."""
    import html

    figs = figures(v, mu_max)
    parts = []
    for i, (name, fig) in enumerate(figs.items()):
        parts.append(f'<section id="{name}">' + fig.to_html(full_html=False, include_plotlyjs=(i == 0),
                                                          div_id=f"fig-{name}") + "</section>")
    note = note_html(study_note(v))
    page = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>meltcast report: "
            f"{html.escape(v.study.study_name)}</title>{_ERROR_HOOK}<style>body{{font-family:sans-serif;"
            f"max-width:1100px;margin:auto}} .note{{background:#f6f6f6;padding:0.5em 1em}} "
            f".note table{{border-collapse:collapse}} .note td,.note th{{border:1px solid #ccc;padding:2px 6px}}"
            f"</style></head><body data-js-errors=''><p>meltcast study report</p>"
            f"<div class='note' id='note'>{note}</div>" + "".join(parts) + "</body></html>")
    path = writable_file(path, "report")
    path.write_text(page, encoding="utf-8")
    return path


# ---- matplotlib -------------------------------------------------------------------------------

# Grid lines, tick labels and corner label of each class share one dark colour, so a fraction is
# read along the lines of its class's colour (these are not blend colours).
_CLASS_COLOURS = ("#08306b", "#00441b", "#3f007d")
_H = float(ternary_xy(np.eye(3))[2, 1])  # the triangle's height


def _xy(X):
    """``(x, y)`` arrays of blends on the PNG ternary (:func:`meltcast.simplex.ternary_xy`)."""
    P = ternary_xy(X)
    return P[:, 0], P[:, 1]


def _triangle(ax, classes=HMX_CLASSES):
    """Ternary axes in the :func:`ternary_xy` orientation: edges, grid lines every 20 %, tick
    labels and corner labels. Class ``i``'s ticks sit on the edge from its corner to the next
    corner (counter-clockwise), where its fraction runs from 100 % at its corner to 0 %."""
    corners = ternary_xy(np.eye(3))
    centre = corners.mean(axis=0)
    ax.plot(*np.vstack([corners, corners[:1]]).T, color="k", lw=1)
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        col = _CLASS_COLOURS[i]
        edge = corners[j] - corners[i]
        out = np.array([edge[1], -edge[0]])  # normal to the tick edge, pointing away from the centre
        if np.dot(out, corners[i] - centre) < 0:
            out = -out
        out /= np.linalg.norm(out)
        for t in (0.2, 0.4, 0.6, 0.8):
            P = np.zeros((2, 3))
            P[:, i] = t
            P[0, j], P[1, k] = 1 - t, 1 - t
            x, y = _xy(P)
            ax.plot(x, y, color=col, lw=0.5, alpha=0.45)
            tx, ty = np.array([x[0], y[0]]) + 0.035 * out
            ax.text(tx, ty, f"{100 * t:.0f}%", color=col, fontsize=7, ha="center", va="center")
        c = classes[i]
        pos = corners[i] + 0.075 * (corners[i] - centre) / np.linalg.norm(corners[i] - centre)
        ax.text(*pos, f"{c.name} ({c.role})", color=col, fontsize=8, ha="center", va="center", fontweight="bold")
    ax.set_xlim(-0.14, 1.14)
    ax.set_ylim(-0.12, _H + 0.1)
    ax.set_aspect("equal")
    ax.axis("off")


def write_pngs(v: StudyView, folder: str | Path, mu_max: float = 1000.0) -> list[Path]:
    """The report's figures as PNG files (matplotlib, hand-drawn ternary axes in the orientation
    of :func:`meltcast.simplex.ternary_xy`, the same as the HTML's)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.tri import Triangulation

    folder, _ = writable_dir(folder, "PNG folder")
    out = []
    if len(v.names) == 3:
        out.append(_ternary_png(v, folder, plt, Triangulation))
    else:
        out.append(_blend_map_png(v, folder, plt))
    return out + _curves_pngs(v, folder, plt, mu_max)


def _blend_map_png(v: StudyView, folder: Path, plt) -> Path:
    """Two classes: Phi_m against the first class's fraction; four or five: pairwise maps."""
    k = len(v.names)
    if k == 2:
        G, m, sd = v.grid(201)
        o = np.argsort(G[:, 0])
        fig, ax = plt.subplots(figsize=(7, 4.5))
        ax.fill_between(G[o, 0], m[o] - sd[o], m[o] + sd[o], alpha=0.25, label="+-1 std")
        ax.plot(G[o, 0], m[o], label=f"Phi_m ({v.model.name})")
        ax.plot(v.best[0], v.phi(v.best)[0][0], "*", ms=16, color=v.colour("optimum"), mec="k", label="optimum")
        ax.set_xlabel(f"{v.names[0]} (mass fraction; the rest {v.names[1]})")
        ax.set_ylabel("Phi_m")
        ax.legend(fontsize=8)
    else:
        X = v.X_trials if len(v.X_trials) else v.best[None, :]
        phi = v.phi(X)[0]
        fig, axs = plt.subplots(k - 1, k - 1, figsize=(2.6 * (k - 1), 2.5 * (k - 1)), squeeze=False)
        for i in range(1, k):
            for j in range(k - 1):
                ax = axs[i - 1, j]
                if j >= i:
                    ax.axis("off")
                    continue
                sc = ax.scatter(X[:, j], X[:, i], c=phi, s=5, cmap="viridis")
                ax.plot(v.best[j], v.best[i], "*", ms=12, color=v.colour("optimum"), mec="k")
                if i == k - 1:
                    ax.set_xlabel(v.names[j], fontsize=8)
                if j == 0:
                    ax.set_ylabel(v.names[i], fontsize=8)
                ax.tick_params(labelsize=6)
        fig.colorbar(sc, ax=axs.ravel().tolist(), shrink=0.6, label="Phi_m of the trial")
        fig.suptitle(f"pairwise maps of the {k} class fractions (trials, star: optimum), {v.model.name} model",
                     fontsize=9)
    path = folder / "blend_map.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _ternary_png(v: StudyView, folder: Path, plt, Triangulation) -> Path:
    G, m, s = v.grid(61)
    gx, gy = _xy(G)
    tri = Triangulation(gx, gy)
    refs = v.references()
    fig, axs = plt.subplots(1, 2, figsize=(13, 5.6))
    for ax, z, lab, cmap in ((axs[0], m, "Phi_m (mean)", "viridis"), (axs[1], s, "std of Phi_m", "magma")):
        cs = ax.tricontourf(tri, z, levels=20, cmap=cmap)
        fig.colorbar(cs, ax=ax, shrink=0.75, label=lab)
        _triangle(ax, v.classes)
        if len(v.X_dem):
            ax.scatter(*_xy(v.X_dem), s=12, facecolors="white", edgecolors="k", lw=0.6, label="DEM runs", zorder=3)
        if len(v.X_trials):
            ax.scatter(*_xy(v.X_trials), s=4, c="w", edgecolors="0.4", lw=0.3, alpha=0.7, label="trials", zorder=3)
        if refs:
            R = np.array([b.mass_fractions for b in refs])
            ax.scatter(*_xy(R), marker="D", s=26, c=[v.colour(b.name) for b in refs], edgecolors="k", lw=0.5,
                       label="G-1..G-9", zorder=4)
        for b in refs:
            x, y = _xy(b.mass_fractions)
            ax.annotate(b.name, (x[0], y[0]), xytext=(3, 3), textcoords="offset points", fontsize=6)
        for n, b in zip(v.extra_names, v.extra):
            ax.scatter(*_xy(b.mass_fractions), marker="s", s=30, c=v.colour(n), edgecolors="k", lw=0.5, label=n,
                       zorder=4)
        ax.scatter(*_xy(v.best), marker="*", s=220, c=v.colour("optimum"), edgecolors="k", lw=0.8, label="optimum",
                   zorder=5)
        ax.set_title(f"{lab}, {v.model.name} model", fontsize=10)
    axs[0].legend(fontsize=7, loc="upper left", bbox_to_anchor=(-0.02, 1.0))
    fig.tight_layout()
    path = folder / "ternary.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _curves_pngs(v: StudyView, folder: Path, plt, mu_max: float) -> list[Path]:
    out = []
    fig, axs = plt.subplots(1, 2, figsize=(12, 4.5))
    for name, pm, wmax, w, mu in v.solids_curves():
        axs[0].semilogy(w, mu, color=v.colour(name), label=f"{name} (Phi_m {pm:.3f})")
        axs[0].axvline(wmax, color=v.colour(name), ls=":")
    for name, g, mu in v.shear_curves():
        axs[1].loglog(g, mu, color=v.colour(name), label=name)
    axs[0].axvline(v.solids, color="grey", lw=0.8)
    axs[0].set_ylim(1, 1e6)
    axs[0].set_xlabel("solids (mass fraction)")
    axs[0].set_ylabel("mu_r")
    axs[0].set_title(f"mu_r at {v.shear:g} 1/s (dotted: Phi_m)", fontsize=10)
    axs[0].legend(fontsize=7)
    axs[1].set_xlabel("shear rate (1/s)")
    axs[1].set_ylabel("mu_r")
    axs[1].set_title(f"mu_r at {v.solids:g} solids", fontsize=10)
    axs[1].legend(fontsize=7)
    fig.tight_layout()
    out.append(folder / "viscosity.png")
    fig.savefig(out[-1], dpi=120)
    plt.close(fig)

    fig, axs = plt.subplots(1, 2, figsize=(12, 4))
    axs[0].plot([t.number for t in v.trials], v.objective_values(), ".", ms=3)
    minimize = v.settings.get("objective") != "packing"
    if minimize:
        axs[0].set_yscale("log")
    axs[0].set_xlabel("trial")
    axs[0].set_ylabel("objective")
    axs[0].set_title("optimisation history", fontsize=10)
    rows = v.max_castable(mu_max)
    heights = [r[2] for r in rows]
    bars = axs[1].bar([r[0] for r in rows], heights, color=[v.colour(r[0]) for r in rows])
    axs[1].bar_label(bars, fmt="%.3f", fontsize=6)
    # from 0: a bar's height is the castable solids content (a cut axis exaggerates differences)
    axs[1].set_ylim(0, min(1.0, max([h for h in heights if math.isfinite(h)] + [0.0]) + 0.1))
    axs[1].set_ylabel("largest castable solids (mass fraction)")
    axs[1].set_title(f"castable under mu_r <= {mu_max:g} at {v.shear:g} 1/s", fontsize=10)
    axs[1].tick_params(axis="x", labelsize=7)
    fig.tight_layout()
    out.append(folder / "history_castable.png")
    fig.savefig(out[-1], dpi=120)
    plt.close(fig)
    return out


# optuna-dashboard's storage format for a study's note and custom figures (its _note.py and
# _custom_plot_data.py, v0.15 to 0.21): study system attributes holding the text in chunks of at
# most 2045 characters. Written here rather than through optuna_dashboard.save_note /
# save_plotly_graph_object because importing optuna_dashboard loads its whole web app (and
# scikit-learn's ensembles: 0.3 s to 2.5 s); tests/test_report.py reads what this writes back
# through optuna-dashboard itself.
_DASHBOARD_CHUNK = 2045
_NOTE_VERSION, _NOTE_PREFIX, _PLOT_PREFIX = "dashboard:note_ver", "dashboard:note_str:", "dashboard:plot_data:"


def _store_chunks(study, prefix: str, text: str, attrs: dict) -> None:
    """``text`` as the system attributes ``prefix0, prefix1, ...``; chunks a longer earlier text
    left are emptied (optuna-dashboard reads as many chunks as there are keys)."""
    n = max(1, math.ceil(len(text) / _DASHBOARD_CHUNK))
    for i in range(n):
        study._storage.set_study_system_attr(study._study_id, f"{prefix}{i}",
                                             text[i * _DASHBOARD_CHUNK:(i + 1) * _DASHBOARD_CHUNK])
    i = n
    while f"{prefix}{i}" in attrs:
        study._storage.set_study_system_attr(study._study_id, f"{prefix}{i}", "")
        i += 1


def annotate_study(study, storage_url: str, result: dict | None = None) -> None:
    """Store the note, the custom figures and the objective's name in the study (what
    optuna-dashboard shows), and the result JSON as an artifact.

    The only writer of this module: ``optimize`` calls it on the study it has just run. The
    figures are stored as plotly JSON built from plain dicts (:func:`ternary_spec`,
    :func:`viscosity_solids_spec`), in optuna-dashboard's format. The result JSON is written to a
    temporary folder that is removed once uploaded. A study run on an in-memory copy of an SQLite
    file (:class:`meltcast.study.storage.StudyBuffer`) is written to the file once, at the end.
    """
    import json
    import warnings

    import optuna

    v = StudyView(study)
    attrs = study._storage.get_study_system_attrs(study._study_id)  # what optuna-dashboard reads too
    study._storage.set_study_system_attr(study._study_id, _NOTE_VERSION, int(attrs.get(_NOTE_VERSION, 0)) + 1)
    _store_chunks(study, _NOTE_PREFIX, study_note(v), attrs)
    tern = blend_map_spec(v)
    # the dashboard's cards are ~450 px high: no legend (the note's key), small margins
    tern["layout"].update(height=450, showlegend=False, margin=dict(l=50, r=30, t=60, b=40))
    gid_map = "ternary" if len(v.names) == 3 else "blend_map"
    for gid, spec in ((gid_map, tern), ("viscosity_solids", viscosity_solids_spec(v))):
        _store_chunks(study, f"{_PLOT_PREFIX}{gid}:", json.dumps(spec, separators=(",", ":")), attrs)
    # the dashboard labels the objective with this name instead of "Objective 0"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        study.set_metric_names(["Phi_m lower bound" if v.settings.get("objective") == "packing" else "mu_r"])
    adir = artifact_dir(storage_url)
    if adir is not None and result is not None:
        from optuna.artifacts import FileSystemArtifactStore, upload_artifact

        adir.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix="meltcast-") as tmp:
            f = Path(tmp) / "result.json"
            f.write_text(json.dumps(result, indent=2))
            upload_artifact(artifact_store=FileSystemArtifactStore(str(adir)), file_path=str(f),
                            study_or_trial=study, mimetype="application/json")
    save_study(study)  # an SQLite study run in memory: all of the above in one write
