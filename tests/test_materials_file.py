"""A user's own materials: the TOML file, measured PSDs, 2-5 classes through optimize, the
fingerprint refusal, suggest, export and studies."""

import json

import numpy as np
import pytest
from scipy.special import ndtr

from meltcast.cli import main
from meltcast.materials import DNAN, HMX_CLASSES, REFERENCE_BLENDS, MeasuredPSD
from meltcast.materials_file import MaterialsError, default_materials, load_materials, read_psd_csv
from meltcast.models import CPMModel
from meltcast.simplex import SimplexMap

from .conftest import BEADS, ROOT

FOUR = ROOT / "examples" / "four" / "four.toml"
HMX_MEASURED = ROOT / "surrogate" / "hmx_measured.csv"


def run_json(capsys, argv):
    rc = main(argv)
    out = capsys.readouterr()
    assert rc == 0, out.err
    return json.loads(out.out)


def fails_one_line(capsys, argv, *words):
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in err, err
    return err


def _lognormal_csv(path, d50, sigma_ln, span=3.0, bins=60, kind="volume_percent"):
    e = d50 * np.exp(np.linspace(-span * sigma_ln, span * sigma_ln, bins + 1))
    cdf = ndtr(np.log(e / d50) / sigma_ln)
    cdf = (cdf - cdf[0]) / (cdf[-1] - cdf[0])
    rows = ["size_um," + kind]
    if kind == "volume_percent":
        rows.append(f"{e[0]:.6g},0")
        rows += [f"{x:.6g},{100 * p:.6f}" for x, p in zip(e[1:], np.diff(cdf))]
    else:
        rows += [f"{x:.6g},{100 * c:.6f}" for x, c in zip(e, cdf)]
    path.write_text("\n".join(rows) + "\n")
    return path


# -- the file ---------------------------------------------------------------------------------

def test_the_shipped_default_file_is_exactly_the_study_materials():
    m = default_materials()
    assert m.classes == HMX_CLASSES and m.matrix == DNAN
    assert m.is_default and load_materials(None) is m


def test_fingerprints_tell_materials_apart_and_ignore_what_physics_does_not_see():
    m, b = default_materials(), load_materials(BEADS)
    assert m.fingerprint != b.fingerprint and m.classes_fingerprint != b.classes_fingerprint
    renamed_source = [c.with_(source="elsewhere") for c in HMX_CLASSES]
    from meltcast.materials_file import materials_fingerprint

    assert materials_fingerprint(renamed_source) == m.classes_fingerprint
    assert materials_fingerprint([c.with_(density=1800.0) for c in HMX_CLASSES]) != m.classes_fingerprint


def test_beads_file_reads_a_measured_psd_as_given():
    b = load_materials(BEADS)
    assert b.names == ["coarse-1mm", "fine-0.1mm"] and b.matrix.name == "wax" and b.matrix.density == 900
    fine = b.classes[1]
    assert fine.psd is not None and fine.d50_um == pytest.approx(100.0, rel=0.01)
    d, w = fine.size_bins(15)
    assert np.all(np.diff(d) < 0) and w.sum() == pytest.approx(1.0)


@pytest.mark.parametrize("kind", ["volume_percent", "cumulative_percent"])
def test_a_binned_lognormal_csv_gives_the_lognormal_cpm_phi_m_within_0_002(tmp_path, kind):
    X = np.array(list(REFERENCE_BLENDS.values())) / 100.0
    classes = tuple(c.with_(psd=read_psd_csv(_lognormal_csv(tmp_path / f"{c.name}.csv", c.d50_um, c.sigma_ln,
                                                            kind=kind)))
                    for c in HMX_CLASSES)
    diff = np.abs(CPMModel(classes=classes).predict(X) - CPMModel().predict(X))
    assert diff.max() < 0.002, diff


def _write(tmp_path, text, name="m.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


_OK = """[matrix]
name = "wax"
density = 900
[[class]]
name = "A"
density = 2500
d50_um = 1000
sigma = 0.05
[[class]]
name = "B"
density = 2500
{b}
"""


@pytest.mark.parametrize("b, words", [
    ("sigma = 0.05", ["class 'B'", "missing key 'd50_um'"]),
    ("d50_um = -3\nsigma = 0.1", ["class 'B'", "d50_um = -3 must be > 0"]),
    ("d50_um = 100\nsigma = 0.1\ncolour = 'red'", ["unknown key 'colour'"]),
    ("psd = 'bad_total.csv'", ["bad_total.csv", "total 90", "not 100"]),
    ("psd = 'negative.csv'", ["negative.csv", "size_um -1 must be > 0"]),
    ("psd = 'missing.csv'", ["cannot read size distribution"]),
    ("d50_um = 100\nsigma = 0.1\nshape = 'open.stl'", ["open.stl"]),
    ("d50_um = 100\nsigma = 0.1\nshape = 'blob'", ["shape 'blob'"]),
])
def test_bad_files_end_in_one_line_naming_file_key_and_problem(tmp_path, capsys, b, words):
    (tmp_path / "bad_total.csv").write_text("size_um,volume_percent\n10,0\n20,40\n40,50\n")
    (tmp_path / "negative.csv").write_text("size_um,volume_percent\n-1,0\n20,100\n")
    # an open mesh: one triangle
    (tmp_path / "open.stl").write_text("solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\n"
                                       "vertex 0 1 0\nendloop\nendfacet\nendsolid t\n")
    p = _write(tmp_path, _OK.format(b=b))
    with pytest.raises(MaterialsError) as e:
        load_materials(p)
    for w in words:
        assert w in str(e.value)
    err = fails_one_line(capsys, ["predict", "--materials", str(p), "--model", "cpm", "--blend", "50:50"], str(p))
    for w in words:
        assert w in err


def test_class_count_and_duplicate_names_are_refused(tmp_path):
    one = _write(tmp_path, _OK.format(b="d50_um = 100\nsigma = 0.1").split("[[class]]\nname = \"B\"")[0])
    with pytest.raises(MaterialsError, match="1 \\[\\[class\\]\\] tables; give 2 to 5"):
        load_materials(one)
    dup = _write(tmp_path, _OK.format(b="d50_um = 100\nsigma = 0.1").replace('name = "B"', 'name = "A"'), "d.toml")
    with pytest.raises(MaterialsError, match="share the name 'A'"):
        load_materials(dup)


# -- 2 to 5 classes -------------------------------------------------------------------------

def test_simplex_map_for_two_four_and_five_classes():
    four = SimplexMap(names=("a", "b", "c", "d"))
    X = four.sample(40000, seed=1)
    assert np.allclose(X.sum(axis=1), 1.0) and np.all(X >= 0)
    assert np.allclose(X.mean(axis=0), 0.25, atol=0.01)  # uniform over the simplex: the flat Dirichlet's mean
    five = SimplexMap([0, 0.1, 0, 0, 0], [1, 0.3, 1, 1, 0.2], names=tuple("abcde"))
    G = five.grid(8)
    assert five.contains(G).all() and G[:, 1].min() == pytest.approx(0.1) and G[:, 4].max() <= 0.2 + 1e-12
    two = SimplexMap([0.2, 0.0], [0.9, 1.0], names=("a", "b"))
    assert np.allclose(two.map([[0.0], [1.0]])[:, 0], [0.2, 0.9])


def test_beads_optimize_returns_a_blend_keyed_by_the_two_class_names(capsys, tmp_path):
    out = run_json(capsys, ["optimize", "--materials", str(BEADS), "--model", "cpm", "--solids", "0.5",
                            "--shear", "10", "--json", "--trials", "40", "--storage", f"sqlite:///{tmp_path}/b.db"])
    assert list(out["blend"]) == ["coarse-1mm", "fine-0.1mm"]
    assert 0.2 < out["blend"]["fine-0.1mm"] < 0.5 and out["phi_m"] > 0.7
    assert out["materials"]["fingerprint"] == load_materials(BEADS).fingerprint


def test_four_classes_optimize_and_report(capsys, tmp_path):
    db = tmp_path / "f.db"
    out = run_json(capsys, ["optimize", "--materials", str(FOUR), "--model", "cpm", "--objective", "packing",
                            "--json", "--trials", "40", "--bound", "F=0.1:0.3", "--storage", f"sqlite:///{db}"])
    assert list(out["blend"]) == ["C", "M1", "M2", "F"] and 0.1 - 1e-9 <= out["blend"]["F"] <= 0.3 + 1e-9
    assert main(["report", str(db), "-o", str(tmp_path / "r.html"), "--png", str(tmp_path / "png")]) == 0
    assert (tmp_path / "png" / "blend_map.png").stat().st_size > 10_000


def test_the_default_materials_file_reproduces_todays_results_exactly():
    from meltcast.study import optimize

    a = optimize(model="cpm", trials=30).to_dict()
    b = optimize(model="cpm", trials=30, materials=ROOT / "surrogate" / "hmx_dnan.toml").to_dict()
    assert a["blend"] == b["blend"] and a["phi_m"] == b["phi_m"] and a["study"] == b["study"]


def test_a_fitted_model_refuses_other_materials_in_one_line(capsys):
    fails_one_line(capsys, ["optimize", "--materials", str(BEADS), "--model", "gp", "--solids", "0.5"],
                   "gp model was fitted for other particle classes", "--model cpm")
    fails_one_line(capsys, ["optimize", "--materials", str(BEADS), "--solids", "0.5"],
                   "dem model", "meltcast calibrate --materials")


def test_calibrate_for_other_materials_on_the_shipped_runs(capsys, tmp_path):
    meas = tmp_path / "m.csv"
    meas.write_text("coarse-1mm,fine-0.1mm,phi_m\n0.8,0.2,0.70\n0.6,0.4,0.72\n0.7,0.3,0.74\n")
    out = run_json(capsys, ["calibrate", "--materials", str(BEADS), "--measured", str(meas), "--runs", "shipped",
                            "-o", str(tmp_path / "dem.json"), "--json"])
    assert len(out["loo"]) == 3 and out["reference_blends"] == {}
    res = run_json(capsys, ["optimize", "--materials", str(BEADS), "--surrogate", str(tmp_path / "dem.json"),
                            "--solids", "0.5", "--trials", "30", "--json", "--storage", f"sqlite:///{tmp_path}/s.db"])
    assert list(res["blend"]) == ["coarse-1mm", "fine-0.1mm"] and res["total_std"] > 0


# -- suggest, export, studies -------------------------------------------------------------

def test_expected_improvement_quadrature_matches_the_closed_form():
    from scipy.stats import norm

    from meltcast.study.suggest import expected_improvement

    m, s, best = np.array([0.80, 0.82, 0.83]), np.array([0.01, 0.02, 0.001]), 0.825
    z = (m - best) / s
    exact = (m - best) * norm.cdf(z) + s * norm.pdf(z)
    assert np.allclose(expected_improvement(m, s, lambda p: p, best), exact, atol=1e-9)


def test_suggest_returns_three_distinct_blends_with_value_std_and_gain(capsys):
    out = run_json(capsys, ["suggest", "--calibration", str(HMX_MEASURED), "-n", "3", "--json"])
    s = out["suggestions"]
    assert len(s) == 3
    X = np.array([[r["blend"][n] for n in ("S-3", "S-2", "S-1")] for r in s])
    assert all(np.max(np.abs(X[i] - X[j])) >= 0.02 for i in range(3) for j in range(i))
    for r in s:
        assert 0.7 < r["phi_m"] < 0.9 and r["std"] > 0 and r["expected_gain"] >= 0
    gains = [r["expected_gain"] for r in s]
    assert gains[0] > 0


def test_export_and_studies_on_a_study_made_by_optimize(capsys, tmp_path):
    db = tmp_path / "s.db"
    assert main(["optimize", "--model", "cpm", "--trials", "20", "--storage", f"sqlite:///{db}", "--quiet"]) == 0
    capsys.readouterr()
    csv_path = tmp_path / "t.csv"
    assert main(["export", str(db), "--csv", str(csv_path)]) == 0
    lines = csv_path.read_text().splitlines()
    assert lines[0].startswith("trial,source,S-3,S-2,S-1,") and len(lines) == 1 + 21  # 20 + the polish trial
    assert any(",polish," in ln for ln in lines)
    capsys.readouterr()
    rows = run_json(capsys, ["studies", str(tmp_path), "--json"])
    assert len(rows) == 1 and rows[0]["trials"] == 21 and set(rows[0]["best_blend"]) == {"S-3", "S-2", "S-1"}
    fails_one_line(capsys, ["studies", str(tmp_path / "nothing")], "neither a folder")


def test_dem_draws_follow_a_measured_psd():
    from meltcast.dem.insert import sample_diameters
    from meltcast.materials import S1

    s, d50 = 0.3, 50.0
    e = d50 * np.exp(np.linspace(-2.5 * s, 2.5 * s, 61))
    f = np.diff(ndtr(np.log(e / d50) / s))
    f /= f.sum()
    logn = S1.with_(sigma=s / np.log(10), d50_um=d50)
    meas = logn.with_(psd=MeasuredPSD(tuple(e), tuple(f)))
    vm = []
    for c in (logn, meas):
        d = sample_diameters([c], [1.0], 100_000, 0).diameters * 1e6
        o = np.argsort(d)
        cv = np.cumsum(d[o] ** 3) / np.sum(d**3)
        vm.append(d[o][np.searchsorted(cv, 0.5)])
    assert vm[1] == pytest.approx(d50, rel=0.02) and vm[1] == pytest.approx(vm[0], rel=0.01)
    cut = sample_diameters([meas], [1.0], 2000, 0, d_min_um=40.0)
    assert cut.diameters.min() * 1e6 >= 40.0 and cut.truncation["volume_lost"][0] > 0


def test_campaign_and_surrogate_for_a_users_materials(capsys, tmp_path):
    """The gp path for other materials: campaign rows keyed by the file's class names and marked
    with its fingerprint, a surrogate fitted to them, optimize through it; the HMX default refuses
    those rows, and the shipped dataset is not offered for them."""
    runs = tmp_path / "runs.csv"
    out = run_json(capsys, ["campaign", "--materials", str(BEADS), "--dataset", str(runs), "--fidelity", "smoke",
                            "--n-space", "2", "--seeds", "1,2", "--workers", "1", "--json", "--quiet"])
    assert out["ok"] == out["submitted"] > 0 and out["failed"] == 0
    assert runs.read_text().splitlines()[0].startswith("coarse-1mm,fine-0.1mm,fidelity,")
    gp = tmp_path / "gp.json"
    assert main(["surrogate", "--materials", str(BEADS), "--dataset", str(runs), "--fidelity", "smoke",
                 "-o", str(gp), "--json"]) == 0
    capsys.readouterr()
    res = run_json(capsys, ["optimize", "--materials", str(BEADS), "--model", "gp", "--surrogate", str(gp),
                            "--solids", "0.5", "--trials", "20", "--json", "--storage", f"sqlite:///{tmp_path}/g.db"])
    assert list(res["blend"]) == ["coarse-1mm", "fine-0.1mm"]
    fails_one_line(capsys, ["surrogate", "--dataset", str(runs), "--fidelity", "smoke"], "other materials")
    fails_one_line(capsys, ["surrogate", "--materials", str(BEADS)], "--dataset")
    # the HMX default cannot append to the beads dataset
    fails_one_line(capsys, ["campaign", "--dataset", str(runs), "--fidelity", "smoke", "--n-space", "0"],
                   "coarse-1mm, fine-0.1mm")


def test_a_four_class_design_covers_corners_edges_and_the_interior():
    from meltcast.campaign import design

    X = design(8, 0, k=4)
    assert X.shape[1] == 4 and np.allclose(X.sum(axis=1), 1.0)
    assert any(np.allclose(x, np.eye(4)[3]) for x in X) and any(np.allclose(x, 0.25) for x in X)
    assert X.shape[0] == 4 + 6 * 3 + 1 + 8


def test_verify_packs_the_best_blend_of_a_users_classes(capsys, tmp_path):
    ds = tmp_path / "v.csv"
    out = run_json(capsys, ["optimize", "--materials", str(BEADS), "--model", "cpm", "--solids", "0.5", "--trials",
                            "10", "--verify", "1", "--verify-fidelity", "smoke", "--dataset", str(ds), "--json",
                            "--storage", f"sqlite:///{tmp_path}/v.db"])
    v = out["verification"][0]
    assert list(v["blend"]) == ["coarse-1mm", "fine-0.1mm"] and 0.4 < v["dem_phi_m"] < 0.9
    assert ds.read_text().startswith("coarse-1mm,fine-0.1mm,")


def test_a_database_dataset_refuses_other_classes_in_one_line():
    from meltcast.campaign.dataset import open_dataset
    from meltcast.errors import MeltcastError

    with pytest.raises(MeltcastError, match="holds the study's classes only"):
        open_dataset("sqlite:///x.db#t", names=["coarse-1mm", "fine-0.1mm"])
    assert open_dataset("sqlite:///x.db#t", names=["S-3", "S-2", "S-1"]).names == ("S-3", "S-2", "S-1")


def test_a_fidelity_contact_modulus_reaches_the_dem():
    from meltcast.campaign import FIDELITIES, run_blend
    from dataclasses import replace

    fid = replace(FIDELITIES["smoke"], youngs_modulus=5e7)
    row = run_blend([0.5, 0.3, 0.2], fid, 1, 1)
    assert json.loads(row["fidelity_settings"])["youngs_modulus"] == 5e7 and row["status"] == "ok"
    assert row["phi_core"] != run_blend([0.5, 0.3, 0.2], FIDELITIES["smoke"], 1, 1)["phi_core"]


def test_suggest_for_viscosity_asks_for_the_solids_content(capsys):
    fails_one_line(capsys, ["suggest", "--calibration", str(HMX_MEASURED), "--objective", "viscosity",
                            "--model", "cpm"], "needs --solids")
