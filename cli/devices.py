"""``hapbridge devices``: list, probe, home and calibrate devices.

Examples::

    hapbridge devices scan
    hapbridge devices scan --probe --libhd /opt/OpenHaptics/lib/libHD.so --omni "Left Omni" --omni "Right Omni"
    hapbridge devices udev-rules | sudo tee /etc/udev/rules.d/99-hapbridge.rules
    hapbridge devices list
    hapbridge devices probe point-mass --option dof=3
    hapbridge devices probe force-sensor-serial --option port=/dev/ttyACM0 --option raw_counts=true
    hapbridge devices home falcon --option firmware_file=nvent_firmware.bin
    hapbridge devices calibrate force-sensor --type force-sensor-serial \\
        --option port=/dev/ttyACM0 --out llb130.toml --tare-samples 500 --two-point 0 9.81

``--option key=value`` sets one key of the device's config table; the value
is read as a TOML value (``3``, ``1.5``, ``true``, ``[1, 2]``) and otherwise
taken as a string; dotted keys make sub-tables (``device.type=point-mass``).

Failures print one line naming the problem plus a hint for the usual lab
causes (udev rule, a process holding the port, OpenHaptics not installed) and
exit with the status of the table in docs/lab.md (2 usage or configuration, 3
device); never a traceback.
"""

from __future__ import annotations

import argparse
import sys
import time
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from hapbridge import errors
from hapbridge.drivers import registry
from hapbridge.drivers.base import HapticDevice
from hapbridge.drivers.discovery import CAN_INTERFACES
from hapbridge.drivers.hints import hint_for, holders

# --- option parsing ---------------------------------------------------------------


def parse_value(text: str) -> Any:
    """A TOML value (``3``, ``1.5``, ``true``, ``[1, 2]``, ``"s"``), else the text itself."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_options(items: Sequence[str] | None) -> dict[str, Any]:
    """``["a=1", "b.c=x"]`` -> ``{"a": 1, "b": {"c": "x"}}``; a malformed item is a ConfigError."""
    out: dict[str, Any] = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise errors.ConfigError("--option", item, "must be key=value")
        parts = key.split(".")
        table = out
        for p in parts[:-1]:
            nxt = table.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise errors.ConfigError("--option", item, f"{p!r} is already set to a value, not a table")
            table = nxt
        table[parts[-1]] = parse_value(value.strip())
    return out


# --- sub-commands -------------------------------------------------------------------


def list_devices(out: TextIO) -> int:
    """Print every registered type, its module and whether it loads."""
    table = registry.available()
    width = max(len(n) for n in table)
    for name in sorted(table):
        try:
            registry.device_class(name)
            state = "ok"
        except errors.UnknownDeviceTypeError as exc:
            reason = str(exc).split("cannot be loaded: ", 1)[-1]
            state = f"cannot load: {reason}"
        print(f"{name:<{width}}  {table[name]:<60}  {state}", file=out)
    return 0


def _describe_spec(dev: HapticDevice, out: TextIO) -> None:
    s = dev.spec
    print(f"type {dev.type_name or type(dev).__name__}: {s.model} ({s.manufacturer})", file=out)
    print(f"  sensed_dof {s.sensed_dof}, actuated_dof {s.actuated_dof}, force sensor {s.has_force_sensor}, "
          f"rotation dof {s.sensed_rotation_dof}", file=out)
    print(f"  max_force_n {s.max_force_n:g}, max_stiffness_n_per_m {s.max_stiffness_n_per_m:g}, "
          f"max_damping_ns_per_m {s.max_damping_ns_per_m:g}, workspace_radius_m {s.workspace_radius_m:g}, "
          f"nominal_rate_hz {s.nominal_rate_hz:g}", file=out)


def _fmt(a: np.ndarray | None) -> str:
    if a is None:
        return "none"
    return "[" + ", ".join(f"{x:+.6g}" for x in np.asarray(a).ravel()) + "]"


def probe(type_name: str, options: dict[str, Any], n_samples: int, out: TextIO) -> int:
    """Open a device, read ``n_samples`` samples, print its spec and the last sample, close."""
    dev = registry.create(type_name, options)
    with dev:
        _describe_spec(dev, out)
        period = 1.0 / dev.spec.nominal_rate_hz if dev.spec.nominal_rate_hz > 0 else 0.001
        sample = None
        for _ in range(max(1, n_samples)):
            sample = dev.read()
            time.sleep(period)
        print(f"sample seq {sample.seq} t {sample.timestamp_ns} ns status {sample.status!r}", file=out)
        print(f"  position_m {_fmt(sample.position_m)} velocity_m_s {_fmt(sample.velocity_m_s)}", file=out)
        print(f"  force_n {_fmt(sample.force_n)} buttons 0x{sample.buttons:x}", file=out)
        stats = getattr(dev, "transport_stats", None)
        if callable(stats):
            print(f"  transport {stats()}", file=out)
    return 0


def home_falcon(options: dict[str, Any], out: TextIO) -> int:
    """Open a Novint Falcon and run its homing procedure (``device.calibrate()``)."""
    # Homing is run here, after the instruction is printed, not inside open().
    dev = registry.create("novint-falcon", {**options, "home_on_open": False})
    with dev:
        print("homing: pull the grip fully out, then push it in, until the LED turns green ...", file=out, flush=True)
        dev.calibrate()
        s = dev.read()
        print(f"homed; position_m {_fmt(s.position_m)} status {s.status!r}", file=out)
    return 0


def calibrate_force_sensor(dev, *, out_path: Path, tare_samples: int, two_point_n: Sequence[float] | None,
                           samples_per_point: int, sheet: Sequence[float] | None, axes: Sequence[str] | None,
                           signs: Sequence[int] | None, cutoff_hz: float | None, has_scale: bool,
                           prompt: Callable[[str], str], out: TextIO) -> int:
    """Tare and (optionally) two-point or sheet-scale an opened streaming force sensor; write the file.

    Order: axes, signs, sheet scale and cutoff overrides; the two-point line
    (scale and sign, and the offset if no tare follows); then the tare, which
    sets the offsets from ``tare_samples`` frames at rest.
    """
    from hapbridge.drivers.force_sensor import calibration as cal_mod

    if two_point_n is None and sheet is None and not has_scale:
        raise errors.ConfigError("calibrate", None, "no scale: give --two-point F1_N F2_N, --sheet ..., or the "
                                 "sensor's calibration / calibration_file option")
    cal = dev.calibration
    n = cal.n_channels
    for name, seq in (("--axes", axes), ("--signs", signs)):
        if seq is not None and len(seq) != n:
            raise errors.ConfigError(name, list(seq), f"needs {n} values (one per channel)")
    for c in range(n):
        changes: dict[str, Any] = {}
        if axes is not None:
            if axes[c] not in cal_mod.AXES:
                raise errors.ConfigError("--axes", list(axes), "each axis must be x, y or z")
            changes["axis"] = cal_mod.AXES.index(axes[c])
        if signs is not None:
            if signs[c] not in (1, -1):
                raise errors.ConfigError("--signs", list(signs), "each sign must be 1 or -1")
            changes["sign"] = signs[c]
        if sheet is not None:
            changes["scale_n_per_count"] = cal_mod.sheet_scale_n_per_count(*sheet, key="--sheet")
            changes["source"] = "sheet"
        if changes:
            cal = cal.with_channel(c, **changes)
    if cutoff_hz is not None:
        cal = cal_mod.Calibration(cal.channels, cutoff_hz)
    if two_point_n is not None:
        f1, f2 = two_point_n
        for c in range(n):
            means = []
            for f in (f1, f2):
                prompt(f"apply {f:g} N along channel {c} (axis {cal_mod.AXES[cal.channels[c].axis]}), "
                       f"hold still and press Enter ")
                means.append(float(dev.collect_counts(samples_per_point)[:, c].mean()))
            offset, scale, sign = cal_mod.two_point(means[0], f1, means[1], f2)
            cal = cal.with_channel(c, offset_counts=offset, scale_n_per_count=scale, sign=sign, source="two-point")
            print(f"channel {c}: {means[0]:.1f} counts at {f1:g} N, {means[1]:.1f} counts at {f2:g} N -> "
                  f"scale {scale:.6g} N/count, sign {sign:+d}", file=out)
    if tare_samples > 0:
        prompt("unload the sensor (nothing touching it), hold still and press Enter ")
        offsets = dev.collect_counts(tare_samples).mean(axis=0)
        cal = cal.with_offsets(offsets)
        print(f"tare over {tare_samples} samples: offsets {_fmt(offsets)} counts", file=out)
    cal_mod.save_calibration(cal, out_path, comment=f"written by `hapbridge devices calibrate` on "
                             f"{time.strftime('%Y-%m-%dT%H:%M:%S%z')} from {dev.type_name}")
    print(f"wrote {out_path}", file=out)
    return 0


def scan_devices(out: TextIO, *, probe: bool, probe_s: float, can_interfaces, libhd: str | None,
                 omni_names, **scan_kw) -> int:
    """Print what :func:`hapbridge.drivers.discovery.scan` finds, with the snippet for each."""
    from hapbridge.drivers import discovery

    if not probe_s > 0:
        raise errors.ConfigError("--probe-seconds", probe_s, "must be > 0")
    found, notes = discovery.scan(probe=probe, probe_s=probe_s, can_interfaces=can_interfaces,
                                  libhd_path=libhd, omni_names=omni_names or (None,), **scan_kw)
    print(f"found {len(found)} device(s)" + (":" if found else ""), file=out)
    for f in found:
        print(f"  {f.kind:<14} {f.where}: {f.detail}", file=out)
        for line in f.snippet.splitlines():
            print(f"      {line}", file=out)
        if f.problem:
            print(f"      problem: {f.problem}", file=out)
    for note in notes:
        print(f"  note: {note}", file=out)
    if found:
        print("Falcon: `device = ...` and force sensor: `force_sensor = ...` go into the [devices.options] of a "
              "sensorized slave (configs/lab_slave.toml); an Omni's lines into a [[devices]] entry "
              "(configs/lab_master.toml). Then: hapbridge check --config SITE.toml", file=out)
    return 0


# --- argparse wiring -----------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="devices_action", metavar="ACTION")
    p = sub.add_parser("scan", help="what is plugged in (Falcons, serial ports, CAN, OpenHaptics), with config snippets")
    p.add_argument("--probe", action="store_true",
                   help="open each serial port and listen for the force DAQ's frames (resets some boards)")
    p.add_argument("--probe-seconds", type=float, default=0.5, metavar="S", help="listening time per port (0.5)")
    p.add_argument("--can-interface", action="append", default=None, metavar="NAME",
                   help=f"python-can interface to detect (repeatable; default {', '.join(CAN_INTERFACES)})")
    p.add_argument("--libhd", default=None, metavar="PATH", help="the OpenHaptics libHD to load (default: the system's)")
    p.add_argument("--omni", action="append", default=None, metavar="NAME",
                   help="an OpenHaptics configuration name to open (repeatable; default the default device)")
    sub.add_parser("udev-rules", help="print the udev rules file (udev/99-hapbridge.rules)")
    sub.add_parser("list", help="registered device types, their module and whether they load")

    def options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--option", "-o", action="append", default=[], metavar="KEY=VALUE",
                       help="a key of the device's config table (repeatable)")

    p = sub.add_parser("probe", help="open a device, read a few samples, print its spec and a sample")
    p.add_argument("type", help="device type name (see `hapbridge devices list`)")
    p.add_argument("--samples", type=int, default=5, help="samples to read (default 5)")
    options(p)
    p = sub.add_parser("home", help="run a device's homing procedure")
    p.add_argument("what", choices=["falcon"])
    options(p)
    p = sub.add_parser("calibrate", help="tare / two-point calibrate a force sensor and write a calibration file")
    p.add_argument("what", choices=["force-sensor"])
    p.add_argument("--type", default="force-sensor-serial", choices=["force-sensor-serial", "force-sensor-can"])
    p.add_argument("--out", required=True, type=Path, help="calibration TOML file to write")
    p.add_argument("--tare-samples", type=int, default=200, help="frames averaged at rest (0: no tare)")
    p.add_argument("--two-point", nargs=2, type=float, metavar=("F1_N", "F2_N"),
                   help="two known loads (N) applied in turn to each channel")
    p.add_argument("--samples-per-point", type=int, default=200, help="frames averaged per known load")
    p.add_argument("--sheet", nargs=5, type=float,
                   metavar=("CAPACITY_N", "RATED_MV_PER_V", "EXCITATION_V", "GAIN", "ADC_COUNTS_PER_V"),
                   help="scale from the calibration sheet, for every channel")
    p.add_argument("--axes", help="comma-separated axis per channel, e.g. z or x,y,z")
    p.add_argument("--signs", help="comma-separated sign per channel, e.g. 1 or 1,-1,1")
    p.add_argument("--cutoff-hz", type=float, help="digital low-pass cutoff written to the file (0: off)")
    options(p)
    parser.set_defaults(_devices_parser=parser)


def run(args: argparse.Namespace, *, out: TextIO | None = None, err: TextIO | None = None,
        prompt: Callable[[str], str] | None = None) -> int:
    """Run one ``devices`` action; errors become a message, a hint and their exit status (2 or 3)."""
    out = out or sys.stdout
    err = err or sys.stderr
    action = getattr(args, "devices_action", None)
    try:
        if action == "scan":
            return scan_devices(out, probe=args.probe, probe_s=args.probe_seconds,
                                can_interfaces=args.can_interface or CAN_INTERFACES, libhd=args.libhd,
                                omni_names=args.omni)
        if action == "udev-rules":
            from hapbridge.drivers.hints import udev_rules

            out.write(udev_rules())
            return 0
        if action == "list":
            return list_devices(out)
        if action == "probe":
            return probe(args.type, parse_options(args.option), args.samples, out)
        if action == "home":
            return home_falcon(parse_options(args.option), out)
        if action == "calibrate":
            return _calibrate(args, out, prompt or _input)
        args._devices_parser.print_help(err)
        return 2
    except errors.HapbridgeError as exc:
        print(f"hapbridge devices {action}: error: {exc}", file=err)
        hint = hint_for(exc, _type_of(args))
        if hint:
            print(f"  hint: {hint}", file=err)
        if isinstance(exc, errors.DeviceBusyError):
            port = _port_of(args)
            who = holders(port) if isinstance(port, str) else []
            if who:
                print(f"  {port} is open in: {', '.join(who)}", file=err)
        return exc.exit_code
    except (EOFError, KeyboardInterrupt):
        print(f"hapbridge devices {action}: interrupted", file=err)
        return 130
    except Exception as exc:  # a driver's own bug: report it in one line, not a traceback
        print(f"hapbridge devices {action}: unexpected {type(exc).__name__}: {exc}", file=err)
        return 1


def _type_of(args: argparse.Namespace) -> str | None:
    action = getattr(args, "devices_action", None)
    if action == "probe":
        return args.type
    if action == "home":
        return "novint-falcon"
    if action == "calibrate":
        return args.type
    return None


def _port_of(args: argparse.Namespace) -> Any:
    try:
        return parse_options(getattr(args, "option", None)).get("port")
    except errors.ConfigError:
        return None


def _input(text: str) -> str:
    return input(text)


def _calibrate(args: argparse.Namespace, out: TextIO, prompt: Callable[[str], str]) -> int:
    opts = parse_options(args.option)
    has_scale = "calibration" in opts or "calibration_file" in opts
    axes = args.axes.split(",") if args.axes else None
    try:
        signs = [int(s) for s in args.signs.split(",")] if args.signs else None
    except ValueError:
        raise errors.ConfigError("--signs", args.signs, "must be comma-separated 1 or -1") from None
    for name, v in (("--tare-samples", args.tare_samples), ("--samples-per-point", args.samples_per_point)):
        if v < 0 or (name == "--samples-per-point" and v < 1):
            raise errors.ConfigError(name, v, "must be >= 1" if name == "--samples-per-point" else "must be >= 0")
    if args.two_point is None and args.sheet is None and not has_scale:
        raise errors.ConfigError("calibrate", None, "no scale: give --two-point F1_N F2_N, --sheet ..., or the "
                                 "sensor's calibration / calibration_file option")
    if args.tare_samples == 0 and args.two_point is None:
        raise errors.ConfigError("--tare-samples", 0, "nothing to measure: give --tare-samples > 0 or --two-point")
    if not has_scale:
        opts.setdefault("raw_counts", True)  # the scale comes from --two-point or --sheet
    dev = registry.create(args.type, opts)
    with dev:
        return calibrate_force_sensor(
            dev, out_path=args.out, tare_samples=args.tare_samples, two_point_n=args.two_point,
            samples_per_point=args.samples_per_point, sheet=args.sheet, axes=axes, signs=signs,
            cutoff_hz=args.cutoff_hz, has_scale=has_scale, prompt=prompt, out=out)
