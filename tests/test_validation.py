"""meltcast.validation: constraints, one-line messages, argparse types and the shared choices."""

import argparse
import ast
import math
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from meltcast import validation as V
from meltcast.errors import MeltcastError
from meltcast.validation import Interval, Options, argtype, check, check_params


def test_message_names_parameter_value_and_limit():
    with pytest.raises(MeltcastError, match=r"^solids 1\.2 must lie in \(0, 1\)$"):
        check("solids", 1.2, Interval(0, 1, closed="neither"))
    with pytest.raises(MeltcastError, match=r"^--threads 0 must be a whole number in 1\.\.16$"):
        check("--threads", 0, Interval(1, 16, integer=True))
    with pytest.raises(MeltcastError, match=r"^shear 0 must be > 0$"):
        check("shear", 0, Interval(0, None, closed="neither"))
    with pytest.raises(MeltcastError, match=r"^kappa -1 must be >= 0$"):
        check("kappa", -1, Interval(0, None, closed="left"))
    with pytest.raises(MeltcastError, match=r"^convention 'Mass' must be one of mass, volume$"):
        check("convention", "Mass", Options(*V.CONVENTIONS))


@pytest.mark.parametrize("closed, low_in, high_in", [("both", True, True), ("left", True, False),
                                                      ("right", False, True), ("neither", False, False)])
def test_interval_ends(closed, low_in, high_in):
    iv = Interval(0.0, 1.0, closed=closed)
    assert iv.is_satisfied_by(0.0) is low_in
    assert iv.is_satisfied_by(1.0) is high_in
    assert iv.is_satisfied_by(0.5)
    assert not iv.is_satisfied_by(-1e-12) and not iv.is_satisfied_by(1 + 1e-12)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), "0.5", None, True, [0.5]])
def test_non_numbers_and_non_finite_never_pass(bad):
    assert not Interval().is_satisfied_by(bad)
    with pytest.raises(MeltcastError):
        check("x", bad, Interval(None, None))


def test_integer_intervals():
    iv = Interval(1, None, integer=True)
    assert check("n", 3, iv) == 3 and iv.is_satisfied_by(3.0)
    assert not iv.is_satisfied_by(2.5)
    assert not iv.is_satisfied_by(0)
    with pytest.raises(MeltcastError, match="2.5 must be a whole number >= 1"):
        check("n", 2.5, iv)


def test_numpy_values_are_shown_as_plain_numbers():
    import numpy as np
    with pytest.raises(MeltcastError, match=r"^phi_m 1\.5 must lie in \(0, 1\]$"):
        check("phi_m", np.float64(1.5), Interval(0, 1, closed="right"))
    assert check("phi_m", np.float64(0.5), Interval(0, 1)) == 0.5


def test_alternatives_and_none():
    c = [None, Interval(0, 1)]
    assert check("lo", None, c) is None
    assert check("lo", 0.3, c) == 0.3
    with pytest.raises(MeltcastError, match=r"lo 2 must lie in \[0, 1\] or be None"):
        check("lo", 2, c)
    with pytest.raises(MeltcastError, match="must be None"):
        check("x", 1, None)


def test_check_params_checks_named_entries_only():
    cons = {"solids": Interval(0, 1, closed="neither"), "objective": Options(*V.OBJECTIVES)}
    assert check_params({"solids": 0.5, "other": object}, cons)["solids"] == 0.5
    with pytest.raises(MeltcastError, match="objective 'speed' must be one of viscosity, packing"):
        check_params({"solids": 0.5, "objective": "speed"}, cons)


def test_options_with_unhashable_value_is_refused_in_one_line():
    with pytest.raises(MeltcastError, match="must be one of a, b"):
        check("x", ["a"], Options("a", "b"))


def test_bad_constraints_are_programming_errors():
    with pytest.raises(ValueError):
        Interval(1, 0)
    with pytest.raises(ValueError):
        Interval(0, 1, closed="open")
    with pytest.raises(ValueError):
        Options()


def test_argtype_gives_argparse_a_one_line_message():
    p = argparse.ArgumentParser()
    p.add_argument("--solids", type=argtype(Interval(0, 1, closed="neither")))
    p.add_argument("--n", type=argtype(Interval(1, None, integer=True), int, "a whole number"))
    assert p.parse_args(["--solids", "0.7"]).solids == 0.7
    assert p.parse_args(["--n", "5"]).n == 5
    for argv, words in ((["--solids", "1.2"], "1.2 must lie in (0, 1)"),
                        (["--solids", "x"], "'x' is not a number"),
                        (["--n", "2.5"], "'2.5' is not a whole number")):
        msgs = []
        p.error = msgs.append  # capture instead of exiting
        p.parse_args(argv)
        assert msgs and words in msgs[0], (argv, msgs)


@given(st.floats(allow_nan=True, allow_infinity=True),
       st.floats(-1e6, 1e6), st.floats(0, 1e6), st.sampled_from(["left", "right", "both", "neither"]))
def test_interval_agrees_with_the_definition(v, low, width, closed):
    high = low + width
    iv = Interval(low, high, closed=closed)
    inside = (math.isfinite(v)
              and (low < v or (v == low and closed in ("left", "both")))
              and (v < high or (v == high and closed in ("right", "both"))))
    assert iv.is_satisfied_by(v) is inside
    if not inside:
        with pytest.raises(MeltcastError) as e:
            check("p", v, iv)
        msg = str(e.value)
        assert "\n" not in msg and msg.startswith(f"p {V.format_value(v)} must ")
        # the value in the message reads back to the same number (enough digits)
        assert float(msg.split()[1]) == v or (math.isnan(v) and "nan" in msg)


def test_choices_are_tuples_of_distinct_strings():
    for name in ("OBJECTIVES", "PHI_MODELS", "CONVENTIONS", "VISCOSITY_MODELS", "CALIBRATION_FORMS",
                 "CONTACT_LAWS", "PROTOCOLS", "CONTAINERS", "CLUMP_METHODS"):
        t = getattr(V, name)
        assert isinstance(t, tuple) and t and len(set(t)) == len(t), name
        assert all(isinstance(c, str) and c == c.strip().lower() for c in t), name


def test_choices_match_the_owning_layers():
    from meltcast import rheology
    from meltcast.models import MODEL_NAMES
    from meltcast.models.calibration import FORMS

    assert tuple(rheology.MODELS) == V.VISCOSITY_MODELS
    assert rheology.CONVENTIONS == V.CONVENTIONS
    assert MODEL_NAMES == V.PHI_MODELS
    assert FORMS == V.CALIBRATION_FORMS


def test_validation_imports_only_errors_from_meltcast():
    src = Path(V.__file__).read_text()
    mods = set()
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.ImportFrom) and node.module:
            mods.add(node.module)
        elif isinstance(node, ast.Import):
            mods.update(a.name for a in node.names)
    assert {m for m in mods if m.startswith("meltcast")} == {"meltcast.errors"}
