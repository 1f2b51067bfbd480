"""validate.py: the one number/table validator of every layer (names the key, the value, the rule)."""

import os
import socket
import threading

import numpy as np
import pytest

from hapbridge.errors import ConfigError
from hapbridge.validate import (
    MAX_TOML_BYTES,
    Table,
    check_array,
    check_boolean,
    check_integer,
    check_number,
    load_toml,
    matrix_shape,
    nearest,
    read_bounded,
    unknown_rule,
)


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


# --- bounded reads (issue 22): a config is a short regular file or a pipe ---------------------------

def test_what_is_not_a_regular_file_or_a_pipe_is_refused_before_a_byte_is_read(tmp_path):
    """/dev/zero would never end (the whole stream was read); a folder, a socket, a
    symlink loop are refused with one line naming the key and the path."""
    sock_path = tmp_path / "s.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(sock_path))
    (tmp_path / "loop_a").symlink_to(tmp_path / "loop_b")
    (tmp_path / "loop_b").symlink_to(tmp_path / "loop_a")
    try:
        for path, rule in (("/dev/zero", "is a character device, not a file"),
                           ("/dev/null", "is a character device, not a file"),
                           (tmp_path, "is a folder; give the TOML file"),
                           (sock_path, "cannot be read"),   # open(2) of a socket: ENXIO
                           (tmp_path / "loop_a", "cannot be read (Too many levels of symbolic links)"),
                           (tmp_path / "missing.toml", "does not exist")):
            e = _refused(load_toml, path, key="--config")
            assert e.key == "--config" and e.value == str(path) and e.rule.startswith(rule), (path, e)
            assert "\n" not in str(e)
    finally:
        server.close()


def test_a_file_longer_than_the_cap_is_refused_and_one_at_the_cap_is_read(tmp_path):
    at_cap = tmp_path / "at_cap.toml"
    body = b"a = 1\n"
    at_cap.write_bytes(body + b"#" * (MAX_TOML_BYTES - len(body) - 1) + b"\n")
    assert at_cap.stat().st_size == MAX_TOML_BYTES and load_toml(at_cap) == {"a": 1}
    over = tmp_path / "over.toml"
    over.write_bytes(at_cap.read_bytes() + b"\n")
    e = _refused(load_toml, over)
    assert e.rule.startswith(f"is longer than {MAX_TOML_BYTES} bytes")


def _fifo_writer(path, data: bytes):
    def write():
        try:
            with open(path, "wb") as fh:
                fh.write(data)
        except OSError:  # the reader gave up (a test of the cap): nothing to do
            pass
    th = threading.Thread(target=write, daemon=True)
    th.start()
    return th


def test_a_pipe_is_read_to_its_end_and_one_that_does_not_end_is_refused(tmp_path):
    fifo = tmp_path / "cfg.fifo"
    os.mkfifo(fifo)
    th = _fifo_writer(fifo, b"version = 1\nrole = 'master'\n")
    assert load_toml(fifo) == {"version": 1, "role": "master"}
    th.join(5)
    # nobody writes: refused after the timeout, never a hang
    e = _refused(read_bounded, fifo, key="--config", timeout_s=0.3)
    assert "is a pipe that gave nothing and did not end within 0.3 s" in e.rule
    # a stream longer than the cap: refused after cap + 1 bytes, not read to its end
    th = _fifo_writer(fifo, b"#" * (4 * MAX_TOML_BYTES))
    e = _refused(read_bounded, fifo)
    assert e.rule.startswith("is longer than")
    th.join(5)


def test_arrays_nested_too_deep_are_refused_not_a_recursion_error(tmp_path):
    p = tmp_path / "deep.toml"
    p.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    assert "nested too deep" in _refused(load_toml, p).rule


def test_an_unknown_key_names_the_nearest_known_one():
    e = _refused(Table({"watchdog_msec": 50, "ramp_ms": 20.0}, "safety").reject_unknown, {"watchdog_ms", "ramp_ms"})
    assert e.key == "safety.watchdog_msec"
    assert e.rule == "unknown key; did you mean watchdog_ms? known keys here: ['ramp_ms', 'watchdog_ms']"
    assert nearest("Watchdog_MS", ["watchdog_ms"]) == "watchdog_ms"          # a case slip
    assert nearest("colour", ["watchdog_ms", "ramp_ms"]) is None             # nothing near: no guess
    assert nearest("tpc", ["inproc", "tcp", "zenoh"]) == "tcp"               # two letters swapped
    assert nearest("listn", ["listen", "connect"]) == "listen"               # one missed
    assert nearest("a", ["b"]) is None                                        # too short to guess
    e = _refused(Table({"kind": "tpc"}, "link").string, "kind", choices=["inproc", "tcp", "zenoh"])
    assert e.rule == "must be one of ['inproc', 'tcp', 'zenoh']; did you mean tcp?"
    assert nearest("k" * 5000, ["k"]) is None and nearest(3, ["a"]) is None
    assert unknown_rule("zzz", ["a", "b"]) == "unknown key; known keys here: ['a', 'b']"


def test_a_matrix_of_the_wrong_shape_says_the_shape_it_has():
    assert matrix_shape([[1, 2, 3], [4, 5, 6]]) == (2, 3)
    assert matrix_shape([[1], [2, 3]]) is None and matrix_shape([]) is None and matrix_shape([[]]) is None
    e = _refused(Table({"w": [[0.5, 0.5, 0.5], [0.5, 0.5, 0.5]]}, "controller").matrix, "w", 3, 2, what="n x m")
    assert e.key == "controller.w" and e.rule == "must be 3 rows x 2 columns (n x m); it is 2 x 3"
    e = _refused(Table({"w": [[1.0], [1.0, 2.0]]}).matrix, "w", 2, 2)
    assert e.rule.endswith("it is not a list of equal rows")
