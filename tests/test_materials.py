import math
import warnings

import numpy as np
import pytest
from hypothesis import example, given, strategies as st

from meltcast.errors import CompositionError, MeltcastError, MeltcastWarning
from meltcast.materials import (CLASS_NAMES, CLASS_ROLES, DNAN, HMX_CLASSES, REFERENCE_BLENDS, S1, S2, S3,
                                SUM_TOLERANCE, Blend, ParticleClass, class_order, mass_to_volume_fraction,
                                volume_to_mass_fraction)


def test_reference_blends_are_the_nine_of_the_study():
    assert list(REFERENCE_BLENDS) == [f"G-{i}" for i in range(1, 10)]
    g5 = Blend.reference("G-5")
    assert g5.as_dict() == {"S-3": 0.5, "S-2": 0.3, "S-1": 0.2}
    assert str(g5) == "G-5 50:30:20"
    assert [c.name for c in HMX_CLASSES] == ["S-3", "S-2", "S-1"]


def test_class_names_and_roles_are_data():
    assert CLASS_NAMES == tuple(c.name for c in HMX_CLASSES) == ("S-3", "S-2", "S-1")
    assert CLASS_ROLES == ("coarse", "medium", "fine")
    assert class_order() == "S-3:S-2:S-1"
    two = (S3, S1.with_(name="F"))
    assert class_order(two) == "S-3:F"
    with pytest.raises(CompositionError, match=r"expected 2 \(S-3:F\)"):
        Blend.parse("50:30:20", two)
    assert Blend.parse("70:30", two).as_dict() == {"S-3": 0.7, "F": 0.3}


@pytest.mark.parametrize("text", ["50:30:20", "0.5:0.3:0.2", " 50 : 30 : 20 ", "g-5"])
def test_parse_accepts_percent_fractions_and_names(text):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # exact input: no note
        b = Blend.parse(text)
    assert b == Blend([0.5, 0.3, 0.2]) and b.note is None


@pytest.mark.parametrize("bad, words", [
    ("50:30:10", "sums to 90; parts must sum to 100 (percent, +-0.5) or 1 (fractions, +-0.005)"),
    ("50:30", "2 parts"), ("a:b:c", "cannot read"), ("G-10", "cannot read"),
    ("50:30:20.6", "sums to 100.6;"), ("0.5:0.3:0.194", "sums to 0.994;"),
    ("60:-10:50", "part of S-2 is -10; parts must be >= 0"), ("nan:50:50", "part nan"),
])
def test_parse_rejects_bad_text(bad, words):
    with pytest.raises(CompositionError, match=re_escape(words)):
        Blend.parse(bad)


def re_escape(s):
    import re

    return re.escape(s)


@pytest.mark.parametrize("text, total", [("33.3:33.3:33.3", "99.9"), ("50:30:20.0001", "100.0001"),
                                         ("50:30:20.5", "100.5"), ("0.333:0.333:0.333", "0.999")])
def test_parse_accepts_rounding_and_says_what_it_renormalised(text, total):
    with pytest.warns(MeltcastWarning) as rec:
        b = Blend.parse(text)
    assert sum(b.fractions) == pytest.approx(1.0, abs=1e-15)
    assert b.note == str(rec[0].message)
    assert b.note.startswith(f"{text} sums to {total}, not ") and "renormalised to" in b.note
    # the warning points at the caller, not at materials.py
    assert rec[0].filename == __file__
    vals = [float(v) for v in text.split(":")]
    assert b.mass_fractions == pytest.approx(np.array(vals) / sum(vals), rel=1e-12)


def test_the_rounded_thirds_say_so_in_the_documented_words():
    with pytest.warns(MeltcastWarning):
        b = Blend.parse("33.3:33.3:33.3")
    assert b.note == "33.3:33.3:33.3 sums to 99.9, not 100; renormalised to 33.33:33.33:33.33 (S-3:S-2:S-1, percent)"
    assert b == Blend([1 / 3, 1 / 3, 1 / 3])  # the note is not part of the blend's identity


def test_the_tolerance_edge_is_where_the_documentation_says():
    assert SUM_TOLERANCE == 0.005
    with pytest.warns(MeltcastWarning):
        Blend.parse("50:30:19.5")  # 99.5: within
    with pytest.raises(CompositionError, match=r"sums to 99\.49;"):
        Blend.parse("50:30:19.49")


@pytest.mark.parametrize("fr, words", [
    ([0.5, 0.3, 0.3], "fractions 0.5:0.3:0.3 sum to 1.1, not 1 (tolerance +-0.005, so 0.995..1.005)"),
    ([0.6, 0.5, -0.1], "fraction of S-1 is -0.1; fractions must be >= 0"),
    ([0.5, float("nan"), 0.5], "finite"), ([0.5, 0.5, 0.01], "sum to 1.01"),
    ([0.5, 0.5, -1e-12], "fraction of S-1 is -1e-12"),
])
def test_blend_validation_refuses_beyond_the_tolerance(fr, words):
    with pytest.raises(CompositionError, match=re_escape(words)):
        Blend(fr)


def test_blend_within_roundoff_is_kept_unchanged_and_within_tolerance_renormalised():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        b = Blend([0.5, 0.3, 0.2 + 5e-10])
    assert b.fractions[2] == 0.2 + 5e-10 and b.note is None  # float round-off: left as given
    with pytest.warns(MeltcastWarning, match="sums to 1.002, not 1; renormalised"):
        c = Blend([0.5, 0.3, 0.202])
    assert sum(c.fractions) == pytest.approx(1.0, abs=1e-15) and c.note


@given(st.lists(st.floats(0.0, 100.0), min_size=3, max_size=3).filter(lambda v: sum(v) > 1.0))
@example([0.0, 0.0, 1.000000000001])
def test_parse_accepts_a_total_within_the_tolerance_and_no_other(parts):
    s = sum(parts)
    text = ":".join(repr(v) for v in parts)
    within = abs(s - 100.0) <= 0.5 or abs(s - 1.0) <= 0.005  # percentages, or fractions (either total)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MeltcastWarning)
        if within:
            b = Blend.parse(text)
            # a total within float round-off (1e-9) is left as given (test above), any other is
            # renormalised; hypothesis found 0:0:1.000000000001, kept as the @example
            assert sum(b.fractions) == pytest.approx(1.0, abs=1e-9)
            assert np.all(np.asarray(b.fractions) >= 0)
        else:
            with pytest.raises(CompositionError, match="sums to"):
                Blend.parse(text)


def test_volume_fractions_follow_densities():
    light = S1.with_(density=1000.0)
    b = Blend([0.5, 0.5], classes=(S3, light))
    # volumes 0.5/1905 and 0.5/1000
    v = b.volume_fractions
    assert v[1] == pytest.approx((0.5 / 1000) / (0.5 / 1000 + 0.5 / 1905))
    assert Blend.reference("G-5").volume_fractions == pytest.approx([0.5, 0.3, 0.2])


def test_mass_volume_solids_round_trip_and_hand_value():
    # 70 wt% HMX (1905) in melt of 1340: (0.7/1905) / (0.7/1905 + 0.3/1340)
    phi = mass_to_volume_fraction(0.7, 1905.0, 1340.0)
    assert phi == pytest.approx(0.000367454 / (0.000367454 + 0.000223881), rel=1e-5)
    assert volume_to_mass_fraction(phi, 1905.0, 1340.0) == pytest.approx(0.7)
    assert DNAN.density == 1340.0 and "ASSUMPTION" in DNAN.source


@given(st.floats(0.0, 1.0))
def test_volume_fraction_is_below_mass_fraction_for_denser_particles(w):
    assert mass_to_volume_fraction(w) <= w + 1e-15


def test_size_bins_are_a_truncated_lognormal_by_volume():
    d, w = S2.size_bins(41, 3.0)
    assert w.sum() == pytest.approx(1.0)
    assert np.all(np.diff(d) < 0)  # coarse first
    # volume median at d50; spread of log10 d equals sigma
    ld = np.log10(d)
    mean = np.sum(w * ld)
    assert 10**mean == pytest.approx(133.0, rel=1e-6)
    assert math.sqrt(np.sum(w * (ld - mean) ** 2)) == pytest.approx(0.216, rel=0.03)


def test_log_base_changes_the_spread():
    assert S1.sigma_ln == pytest.approx(0.514 * math.log(10))
    assert S1.with_(log_base=math.e).sigma_ln == pytest.approx(0.514)


@pytest.mark.parametrize("kw, words", [
    (dict(d50_um=-1.0), "X d50_um -1.0 must be > 0"), (dict(sigma=-0.1), "X sigma -0.1 must be >= 0"),
    (dict(log_base=1.0), "X log_base 1.0 must be > 1"), (dict(phi_mono=1.2), "X phi_mono 1.2 must lie in (0, 1)"),
    (dict(density=float("nan")), "X density nan must be > 0"),
])
def test_particle_class_validation(kw, words):
    args = dict(name="X", role="fine", d50_um=10.0, sigma=0.2)
    args.update(kw)
    with pytest.raises(MeltcastError, match=re_escape(words)):
        ParticleClass(**args)


def test_class_for_role():
    from meltcast.materials import class_for_role

    assert class_for_role("fine") is S1 and class_for_role("coarse") is S3
    assert [class_for_role(r).name for r in CLASS_ROLES] == list(CLASS_NAMES)
    with pytest.raises(MeltcastError, match="no particle class has role 'ultrafine'; the roles are coarse, medium, fine"):
        class_for_role("ultrafine")
