"""validate.py: the one number/table validator of every layer (names the key, the value, the rule)."""

import numpy as np
import pytest

from hapbridge.errors import ConfigError
from hapbridge.validate import Table, check_array, check_boolean, check_integer, check_number, load_toml


def _refused(f, *args, **kw) -> ConfigError:
    with pytest.raises(ConfigError) as ei:
        f(*args, **kw)
    return ei.value


def test_check_number_bounds_and_types():
    assert check_number("k", 2) == 2.0 and type(check_number("k", 2)) is float
    assert check_number("k", np.float32(0.5)) == 0.5        # numpy scalars are numbers too
    assert check_number("k", np.int64(3), positive=True) == 3.0
    for v in (True, np.True_, "1.0", None, float("nan"), float("inf")):
        e = _refused(check_number, "k", v)
        assert (e.key, e.rule) == ("k", "must be a finite number")
    assert _refused(check_number, "k", 0.0, positive=True).rule == "must be > 0"
    assert _refused(check_number, "k", -1e-9, nonneg=True).rule == "must be >= 0"
    assert _refused(check_number, "k", 1.5, le=1.0).rule == "must be <= 1.0"


def test_check_integer_and_boolean():
    assert check_integer("n", np.int32(4), minimum=1, maximum=8) == 4
    e = _refused(check_integer, "n", 2.0)
    assert (e.key, e.value, e.rule) == ("n", 2.0, "must be an integer")
    assert _refused(check_integer, "n", True).rule == "must be an integer"
    assert _refused(check_integer, "n", 0, minimum=1).rule == "must be >= 1"
    assert _refused(check_integer, "n", 100, maximum=99).rule == "must be <= 99"
    assert check_boolean("b", False) is False
    assert _refused(check_boolean, "b", 1).rule == "must be true or false"


def test_check_array_names_the_shape_and_shows_the_value():
    a = check_array("q0", (1, 2, 3), (3,))
    assert a.dtype == float and a.tolist() == [1.0, 2.0, 3.0]
    given = np.array([1.0, 2.0])
    out = check_array("v", given, (2,))
    out[0] = 9.0
    assert given[0] == 1.0                                   # a new array, never the caller's
    e = _refused(check_array, "q0", [0, 0, 0], (5,))
    assert (e.key, e.value, e.rule) == ("q0", [0, 0, 0], "must be 5 finite numbers")
    e = _refused(check_array, "g", np.array([[0.0, np.inf, 0.0]]), (1, 3))
    assert e.value == [[0.0, np.inf, 0.0]] and e.rule == "must be 1 x 3 finite numbers"
    assert _refused(check_array, "d", [1.0, 0.0], (2,), positive=True).rule == "must be 2 finite numbers > 0"
    assert _refused(check_array, "w", [[0, -1], [1, 0]], (2, 2), nonneg=True).rule == "must be 2 x 2 finite numbers >= 0"
    assert _refused(check_array, "x", [[1, 2], [3]], (2, 2)).key == "x"      # ragged: not an array at all
    assert _refused(check_array, "x", 1.0, (1,)).rule == "must be 1 finite number"


def test_table_refuses_unknown_keys_after_reading_or_up_front():
    t = Table({"mass_kg": 0.1, "mas_kg": 1.0}, "masters")
    assert t.number("mass_kg", positive=True) == 0.1
    e = _refused(t.reject_unknown)
    assert (e.key, e.value) == ("masters.mas_kg", 1.0) and "mass_kg" in e.rule
    # with the known keys given, before any value is read (a misspelt key is named first)
    t = Table({"chanels": []}, "calibration")
    e = _refused(t.reject_unknown, {"version", "channels"})
    assert e.key == "calibration.chanels" and "channels" in e.rule
    Table({"version": 1}, "calibration").reject_unknown({"version", "channels"})


def test_load_toml_names_the_given_key(tmp_path):
    (tmp_path / "ok.toml").write_text("a = 1\n")
    assert load_toml(tmp_path / "ok.toml") == {"a": 1}
    e = _refused(load_toml, tmp_path / "missing.toml", key="calibration_file")
    assert e.key == "calibration_file" and e.rule == "does not exist"
    (tmp_path / "bad.toml").write_text("a = [")
    e = _refused(load_toml, tmp_path / "bad.toml")
    assert e.key == "file" and e.rule.startswith("is not valid TOML")
