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
- ``castable``: the largest solids content castable under a viscosity limit ``mu_max``, per blend.

Opening a study never modifies its file: SQLite files are copied to a temporary folder and the
copy is read (Optuna may create tables or migrate a schema on open).
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import Sequence

import numpy as np

from meltcast.materials import HMX_CLASSES, Blend
from meltcast.study.storage import artifact_dir

__all__ = ["StudyView", "write_html", "write_pngs", "study_note"]

def _num(v) -> float:
    """A stored number, or nan where it was undefined (stored as null)."""
    return float("nan") if v is None else float(v)


def _model_from_settings(ms: dict):
    """The Phi_m model a study used, rebuilt from its stored description."""
    from meltcast.models import get_model

    name = ms.get("name", "cpm")
    if name.endswith("+cal"):
        from meltcast.models.calibration import CalibratedModel

        base = _model_from_settings(ms["base"])
        rows = ms.get("measurements", [])
        X = np.array([[r[c.name] for c in HMX_CLASSES] for r in rows])
        y = np.array([r["phi_m"] for r in rows])
        kw = {"noise": ms["noise"]} if "noise" in ms else {}  # studies saved before it was recorded: default
        return CalibratedModel(base, form=ms.get("form", "auto"), **kw).fit(X, y, source=ms.get("source", ""))
    if name == "gp":
        p = ms.get("path")
        return get_model("gp", path=None if p in (None, "") or str(p).startswith("shipped:") else p)
    return get_model(name)


class StudyView:
    """Everything a report needs from one study, as arrays."""

    def __init__(self, study, extra_blends: Sequence[str] = ()):
        import optuna

        self.study = study
        a = study.user_attrs
        self.settings = {k: a.get(k) for k in ("objective", "solids", "shear", "model", "convention",
                                               "viscosity_model", "bounds", "kappa", "seed", "version")}
        self.model_settings = a.get("model_settings", {"name": a.get("model", "cpm")})
        self.model = _model_from_settings(self.model_settings)
        self.names = [c.name for c in HMX_CLASSES]
        done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE and "blend" in t.user_attrs]
        self.trials = done
        self.X_trials = np.array([[t.user_attrs["blend"][n] for n in self.names] for t in done])
        best = study.best_trial
        self.best = np.array([best.user_attrs["blend"][n] for n in self.names])
        self.best_trial = best
        base = getattr(self.model, "base", self.model)
        self.X_dem = getattr(base, "X_train_", np.zeros((0, 3)))
        self.y_dem = getattr(base, "y_train_", np.zeros(0))
        self.verification = a.get("verification", [])
        self.extra = [Blend.parse(b) for b in extra_blends]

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

    def curve_blends(self) -> list[tuple[str, np.ndarray]]:
        out = [("optimum", self.best), ("G-5 (today)", Blend.parse("G-5").mass_fractions)]
        out += [(b.name or b.label(), b.mass_fractions) for b in self.extra]
        return out

    def phi(self, X):
        return self.model.predict(np.atleast_2d(X), return_std=True)

    def grid(self, n: int = 41):
        """Blends on a simplex grid with the model's mean and std (computed once per ``n``)."""
        from meltcast.simplex import SimplexMap

        cache = self.__dict__.setdefault("_grids", {})
        if n not in cache:
            G = SimplexMap().grid(n)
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

        rows = [("optimum", self.best)] + [(b.name, b.mass_fractions) for b in Blend.references()]
        rows += [(b.name or b.label(), b.mass_fractions) for b in self.extra]
        X = np.array([x for _, x in rows])
        m, _ = self.phi(X)
        w = max_castable_solids(m, mu_max, self.shear, model=self.settings.get("viscosity_model") or "paper",
                                convention=self.settings.get("convention") or "mass")
        return [(n, float(p), float(v)) for (n, _), p, v in zip(rows, m, w)]


# ---- plotly -----------------------------------------------------------------------------------

def _tern(X):
    return dict(a=X[:, 0], b=X[:, 1], c=X[:, 2])


def _ternary_layout(fig, title):
    fig.update_layout(title=title, ternary=dict(sum=1, aaxis_title="S-3 (coarse)", baxis_title="S-2 (medium)",
                                                caxis_title="S-1 (fine)"), height=560,
                      legend=dict(orientation="h", y=-0.12))


def fig_ternary(v: StudyView, what: str = "mean"):
    import plotly.graph_objects as go

    G, m, s = v.grid()
    z = m if what == "mean" else s
    lab = "Phi_m" if what == "mean" else "std of Phi_m"
    fig = go.Figure()
    fig.add_trace(go.Scatterternary(**_tern(G), mode="markers", name=f"surrogate {lab}",
                                    marker=dict(color=z, colorscale="Viridis" if what == "mean" else "Magma",
                                                size=7, symbol="hexagon", colorbar=dict(title=lab)),
                                    hovertemplate=f"S-3 %{{a:.2f}} S-2 %{{b:.2f}} S-1 %{{c:.2f}}<br>{lab} %{{marker.color:.4f}}"))
    if len(v.X_dem):
        fig.add_trace(go.Scatterternary(**_tern(v.X_dem), mode="markers", name="DEM runs",
                                        marker=dict(color="white", line=dict(color="black", width=1), size=6)))
    if len(v.X_trials):
        fig.add_trace(go.Scatterternary(**_tern(v.X_trials), mode="markers", name="trials",
                                        marker=dict(color="rgba(255,255,255,0.5)", size=3)))
    R = np.array([b.mass_fractions for b in Blend.references()])
    fig.add_trace(go.Scatterternary(**_tern(R), mode="markers+text", name="G-1..G-9",
                                    text=[b.name for b in Blend.references()], textposition="top center",
                                    marker=dict(color="orange", symbol="diamond", size=9)))
    fig.add_trace(go.Scatterternary(**_tern(v.best[None, :]), mode="markers", name="optimum",
                                    marker=dict(color="red", symbol="star", size=16, line=dict(color="black", width=1))))
    _ternary_layout(fig, f"{lab} over the simplex ({v.model.name})")
    return fig


def fig_viscosity_solids(v: StudyView):
    import plotly.graph_objects as go

    fig = go.Figure()
    for i, (name, pm, wmax, w, mu) in enumerate(v.solids_curves()):
        fig.add_trace(go.Scatter(x=w, y=mu, name=f"{name} (Phi_m {pm:.3f})",
                                 line=dict(color=f"hsl({(i * 97) % 360},70%,45%)")))
        fig.add_vline(x=wmax, line=dict(dash="dot", color=f"hsl({(i * 97) % 360},70%,45%)"))
    fig.add_vline(x=v.solids, line=dict(color="grey"), annotation_text="study solids")
    fig.update_layout(title=f"Relative viscosity at {v.shear:g} 1/s", xaxis_title="solids (mass fraction)",
                      yaxis_title="mu_r", yaxis_type="log", yaxis_range=[0, 6], height=450)
    return fig


def fig_viscosity_shear(v: StudyView):
    import plotly.graph_objects as go

    fig = go.Figure()
    for name, g, mu in v.shear_curves():
        fig.add_trace(go.Scatter(x=g, y=mu, name=name))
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
    fig = go.Figure(go.Table(header=dict(values=["trial", "S-3:S-2:S-1 (wt%)", "predicted Phi_m", "DEM Phi_m"]),
                             cells=dict(values=cells)))
    fig.update_layout(title="Verification by direct DEM (optimize --verify K)", height=300)
    return fig


def fig_castable(v: StudyView, mu_max: float):
    import plotly.graph_objects as go

    rows = v.max_castable(mu_max)
    fig = go.Figure(go.Bar(x=[r[0] for r in rows], y=[r[2] for r in rows],
                           text=[f"{r[2]:.3f}" for r in rows], textposition="outside"))
    fig.update_layout(title=f"Largest castable solids content, mu_r <= {mu_max:g} at {v.shear:g} 1/s",
                      yaxis_title="solids (mass fraction)", yaxis_range=[min(r[2] for r in rows) - 0.05, 1], height=400)
    return fig


def figures(v: StudyView, mu_max: float = 1000.0) -> dict:
    return {"ternary": fig_ternary(v, "mean"), "ternary_std": fig_ternary(v, "std"),
            "viscosity_solids": fig_viscosity_solids(v), "viscosity_shear": fig_viscosity_shear(v),
            "history": fig_history(v), "verification": fig_verification(v), "castable": fig_castable(v, mu_max)}


def study_note(v: StudyView) -> str:
    """Markdown summary for the dashboard and the report."""
    s, ms = v.settings, v.model_settings
    bt = v.best_trial.user_attrs
    lines = [f"# {v.study.study_name}", "",
             f"**Objective** {s.get('objective')} at **{s.get('solids')}** solids (mass fraction) and "
             f"**{s.get('shear')} 1/s**; viscosity model `{s.get('viscosity_model')}`, "
             f"{s.get('convention')} convention; lower-bound weight kappa = {s.get('kappa', 0)}.", "",
             f"**Phi_m model** `{ms.get('name')}`"]
    base = ms.get("base", ms)
    if base.get("name") == "gp":
        lines.append(f"- GP surrogate: {base.get('transform')} transform, {base.get('prior')} prior, "
                     f"{base.get('n_train')} DEM runs ({base.get('dataset', 'shipped dataset')}, code "
                     f"{base.get('version', '?')}), CV RMSE {base.get('cv_rmse', float('nan')):.4f}")
    if "form" in ms:
        lines.append(f"- calibrated to {len(ms.get('measurements', []))} measurements ({ms.get('source')}), "
                     f"form `{ms['form']}`, LOO RMSE {_num(ms.get('loo_rmse', {}).get(ms['form'])):.4f}"
                     + (f" (GP on residuals, length scale {ms['gp']['length_scale']:g} in mass fraction)"
                        if "gp" in ms else ""))
    x = bt["blend"]
    std = f" ± {bt['phi_std']:.4f}" if "phi_std" in bt else ""
    mu = bt.get("mu_r")
    lines += ["", f"**Best blend** S-3:S-2:S-1 = {100 * x['S-3']:.1f} : {100 * x['S-2']:.1f} : {100 * x['S-1']:.1f} wt%, "
              f"Phi_m = {bt['phi_m']:.4f}{std}, mu_r = {mu:,.1f}" if mu is not None else "not flowable", "",
              f"{len(v.trials)} trials; seed {s.get('seed')}; meltcast {s.get('version')}."]
    if v.verification:
        lines += ["", "**Verification by direct DEM**", "", "| trial | blend | predicted | DEM |", "|---|---|---|---|"]
        for r in v.verification:
            b = ":".join(f"{100 * r['blend'][n]:.1f}" for n in v.names)
            dem = f"{r['dem_phi_m']:.4f} ± {r['dem_std']:.4f}" if "dem_phi_m" in r else r.get("error", "")
            lines.append(f"| {r['trial']} | {b} | {r['predicted_phi_m']:.4f} ± {r['predicted_std']:.4f} | {dem} |")
    return "\n".join(lines)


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
    note = html.escape(study_note(v))
    page = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>meltcast report: "
            f"{html.escape(v.study.study_name)}</title>{_ERROR_HOOK}<style>body{{font-family:sans-serif;"
            f"max-width:1100px;margin:auto}} pre{{white-space:pre-wrap;background:#f6f6f6;padding:1em}}</style>"
            f"</head><body data-js-errors=''><h1>meltcast study report</h1><pre>{note}</pre>"
            + "".join(parts) + "</body></html>")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(page, encoding="utf-8")
    return path


# ---- matplotlib -------------------------------------------------------------------------------

def _xy(X):
    X = np.atleast_2d(X)
    return X[:, 1] + 0.5 * X[:, 2], (math.sqrt(3) / 2) * X[:, 2]


def _triangle(ax):
    ax.plot([0, 1, 0.5, 0], [0, 0, math.sqrt(3) / 2, 0], color="k", lw=1)
    for t in (0.2, 0.4, 0.6, 0.8):  # grid lines of constant fractions
        for i in range(3):
            P = np.zeros((2, 3))
            P[:, i] = t
            j, k = (i + 1) % 3, (i + 2) % 3
            P[0, j], P[1, k] = 1 - t, 1 - t
            x, y = _xy(P)
            ax.plot(x, y, color="grey", lw=0.4, alpha=0.5)
    ax.text(0.0, -0.07, "S-3 (coarse)", ha="center", fontsize=8)
    ax.text(1.0, -0.07, "S-2 (medium)", ha="center", fontsize=8)
    ax.text(0.5, math.sqrt(3) / 2 + 0.03, "S-1 (fine)", ha="center", fontsize=8)
    ax.set_aspect("equal")
    ax.axis("off")


def write_pngs(v: StudyView, folder: str | Path, mu_max: float = 1000.0) -> list[Path]:
    """The report's figures as PNG files (matplotlib, hand-drawn ternary axes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.tri import Triangulation

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    G, m, s = v.grid(61)
    gx, gy = _xy(G)
    tri = Triangulation(gx, gy)
    fig, axs = plt.subplots(1, 2, figsize=(12, 5))
    for ax, z, lab, cmap in ((axs[0], m, "Phi_m (mean)", "viridis"), (axs[1], s, "std of Phi_m", "magma")):
        cs = ax.tricontourf(tri, z, levels=20, cmap=cmap)
        fig.colorbar(cs, ax=ax, shrink=0.8, label=lab)
        _triangle(ax)
        if len(v.X_dem):
            ax.scatter(*_xy(v.X_dem), s=12, facecolors="white", edgecolors="k", lw=0.6, label="DEM runs", zorder=3)
        if len(v.X_trials):
            ax.scatter(*_xy(v.X_trials), s=2, c="w", alpha=0.5, label="trials", zorder=3)
        R = np.array([b.mass_fractions for b in Blend.references()])
        ax.scatter(*_xy(R), marker="D", s=22, c="orange", edgecolors="k", lw=0.5, label="G-1..G-9", zorder=4)
        for b in Blend.references():
            x, y = _xy(b.mass_fractions)
            ax.annotate(b.name, (x[0], y[0]), xytext=(3, 3), textcoords="offset points", fontsize=6)
        ax.scatter(*_xy(v.best), marker="*", s=220, c="red", edgecolors="k", lw=0.8, label="optimum", zorder=5)
        ax.set_title(f"{lab}, {v.model.name} model", fontsize=10, pad=22)
    axs[0].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    out.append(folder / "ternary.png")
    fig.savefig(out[-1], dpi=120)
    plt.close(fig)

    fig, axs = plt.subplots(1, 2, figsize=(12, 4.5))
    for i, (name, pm, wmax, w, mu) in enumerate(v.solids_curves()):
        axs[0].semilogy(w, mu, color=f"C{i}", label=f"{name} (Phi_m {pm:.3f})")
        axs[0].axvline(wmax, color=f"C{i}", ls=":")
    for i, (name, g, mu) in enumerate(v.shear_curves()):
        axs[1].loglog(g, mu, color=f"C{i}", label=name)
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
    axs[1].bar([r[0] for r in rows], [r[2] for r in rows], color=["C3"] + ["C0"] * (len(rows) - 1))
    axs[1].set_ylim(min(r[2] for r in rows) - 0.05, max(r[2] for r in rows) + 0.02)
    axs[1].set_ylabel("largest castable solids (mass fraction)")
    axs[1].set_title(f"castable under mu_r <= {mu_max:g} at {v.shear:g} 1/s", fontsize=10)
    axs[1].tick_params(axis="x", labelsize=7)
    fig.tight_layout()
    out.append(folder / "history_castable.png")
    fig.savefig(out[-1], dpi=120)
    plt.close(fig)
    return out


def annotate_study(study, storage_url: str, result: dict | None = None) -> None:
    """Store the note and the custom figures in the study (what optuna-dashboard shows), and
    the result JSON as an artifact."""
    import json

    import optuna_dashboard

    v = StudyView(study)
    optuna_dashboard.save_note(study, study_note(v))
    for gid in ("ternary", "viscosity_solids"):
        fig = fig_ternary(v) if gid == "ternary" else fig_viscosity_solids(v)
        optuna_dashboard.save_plotly_graph_object(study, fig, graph_object_id=gid)
    adir = artifact_dir(storage_url)
    if adir is not None and result is not None:
        from optuna.artifacts import FileSystemArtifactStore, upload_artifact

        adir.mkdir(parents=True, exist_ok=True)
        f = Path(tempfile.mkdtemp(prefix="meltcast-")) / "result.json"
        f.write_text(json.dumps(result, indent=2))
        upload_artifact(artifact_store=FileSystemArtifactStore(str(adir)), file_path=str(f), study_or_trial=study,
                        mimetype="application/json")
