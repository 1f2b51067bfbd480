"""The bridge under real faults: the eight defects of the fault report, measured again after the fixes.

Each scenario is the one the report describes, on the shipped TDPC sim configs
(``configs/sim_*.toml`` through :func:`hapbridge.bridge.launch.site_configs`:
2 point-mass ports per site, switching TDPC, rerun ``save`` as shipped, watchdog
100 ms) with the two sites as two daemon processes on loopback, and measures
the figure the report gave. Every result carries the report's own figure as a
literal quote (``reported_before_fix``: never recomputed here), the figure
measured now (``after``), a few ``checks`` taken from the report's "must
deliver" list, and the machine load (``uptime``) at the start and end of the
scenario: the machine has 2 cores shared with other work, so timing figures
mean little without it.

1. ``stall``: SIGSTOP the slave for 90, 150 and 400 ms and the master for 150 ms
   (one run per link, TCP and zenoh, stalls 1.5 s apart, each mid contact): in
   the stalled site's records the largest command change in one period of any
   port (slew limit 1 N), the steps that used a sample older than the watchdog
   with g > 0 outside the safe state, the loop_stall / watchdog events.
2. ``restart``: SIGKILL the slave after 8 s, start a new one: seconds until the
   master leaves the safe state with the new slave; the master's link counters
   (every received sample used or counted by reason).
3. ``forged_frame``: one right-session SAMPLES frame with seq 2**31 - 1 and the
   slave's boot, over TCP (written into the live slave -> master stream by a
   relay the slave connects through, at a frame boundary, and once more from a
   rogue connection that says HELLO first) and over zenoh (published on the
   slave's key by a rogue session): the fraction of the following 3 s the master
   was safe against the 3 s before the first forged frame (the baseline: a loaded
   machine makes some steps safe anyway), and whether the forged value (77 N)
   reached ``f_mc_n[i]``.
4. ``stray_tcp``: 1000 connects to the master's port on a 2 ms schedule (2 s; no
   bytes sent; when the bench wakes late it opens the ones due) while one more
   idle socket stays open: reconnects on each site, watchdog trips and safe
   steps against as long before, bytes the rogue sockets received.
5. ``crash``: SIGKILL both daemons mid run (after 60 s; quick 10 s), once with
   rerun ``save`` (shipped) and once with rerun ``off``: the last readable
   record's distance to the kill, ``hapbridge audit`` on the remains, each
   daemon's RSS every 10 s (quick: 2 s, and no verdict on its growth: a slope
   out of 10 s is start-up; the monitor held the whole run in memory before).
6. ``disk_full``: the master writes into a 256 KiB tmpfs (own mount namespace,
   as the suite's test): exit code, message, stats.json; ``--out`` under a
   regular file and under /proc.
7. ``second_daemon``: a second master with the same ``--out`` while the first
   runs: the first one's records.arrow and run.rrd rows against its steps; a
   failed start (port in use, bad duration) into a fresh folder.
8. ``validators``: every input of the report's item 8, through ``hapbridge run``
   / ``sim`` in a fresh process: exit code, error-line length, "Traceback";
   SIGTERM at the slowest allowed rate (100 Hz).

``--quick`` runs only TCP in 1 and 3 (no zenoh), only the 150 ms slave stall,
kills the slave after 3 s in 2, and stops the crash run after 10 s.

At the end a table per defect: the report's figure (excerpts of the quote, word
for word), the figure measured now, the checks that do not hold, the checks
that could not be measured here (None: a full-disk test without mount
namespaces, for instance) and the load averages; the same rows are in the
JSON under ``table``.

Run: ``python -m bench.run faults`` (``--quick`` for the short version);
one scenario alone: ``python -m bench.bench_faults crash [--quick]``.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
import traceback
from collections import Counter
from pathlib import Path

import numpy as np
import tomli_w

from hapbridge.analysis.records import load_records
from hapbridge.bridge import launch
from hapbridge.bridge.net import protocol
from hapbridge.tests.bridge.runtime.harness import load_template, master_on_a_full_disk, seconds_to_honour_sigterm

WATCHDOG_MS = 100.0
SLEW_N = 1.0
"""The sim configs' default slew limit (max_force_step_n: 10 % of their 10 N force limit)."""
FORGED_N = 77.0
"""The forged frame's values (N): 0.5 * 77 + 0.5 * 77 would reach ``f_mc_n``."""
CLI = [sys.executable, "-m", "hapbridge.cli"]
CONNECT_TIMEOUT_S = 120.0
"""How long two sites may take to start and connect (a fresh interpreter can take tens of
seconds on this shared machine when two SCHED_FIFO daemons and other work already run)."""

CONTACT_TIMEOUT_S = 30.0
"""How long a slave may take to first push on its wall (a sine of 3 s period reaches it in ~1 s
unloaded; with the machine's load above 10 the sites spend long stretches in the safe state)."""

BEFORE = {
    "stall": "SIGSTOP the slave for 150 ms and continue it: in the slave's records, the step after the gap uses "
             "a 150 ms old sample with g = 1, `pc0` jumps to ±5 m/s and `cmd0` goes from 1.25 N to -10 N and then "
             "+10 N in consecutive steps (a 20 N swing in a person's hand on a real device). 90 ms gives a 2.4 N "
             "step; 400 ms 17–20 N. The watchdog never trips on the stalled side.",
    "restart": "Kill the slave after 8 s and start a new one: the master stays safe for ~6.2 s (one second per "
               "1000 steps the old slave ran) while the new slave is not safe — the slave follows the operator "
               "while the operator feels only damping. ~6000 frames are dropped and appear in no counter.",
    "forged_frame": "A single right-session SAMPLES frame with seq 2^31-1 (valid CRC, TCP or zenoh) keeps the "
                    "master safe for 98 % of the following seconds — until the real sequence catches up (~25 "
                    "days at 1 kHz) — and its value reaches `in{i}`.",
    "stray_tcp": "Connect to the master's port every 2 ms for 2 s (no bytes sent): the listener adopts each new "
                 "connection and drops the real one; both sites trip their watchdogs (~900 safe steps), 982/415 "
                 "reconnects, and an idle rogue socket receives the master's sample stream.",
    "crash": "After SIGKILL only `run.rrd` remains (up to the last 0.5 s chunk); `records.npz` and `stats.json` "
             "are written only at exit, so no audit is possible. The monitor keeps the whole run in memory (37 "
             "float64 columns at 1 kHz for 2 ports: ~1.1 GB per hour, doubled by the final concatenation).",
    "disk_full": "Disk full during a run: the loop keeps stepping (good) but at stop a traceback, exit 1, "
                 "`stats.json` left at 0 bytes, no records. `--out` under a regular file or under /proc: "
                 "traceback, exit 1.",
    "second_daemon": "A second master with the same `--out` is refused (exit 2, good) but it has already opened "
                     "the rerun file sink: the first daemon's `run.rrd` ends up with 0 of 5710 rows. Any failed "
                     "start (port in use, bad duration) leaves a `run.rrd` behind.",
    "validators": "`loop.rate_hz = 0.01` is accepted and the daemon then ignores `--duration` and SIGTERM (only "
                  "SIGKILL ends it); `--duration 1e300` gives an OverflowError traceback; a non-UTF-8 config or "
                  "scenario gives a UnicodeDecodeError traceback (`run` and `sim`); a 6 MB unknown key is echoed "
                  "in full (a 9-million-character error line, 7 s); `alpha_f` with a negative weight is accepted "
                  "by `run` (refused by `sim`); `out_dir = 123` with `--out` is accepted silently; the per-port "
                  "weight message repeats its first clause.",
}
"""The fault report's figures, quoted literally: what a tester measured before the fixes."""

BEFORE_FIGURES = {
    "stall": ("`cmd0` goes from 1.25 N to -10 N and then +10 N in consecutive steps",
              "90 ms gives a 2.4 N step; 400 ms 17–20 N", "The watchdog never trips on the stalled side"),
    "restart": ("the master stays safe for ~6.2 s", "~6000 frames are dropped and appear in no counter"),
    "forged_frame": ("keeps the master safe for 98 % of the following seconds", "its value reaches `in{i}`"),
    "stray_tcp": ("both sites trip their watchdogs (~900 safe steps), 982/415 reconnects",
                  "an idle rogue socket receives the master's sample stream"),
    "crash": ("After SIGKILL only `run.rrd` remains", "no audit is possible", "~1.1 GB per hour"),
    "disk_full": ("at stop a traceback, exit 1, `stats.json` left at 0 bytes, no records",
                  "`--out` under a regular file or under /proc: traceback, exit 1"),
    "second_daemon": ("the first daemon's `run.rrd` ends up with 0 of 5710 rows",
                      "Any failed start (port in use, bad duration) leaves a `run.rrd` behind"),
    "validators": ("`loop.rate_hz = 0.01` is accepted and the daemon then ignores `--duration` and SIGTERM",
                   "`--duration 1e300` gives an OverflowError traceback", "a 9-million-character error line, 7 s"),
}
"""The table's "before" column: excerpts of :data:`BEFORE`, word for word (checked in :func:`table_rows`)."""


# --- helpers ------------------------------------------------------------------------------


def _uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "load average: {:.2f}, {:.2f}, {:.2f}".format(*os.getloadavg())


def _now() -> int:
    """The daemons' clock (``perf_counter_ns``: CLOCK_MONOTONIC, one clock on one host)."""
    return time.perf_counter_ns()


def _start_pair(out: Path, link: str = "tcp", **kw) -> tuple[Path, Path, launch.SiteProcess, launch.SiteProcess]:
    m_cfg, s_cfg = launch.site_configs(out, link=link, watchdog_ms=WATCHDOG_MS, **kw)
    master = launch.SiteProcess(m_cfg, out / "master", launch.control_socket_of(m_cfg))
    slave = launch.SiteProcess(s_cfg, out / "slave", launch.control_socket_of(s_cfg))
    if not launch.wait_connected([master, slave], CONNECT_TIMEOUT_S):
        _stop(master, slave)
        raise RuntimeError(f"the two sites did not connect ({link}): {master.log_text()[-500:]} "
                           f"{slave.log_text()[-500:]}")
    return m_cfg, s_cfg, master, slave


def _stop(*sites: launch.SiteProcess) -> list[int]:
    for s in sites:
        if s.proc.poll() is None:
            os.kill(s.proc.pid, signal.SIGCONT)
            s.stop()
    return [s.wait(30) for s in sites]


def _wait_contact(master: launch.SiteProcess, timeout_s: float) -> bool:
    """Until a master port displays a contact force (a slave pushes on its wall)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        st = master.status()
        if st and max(abs(x) for x in st["remote"]) > 0.15:
            return True
        time.sleep(0.05)
    return False


def _stats(folder: Path) -> dict:
    return json.loads((folder / "stats.json").read_text())


def _records(folder: Path):
    data, c, meta = load_records(folder)
    return data, c, int(meta["n_ports"])


def _rows_in(data, c, t0: float, t1: float):
    t = data[:, c["t_ns"]]
    return data[(t >= t0) & (t <= t1)]


def _events(stats: dict, t0: float = -np.inf, t1: float = np.inf) -> dict:
    return dict(Counter(e["kind"] for e in stats["safety"]["events"] if t0 <= e["t_ns"] <= t1))


def _stall_lengths_ms(stats: dict, t0: float, t1: float) -> list[float]:
    """The gaps (ms) of the loop_stall events in a window, as the site measured them."""
    out = []
    for e in stats["safety"]["events"]:
        if e["kind"] == "loop_stall" and t0 <= e["t_ns"] <= t1:
            try:
                out.append(float(e["detail"].split("no loop step for ")[1].split(" ms")[0]))
            except (IndexError, ValueError):
                pass
    return out


def _max_abs(data, c, name: str, n: int) -> float | None:
    cols = [data[:, c[f"{name}[{i}]"]] for i in range(n)]
    vals = np.abs(np.concatenate(cols)) if data.shape[0] else np.zeros(0)
    vals = vals[np.isfinite(vals)]
    return float(vals.max()) if vals.size else None


def _site_figures(data, c, n: int, role: str) -> dict:
    """What the stall defect is about, in one site's rows (consecutive steps)."""
    if data.shape[0] < 2:
        return {"rows": int(data.shape[0])}
    steps = [np.abs(np.diff(data[:, c[f"cmd_n[{i}]"]])) for i in range(n)]
    age, g, safe = data[:, c["remote_age_ms"]], data[:, c["remote_gain"]], data[:, c["safe"]]
    old = age > WATCHDOG_MS + 1.0  # one loop period of quantisation, as the suite's test
    return {
        "rows": int(data.shape[0]),
        "max_cmd_step_n": float(max(np.nanmax(s) for s in steps)),
        "stale_sample_used_steps": int(np.sum((safe == 0) & (g > 0) & old)),
        "ramp_out_steps_on_an_old_sample": int(np.sum((safe == 1) & (g > 0) & old)),
        "safe_steps": int(np.sum(safe == 1)),
        "slew_limited_steps": int(sum(np.sum(data[:, c[f"slew_limited[{i}]"]] > 0) for i in range(n))),
        "max_step_dt_ms": float(np.nanmax(data[:, c["step_dt_ms"]])),
        "max_abs_pc": _max_abs(data, c, "v_pc_m_s" if role == "slave" else "f_pc_n", n),
        "max_abs_cmd_n": _max_abs(data, c, "cmd_n", n),
    }


def _cli(args: list[str], timeout_s: float = 60.0, **kw) -> dict:
    """One ``hapbridge`` command in a fresh process: exit code, seconds, stdout/stderr."""
    t0 = time.monotonic()
    try:
        p = subprocess.run(CLI + args, capture_output=True, text=True, timeout=timeout_s, **kw)
        rc, out, err = p.returncode, p.stdout, p.stderr
    except subprocess.TimeoutExpired as exc:
        rc, out, err = None, _text(exc.stdout), _text(exc.stderr)
    return {"rc": rc, "seconds": time.monotonic() - t0, "stdout": out, "stderr": err}


def _text(b) -> str:
    return b.decode(errors="replace") if isinstance(b, bytes) else (b or "")


def _error_line(stderr: str) -> str:
    """The line that says what went wrong (the ``error:`` line, else the last line)."""
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    for ln in lines:
        if "error:" in ln:
            return ln
    return lines[-1] if lines else ""


def _plain(s: str) -> str:
    """Without terminal colour codes (rerun's log lines have them)."""
    return re.sub(r"\x1b\[[0-9;]*m", "", s)


def _short(s: str, n: int = 300) -> str:
    return s if len(s) <= n else s[:n] + f"... ({len(s)} characters)"


def _forged_samples(session: int, boot: int, peer_boot: int) -> bytes:
    """The slave's incarnation, addressed to the master's (a sniffer learns both from the wire)."""
    return protocol.encode(protocol.Frame(protocol.MsgType.SAMPLES, session, 1, 0, 2**31 - 1, _now(),
                                          (FORGED_N, FORGED_N), boot=boot, peer_boot=peer_boot))


def _slave_hello() -> protocol.Hello:
    """The HELLO body of the shipped 2x2 TDPC slave site (as a sniffer copies it from the wire)."""
    digest = protocol.agreement_digest(protocol.two_site_agreement("tdpc", 0.0, 2, 2, 2, 2))
    return protocol.Hello(protocol.ROLE_BITS["slave"], 2, 2, 2, 2, 0.0, digest)


def _slave_boot(folder: Path, timeout_s: float = 15.0) -> int:
    """A site's incarnation, as a sniffer of the wire would learn it (from its stats.json here)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        try:
            return int(_stats(folder)["boot"])
        except (OSError, ValueError, KeyError):
            time.sleep(0.1)
    raise RuntimeError(f"no stats.json with the boot in {folder}")


def _bare_python_s() -> float:
    """Seconds a fresh ``python -c pass`` takes now (what the machine leaves a new process)."""
    t0 = time.monotonic()
    subprocess.run([sys.executable, "-c", "pass"], check=False)
    return time.monotonic() - t0


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _scenario(name: str, fn, *args) -> dict:
    """Run one defect's scenario with its quote and the load around it; a failure is a result."""
    print(f"   {name} ...", flush=True)
    load0 = _uptime()
    t0 = time.monotonic()
    try:
        res = fn(*args)
    except Exception as exc:  # noqa: BLE001 - one broken scenario must not hide the others
        res = {"error": f"{type(exc).__name__}: {exc}", "traceback_tail": traceback.format_exc().splitlines()[-6:]}
    res = {"reported_before_fix": BEFORE[name], **res,
           "load": {"start": load0, "end": _uptime()}, "wall_s": round(time.monotonic() - t0, 1)}
    failed = [k for k, v in res.get("checks", {}).items() if v is not True and v is not None]
    unmeasured = [k for k, v in res.get("checks", {}).items() if v is None]
    verdict = ("ERROR " + res["error"] if "error" in res
               else "checks hold" if not failed else "checks NOT holding: " + ", ".join(failed))
    if unmeasured:
        verdict += "; not measured: " + ", ".join(unmeasured)
    print(f"   {name}: {verdict} ({res['wall_s']} s; {res['load']['end']})", flush=True)
    return res


# --- 1. stall -----------------------------------------------------------------------------


def _stall_run(tmp: Path, link: str, stalls: list[tuple[str, int]]) -> dict:
    out = tmp / f"stall-{link}"
    _, _, master, slave = _start_pair(out, link)
    sites = {"master": master, "slave": slave}
    done = []
    try:
        if not _wait_contact(master, CONTACT_TIMEOUT_S):
            raise RuntimeError(f"no contact within {CONTACT_TIMEOUT_S:g} s ({link})")
        for k, (role, ms) in enumerate(stalls):
            time.sleep(0.3 if k == 0 else 1.5)
            pid = sites[role].proc.pid
            t_stop = _now()
            os.kill(pid, signal.SIGSTOP)
            time.sleep(ms * 1e-3)
            os.kill(pid, signal.SIGCONT)
            done.append((role, ms, t_stop, _now()))
        time.sleep(1.0)
    finally:
        codes = _stop(master, slave)
    recs = {r: _records(out / r) for r in ("master", "slave")}
    stats = {r: _stats(out / r) for r in ("master", "slave")}
    per_stall = []
    for role, ms, t_stop, t_cont in done:
        other = "master" if role == "slave" else "slave"
        t0, t1 = t_stop - 0.3e9, t_cont + 1.0e9
        item = {"stalled": role, "stop_ms": ms, "stop_ms_measured": round((t_cont - t_stop) * 1e-6, 1)}
        for r, key in ((role, "stalled_site"), (other, "other_site")):
            data, c, n = recs[r]
            item[key] = {**_site_figures(_rows_in(data, c, t0, t1), c, n, r), "events": _events(stats[r], t0, t1),
                         "loop_stalls_ms": _stall_lengths_ms(stats[r], t0, t1)}
        per_stall.append(item)
    whole = {}
    for r, (data, c, n) in recs.items():
        f = _site_figures(data, c, n, r)
        whole[r] = {"max_cmd_step_n": f["max_cmd_step_n"], "stale_sample_used_steps": f["stale_sample_used_steps"],
                    "loop_stalls": stats[r]["safety"]["loop_stalls"],
                    "loop_stall_max_ms": stats[r]["safety"]["loop_stall_max_ms"],
                    "watchdog_trips": stats[r]["safety"]["watchdog_trips"],
                    "force_slew_limited": stats[r]["safety"]["force_slew_limited"],
                    "dt_bounded_steps": stats[r]["loop"]["dt_bounded_steps"],
                    "max_step_ms": stats[r]["loop"]["max_step_ms"]}
    return {"link": link, "exit_codes": codes, "stalls": per_stall, "whole_run": whole}


def stall(tmp: Path, quick: bool) -> dict:
    links = ["tcp"] if quick else ["tcp", "zenoh"]
    stalls = [("slave", 150)] if quick else [("slave", 90), ("slave", 150), ("slave", 400), ("master", 150)]
    runs = [_stall_run(tmp, link, stalls) for link in links]
    items = [s for r in runs for s in r["stalls"]]
    checks = {
        "no command step above the slew limit (stalled site)":
            all(s["stalled_site"]["max_cmd_step_n"] <= SLEW_N + 1e-9 for s in items),
        "no command step above the slew limit (whole runs, both sites)":
            all(w["max_cmd_step_n"] <= SLEW_N + 1e-9 for r in runs for w in r["whole_run"].values()),
        "no stale sample used outside the safe state":
            all(w["stale_sample_used_steps"] == 0 for r in runs for w in r["whole_run"].values()),
        "every stall of >= 90 ms is a loop_stall on the stalled site":
            all(s["stalled_site"]["events"].get("loop_stall", 0) >= 1 for s in items),
        "clean exits": all(r["exit_codes"] == [0, 0] for r in runs),
    }
    summary = [{"link": r["link"], "stalled": s["stalled"], "stop_ms": s["stop_ms"],
                "stop_ms_measured": s["stop_ms_measured"],
                "max_cmd_step_n": round(s["stalled_site"]["max_cmd_step_n"], 4),
                "slew_limited_steps_stalled_site": s["stalled_site"]["slew_limited_steps"],
                "stale_sample_used_steps": s["stalled_site"]["stale_sample_used_steps"],
                "loop_stalls_ms_stalled_site": s["stalled_site"]["loop_stalls_ms"],
                "events_stalled_site": s["stalled_site"]["events"], "events_other_site": s["other_site"]["events"]}
               for r in runs for s in r["stalls"]]
    return {"scenario": "SIGSTOP / SIGCONT of one site mid contact, " + ", ".join(f"{r} {ms} ms" for r, ms in stalls)
                        + f"; links {links}; windows from 0.3 s before the stop to 1 s after the continue",
            "after": {"summary": summary, "runs": runs},
            "checks": checks,
            "notes": "max_cmd_step_n: largest |cmd_n[i](k+1) - cmd_n[i](k)| of any port in the window (slew limit "
                     f"{SLEW_N} N); stale_sample_used_steps: steps with safe = 0, g > 0 and remote_age_ms > watchdog "
                     "+ 1 ms (must be 0); ramp_out_steps_on_an_old_sample: steps of the designed 20 ms ramp-out in "
                     "the safe state (g falling from 1 to 0 on the last held sample)."}


# --- 2. restart ---------------------------------------------------------------------------


def restart(tmp: Path, quick: bool) -> dict:
    out = tmp / "restart"
    run_s = 3.0 if quick else 8.0
    _, s_cfg, master, slave = _start_pair(out, "tcp")
    slave2 = None
    try:
        time.sleep(run_s)
        t_kill = _now()
        os.kill(slave.proc.pid, signal.SIGKILL)
        slave.wait(10)
        t_launch = _now()
        slave2 = launch.SiteProcess(s_cfg, out / "slave2", launch.control_socket_of(s_cfg))
        connected = launch.wait_connected([master, slave2], CONNECT_TIMEOUT_S)
        time.sleep(3.0)
    finally:
        codes = _stop(master, *([slave2] if slave2 else []))
    data, c, _ = _records(out / "master")
    d2, c2, _ = _records(out / "slave2")
    d1, c1, _ = _records(out / "slave")
    t, safe, g = data[:, c["t_ns"]], data[:, c["safe"]], data[:, c["remote_gain"]]
    t2_first = d2[0, c2["t_ns"]]  # the new slave's first step
    back = t[(t > t2_first) & (safe == 0) & (g == 1.0)]  # the master out of the safe state, the channel fully in
    went_safe = t[(t > t_kill) & (safe == 1)]
    s2_t = d2[:, c2["t_ns"]]
    s2_back = s2_t[(d2[:, c2["safe"]] == 0) & (d2[:, c2["remote_gain"]] == 1.0)]
    link = _stats(out / "master")["link"]
    dr = link["dropped_reasons"]
    # every received sample is classified once when the loop takes it from the inbox; "stale" and
    # "pending_full" are later fates of accepted ones, "after_last_step" are the ones still in the
    # inbox or waiting for their release when the loop ended
    classified = (link["accepted"] + link["duplicates"] + link["reordered"] + link["too_old"] + dr["seq_jump"]
                  + dr["unknown_boot"] + dr["invalid"] + dr["inbox_full"])
    rest = link["samples_received"] - classified
    after = {
        "old_slave_ran_s": round(run_s, 1), "old_slave_steps_recorded": int(d1.shape[0]),
        "new_slave_connected": connected, "exit_codes": codes,
        "master_safe_after_kill_s (watchdog, from the last sample's send time)":
            float((went_safe[0] - t_kill) * 1e-9) if went_safe.size else None,
        "new_slave_start_up_s (launch to its first step)": float((t2_first - t_launch) * 1e-9),
        "master_back_to_g1_after_new_slave_first_step_s":
            float((back[0] - t2_first) * 1e-9) if back.size else None,
        "new_slave_at_g1_after_its_first_step_s": float((s2_back[0] - t2_first) * 1e-9) if s2_back.size else None,
        "master_safe_steps_after_new_slave_first_step": int(np.sum(safe[t > t2_first] == 1)),
        "master_link": {"samples_received": link["samples_received"],
                        **{k: link[k] for k in ("accepted", "duplicates", "reordered", "too_old", "stale")},
                        "dropped_reasons": dr, "lost (gaps, not frames)": link["lost"],
                        "peer_restarts": link["peer_restarts"], "peer_refused": link["peer_refused"],
                        "classified_on_arrival": classified,
                        "received_minus_classified": rest},
    }
    checks = {
        "master follows the new slave within 1 s of its first step":
            after["master_back_to_g1_after_new_slave_first_step_s"] is not None
            and after["master_back_to_g1_after_new_slave_first_step_s"] < 1.0,
        "the restart is seen (peer_restarts >= 1)": link["peer_restarts"] >= 1,
        "every received sample is counted by its fate (received - classified in 0 .. after_last_step)":
            0 <= rest <= dr["after_last_step"],
        "clean exits": codes == [0, 0] if slave2 else False,
    }
    return {"scenario": f"TCP; SIGKILL the slave after {run_s:g} s, start a new slave at once (same config, "
                        "new folder), 3 s more",
            "after": after, "checks": checks}


# --- 3. forged frame ----------------------------------------------------------------------


class _InjectingRelay:
    """A TCP relay the slave connects through; :meth:`inject` writes one frame into the
    slave -> master stream at the next frame boundary (a frame with a valid CRC on the
    live, identified connection: what a man in the middle or a corrupted sender could do)."""

    def __init__(self, port: int, upstream: tuple[str, int]) -> None:
        self.upstream = upstream
        self.srv = socket.create_server(("127.0.0.1", port))
        self.srv.settimeout(0.2)
        self._frame: bytes | None = None
        self.injected_ns: int | None = None
        self.frames = 0
        self.connections = 0
        self._stop = threading.Event()
        threading.Thread(target=self._accept, daemon=True).start()

    def inject(self, frame: bytes) -> int:
        self._frame = frame
        t_end = time.monotonic() + 5.0
        while self.injected_ns is None and time.monotonic() < t_end:
            time.sleep(0.001)
        if self.injected_ns is None:
            raise RuntimeError("the relay saw no slave frame to put the forged one behind")
        return self.injected_ns

    def close(self) -> None:
        self._stop.set()
        self.srv.close()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                down, _ = self.srv.accept()
            except (socket.timeout, OSError):
                continue
            try:
                up = socket.create_connection(self.upstream, timeout=2.0)
            except OSError:
                down.close()
                continue
            self.connections += 1
            for s in (down, up):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                s.settimeout(None)
            threading.Thread(target=self._pipe, args=(up, down), daemon=True).start()
            threading.Thread(target=self._slave_to_master, args=(down, up), daemon=True).start()

    @staticmethod
    def _pipe(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def _slave_to_master(self, src: socket.socket, dst: socket.socket) -> None:
        buf = bytearray()
        try:
            while data := src.recv(65536):
                buf += data
                out = bytearray()
                while len(buf) >= 2:
                    (n,) = struct.unpack_from("<H", buf)
                    if len(buf) < 2 + n:
                        break
                    out += buf[:2 + n]
                    del buf[:2 + n]
                    self.frames += 1
                    frame = self._frame
                    if frame is not None and self.frames > 100:
                        self._frame = None
                        out += struct.pack("<H", len(frame)) + frame
                        self.injected_ns = _now()
                if out:
                    dst.sendall(out)
        except OSError:
            pass
        self._pipe(src, dst)


BASELINE_S = 3.0
"""The span before the first forged frame, after the pair connected: a loaded machine's own
loop stalls and the relay's latency make some steps safe with or without a forged frame."""


def _forged_window(data, c, n: int, stats: dict, t_forged: int, t_end: float, t_clean: int) -> dict:
    """The master after a forged frame, against the :data:`BASELINE_S` before ``t_clean`` (the
    first forged frame: the baseline has seen none)."""
    w = _rows_in(data, c, t_forged, t_end)
    before = _rows_in(data, c, t_clean - BASELINE_S * 1e9, t_clean)
    m = _max_abs(w, c, "f_mc_n", n)
    frac = (lambda x, col: float(np.mean(x[:, c[col]] > 0)) if x.shape[0] else None)
    return {"rows": int(w.shape[0]), "safe_fraction": frac(w, "safe"), "safe_fraction_before": frac(before, "safe"),
            "fresh_sample_steps_fraction": frac(w, "fresh_samples"),
            "events_after": _events(stats, t_forged, t_end),
            "max_abs_f_mc_n_after": m, "max_abs_f_mc_n_before": _max_abs(before, c, "f_mc_n", n),
            "forged_value_reached_f_mc_n": bool(m is not None and m >= 0.4 * FORGED_N)}


def _forged_tcp(tmp: Path) -> dict:
    out = tmp / "forged-tcp"
    port, relay_port = launch.free_port(), launch.free_port()
    relay = _InjectingRelay(relay_port, ("127.0.0.1", port))
    try:
        m_cfg, _, master, slave = _start_pair(out, "tcp", port=port,
                                              overrides={"slave": {"link": {"connect": f"127.0.0.1:{relay_port}"}}})
        session = tomllib.loads(m_cfg.read_text())["session"]
        try:
            boot, m_boot = _slave_boot(out / "slave"), _slave_boot(out / "master")
            time.sleep(BASELINE_S + 0.5)
            t_forged = relay.inject(_forged_samples(session, boot, m_boot))
            time.sleep(3.2)
            # the same frame from a rogue connection that says HELLO first (the slave's boot, right session)
            rogue = socket.create_connection(("127.0.0.1", port), timeout=2.0)
            hello = protocol.encode(protocol.Frame(protocol.MsgType.HELLO, session, 1, 0, 0, _now(),
                                                   _slave_hello(), boot=boot))
            forged = _forged_samples(session, boot, m_boot)
            t_rogue = _now()
            rogue.sendall(struct.pack("<H", len(hello)) + hello + struct.pack("<H", len(forged)) + forged)
            got, closed = _drain(rogue, 1.0)
            rogue.close()
            time.sleep(2.2)
        finally:
            codes = _stop(master, slave)
    finally:
        relay.close()
    data, c, n = _records(out / "master")
    st = _stats(out / "master")
    t_shutdown = min([e["t_ns"] for e in st["safety"]["events"] if e["kind"] == "shutdown"] or [np.inf])
    return {"link": "tcp", "exit_codes": codes,
            "in_stream": {"how": "written into the live slave->master stream by a relay, at a frame boundary",
                          **_forged_window(data, c, n, st, t_forged, min(t_forged + 3e9, t_shutdown), t_forged)},
            "rogue_connection": {"how": "a new connection to the master's port: HELLO (right session, the slave's "
                                        "boot), then the forged frame",
                                 "bytes_received": got, "closed_by_master": closed,
                                 **_forged_window(data, c, n, st, t_rogue, min(t_rogue + 2e9, t_shutdown),
                                                  t_forged)},
            "master_counters": {"seq_jump": st["link"]["dropped_reasons"].get("seq_jump"),
                                "unknown_boot": st["link"]["dropped_reasons"].get("unknown_boot"),
                                "resyncs": st["link"]["resyncs"],
                                "handshake": {k: v for k, v in st["link"]["link_stats"].items()
                                              if k.startswith("handshake") or k in ("connects", "reconnects")}},
            "watchdog_trips_master": st["safety"]["watchdog_trips"], "loop_stalls_master": st["safety"]["loop_stalls"]}


def _drain(sock: socket.socket, timeout_s: float) -> tuple[int, bool]:
    """Bytes a socket receives within ``timeout_s``, and whether the other end closed it."""
    sock.settimeout(0.05)
    got, t_end = 0, time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        try:
            chunk = sock.recv(65536)
        except socket.timeout:
            continue
        except OSError:
            return got, True
        if not chunk:
            return got, True
        got += len(chunk)
    return got, False


def _forged_zenoh(tmp: Path) -> dict:
    import zenoh

    from hapbridge.bridge.net.links.zenoh_link import build_config, key_prefix

    out = tmp / "forged-zenoh"
    m_cfg, _, master, slave = _start_pair(out, "zenoh")
    cfg = tomllib.loads(m_cfg.read_text())
    try:
        boot, m_boot = _slave_boot(out / "slave"), _slave_boot(out / "master")
        rogue = zenoh.open(build_config(mode="peer", listen=[], connect=cfg["link"]["listen"]))
        try:
            pub = rogue.declare_publisher(f"{key_prefix('demo', cfg['session'])}/s2m")
            time.sleep(BASELINE_S + 0.5)
            t_forged = _now()
            pub.put(_forged_samples(cfg["session"], boot, m_boot))
            time.sleep(3.2)
        finally:
            rogue.close()
    finally:
        codes = _stop(master, slave)
    data, c, n = _records(out / "master")
    st = _stats(out / "master")
    t_shutdown = min([e["t_ns"] for e in st["safety"]["events"] if e["kind"] == "shutdown"] or [np.inf])
    return {"link": "zenoh", "exit_codes": codes,
            "published": {"how": "a rogue zenoh session publishes it on the slave's key (.../s2m)",
                          **_forged_window(data, c, n, st, t_forged, min(t_forged + 3e9, t_shutdown), t_forged)},
            "master_counters": {"seq_jump": st["link"]["dropped_reasons"].get("seq_jump"),
                                "unknown_boot": st["link"]["dropped_reasons"].get("unknown_boot"),
                                "resyncs": st["link"]["resyncs"]},
            "watchdog_trips_master": st["safety"]["watchdog_trips"], "loop_stalls_master": st["safety"]["loop_stalls"]}


def forged_frame(tmp: Path, quick: bool) -> dict:
    runs = [_forged_tcp(tmp)] + ([] if quick else [_forged_zenoh(tmp)])
    windows = [(r["link"], k, r[k]) for r in runs for k in ("in_stream", "rogue_connection", "published") if k in r]
    checks = {
        "master not kept safe (safe fraction after < 10 %, or not above the 3 s before the first forged frame "
        "+ 5 points)":
            all(w["safe_fraction"] is not None
                and (w["safe_fraction"] < 0.1 or w["safe_fraction"] <= w["safe_fraction_before"] + 0.05)
                for _, _, w in windows),
        "the forged value never reaches f_mc_n": not any(w["forged_value_reached_f_mc_n"] for _, _, w in windows),
        "the jump is counted (seq_jump >= 1)": all((r["master_counters"]["seq_jump"] or 0) >= 1 for r in runs),
        "clean exits": all(r["exit_codes"] == [0, 0] for r in runs),
    }
    return {"scenario": "one SAMPLES frame, right session, the slave's boot, seq 2**31 - 1, values 77 N, mid run; "
                        "the master's records over the following 3 s (2 s for the rogue connection) against the "
                        f"{BASELINE_S:g} s before the first forged frame (which starts {BASELINE_S + 0.5:g} s "
                        "after the pair connected)",
            "after": {"summary": [{"link": l, "variant": k, "safe_fraction": w["safe_fraction"],
                                   "safe_fraction_before": w["safe_fraction_before"],
                                   "forged_value_reached_f_mc_n": w["forged_value_reached_f_mc_n"]}
                                  for l, k, w in windows], "runs": runs},
            "checks": checks}


# --- 4. stray TCP connections -------------------------------------------------------------


STRAYS, STRAY_EVERY_S = 1000, 0.002
"""The report's barrage: a connect every 2 ms for 2 s."""


def stray_tcp(tmp: Path, quick: bool) -> dict:
    out = tmp / "stray"
    m_cfg, _, master, slave = _start_pair(out, "tcp")
    host, port = tomllib.loads(m_cfg.read_text())["link"]["listen"].rsplit(":", 1)
    strays = refused = stray_bytes = largest_burst = 0
    try:
        time.sleep(3.0)  # the span before the barrage is the baseline
        held = socket.create_connection((host, int(port)))
        t0 = _now()
        t_start = time.monotonic()
        live: list[tuple[float, socket.socket]] = []  # (opened at, socket), oldest first
        while strays < STRAYS or live:
            # connects on a 2 ms schedule from t_start, whether or not the earlier ones were
            # accepted: when this process wakes late (a loaded machine) it opens the ones due
            due = min(STRAYS, int((time.monotonic() - t_start) / STRAY_EVERY_S) + 1)
            burst = 0
            while strays < due:
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                s.setblocking(False)
                s.connect_ex((host, int(port)))
                live.append((time.monotonic(), s))
                strays += 1
                burst += 1
            largest_burst = max(largest_burst, burst)
            # each socket lives 2 ms (or until this process wakes next), is read without waiting, is closed
            while live and time.monotonic() - live[0][0] >= STRAY_EVERY_S:
                _, s = live.pop(0)
                try:
                    s.getpeername()
                except OSError:
                    refused += 1  # not established when closed (the listen backlog was full)
                try:
                    stray_bytes += len(s.recv(65536))
                except OSError:
                    pass
                s.close()
            time.sleep(0.001)
        t1 = _now()
        held_bytes, held_closed = _drain(held, 0.5)
        held.close()
        time.sleep(0.5)
    finally:
        codes = _stop(master, slave)
    sites = {}
    for role in ("master", "slave"):
        st = _stats(out / role)
        data, c, n = _records(out / role)
        w = _rows_in(data, c, t0, t1 + 0.5e9)
        base = _rows_in(data, c, t0 - (t1 - t0) - 0.5e9, t0)
        ls = st["link"]["link_stats"]
        sites[role] = {"connects": ls.get("connects"), "reconnects": ls.get("reconnects"),
                       "safe_steps_during_and_0.5s_after": int(np.sum(w[:, c["safe"]] == 1)),
                       "steps_in_window": int(w.shape[0]),
                       "safe_steps_in_as_long_before (baseline)": int(np.sum(base[:, c["safe"]] == 1)),
                       "events_in_window": _events(st, t0, t1 + 0.5e9),
                       "events_in_as_long_before": _events(st, t0 - (t1 - t0) - 0.5e9, t0),
                       "watchdog_trips": st["safety"]["watchdog_trips"], "loop_stalls": st["safety"]["loop_stalls"],
                       **({k: v for k, v in ls.items() if k.startswith("handshake")} if role == "master" else {})}
    after = {"stray_connections": strays, "not_established_when_closed": refused,
             "barrage_s": round((t1 - t0) * 1e-9, 2), "mean_interval_ms": round((t1 - t0) * 1e-6 / max(strays, 1), 2),
             "largest_burst (connects opened at one wake-up)": largest_burst, "sites": sites,
             "idle_rogue_socket": {"bytes_received": held_bytes, "closed_by_master": held_closed},
             "bytes_the_strays_had_when_closed": stray_bytes, "exit_codes": codes}
    stalls = sum(s["loop_stalls"] for s in sites.values())
    checks = {
        "no reconnect on either site": all(s["reconnects"] == 0 and s["connects"] == 1 for s in sites.values()),
        "no watchdog trip beyond the loops' own stalls": all(s["watchdog_trips"] <= stalls for s in sites.values()),
        "the idle rogue socket receives nothing": held_bytes == 0,
        "clean exits": codes == [0, 0],
    }
    return {"scenario": "TCP; one idle socket held open, then 1000 connects to the master's port on a 2 ms "
                        "schedule (2 s; no bytes sent; each socket lives 2 ms or until the bench wakes next, is "
                        "read without waiting, then closed)",
            "after": after, "checks": checks}


# --- 5. crash -----------------------------------------------------------------------------


OLD_RECORDS_MB_PER_MIN = 37 * 8 * 1000 * 60 / 1e6
"""What the in-memory records alone added before the fix (37 float64 columns at 1 kHz: 17.8 MB/min)."""


def _slope_per_min(series: list[tuple[float, float | None]]) -> float | None:
    """Least-squares slope (MB per minute) of (s, MB) samples; None with fewer than 2."""
    pts = [(t, mb) for t, mb in series if mb is not None]
    if len(pts) < 2:
        return None
    t, mb = np.array(pts).T
    return round(float(np.polyfit(t, mb, 1)[0]) * 60, 2)


def _crash_run(out: Path, run_s: float, rerun: str) -> dict:
    _, _, master, slave = _start_pair(out, "tcp", rerun=rerun)
    sites = {"master": master, "slave": slave}
    rss = {r: [] for r in sites}
    every_s = min(10.0, run_s / 5)  # at least 5 samples: a slope in each half of the run
    try:
        t_start = time.monotonic()
        time.sleep(2.0)
        while True:
            el = time.monotonic() - t_start
            for r, s in sites.items():
                rss[r].append((round(el, 1), _rss_mb(s.proc.pid)))
            if el >= run_s + 2.0:
                break
            time.sleep(min(every_s, run_s + 2.0 - el))
        t_kill = _now()
        wall_kill = time.time()
        for s in sites.values():
            os.kill(s.proc.pid, signal.SIGKILL)
    finally:
        for s in sites.values():
            s.wait(10)
    per = {}
    for r in sites:
        folder = out / r
        files = {p.name: p.stat().st_size for p in sorted(folder.iterdir()) if p.is_file()}
        try:
            data, c, _ = _records(folder)
            last = float((t_kill - data[-1, c["t_ns"]]) * 1e-9)
            rows = int(data.shape[0])
        except Exception as exc:  # noqa: BLE001
            last, rows = None, f"unreadable: {exc}"
        try:
            lp = _stats(folder)["loop"]
            stats_ok = True
            monitor = {k: lp.get(k) for k in ("steps", "records_written", "records_dropped", "monitor_drain_ms")}
        except (OSError, ValueError) as exc:
            stats_ok, monitor = f"invalid: {exc}", None
        series = rss[r]
        t_mid = series[-1][0] / 2
        per[r] = {"files_left": files, "records_rows": rows, "last_record_before_kill_s": last,
                  "stats_json_valid": stats_ok,
                  "stats_json_age_at_kill_s": round(wall_kill - (folder / "stats.json").stat().st_mtime, 2)
                  if (folder / "stats.json").exists() else None,
                  "last_stats_json_loop (the monitor's backlog)": monitor,
                  "rss_mb (s since connect, MB)": series,
                  "rss_growth_mb": round(series[-1][1] - series[0][1], 1) if series[0][1] and series[-1][1] else None,
                  "rss_mb_per_min_first_half": _slope_per_min([x for x in series if x[0] <= t_mid]),
                  "rss_mb_per_min_second_half": _slope_per_min([x for x in series if x[0] >= t_mid])}
    a = _cli(["audit", str(out / "master"), str(out / "slave"), "--out", str(out / "audit.json")], 300)
    audit = {"rc": a["rc"], "output": _short((a["stdout"] + a["stderr"]).strip(), 400),
             "traceback": "Traceback" in a["stderr"]}
    return {"rerun": rerun, "ran_s": run_s, "rss_every_s": every_s, "sites": per, "audit": audit}


def crash(tmp: Path, quick: bool) -> dict:
    run_s = 10.0 if quick else 60.0
    shipped = _crash_run(tmp / "crash-save", run_s, "save")
    without = _crash_run(tmp / "crash-off", run_s, "off")  # the same without rerun: where a lag comes from
    per = shipped["sites"]
    checks = {
        "records readable up to about 1 s before the kill (rerun save, as shipped)":
            all(isinstance(p["last_record_before_kill_s"], float) and p["last_record_before_kill_s"] < 1.0
                for p in per.values()),
        "records readable up to about 1 s before the kill (rerun off)":
            all(isinstance(p["last_record_before_kill_s"], float) and p["last_record_before_kill_s"] < 1.0
                for p in without["sites"].values()),
        "a complete stats.json left": all(p["stats_json_valid"] is True for r in (shipped, without)
                                          for p in r["sites"].values()),
        "hapbridge audit runs on the remains (exit 0)": shipped["audit"]["rc"] == 0 and without["audit"]["rc"] == 0,
        # a slope per minute out of a 10 s run is start-up (imports, rerun's first chunks), not growth
        f"RSS grows slower than the old in-memory records ({OLD_RECORDS_MB_PER_MIN:.1f} MB/min) in the second half "
        "(runs of 60 s and more)":
            all(p["rss_mb_per_min_second_half"] is not None
                and p["rss_mb_per_min_second_half"] < OLD_RECORDS_MB_PER_MIN for p in per.values())
            if run_s >= 60 else None,
    }
    return {"scenario": f"TCP; both daemons run {run_s:g} s after connecting (RSS sampled every "
                        f"{min(10.0, run_s / 5):g} s), then "
                        "SIGKILL both at once; then `hapbridge audit master slave`; once with rerun save (the "
                        "shipped configs), once with rerun off",
            "after": {"rerun_save": shipped, "rerun_off": without,
                      "reference": f"before the fix the in-memory records grew {OLD_RECORDS_MB_PER_MIN:.1f} MB per "
                                   "minute per site (37 columns x 8 B x 1 kHz; the report's ~1.1 GB per hour); "
                                   "today's bounded parts still page in as they fill: 3 delay rings of 600 000 "
                                   "float64 (1.4 MB/min for 10 min, 14.4 MB in all)"},
            "checks": checks}


# --- 6. disk full, unwritable --out ---------------------------------------------------------


def _full_disk_run(base: Path, out: Path, m_cfg: Path, s_cfg: Path) -> dict:
    """The master on a 256 KiB tmpfs against a normal slave; what it said and left."""
    probe = subprocess.run(["unshare", "-m", "true"], capture_output=True)
    if probe.returncode != 0:
        return {"not_measured": f"no mount namespace: {probe.stderr.decode().strip()}"}
    slave = launch.SiteProcess(s_cfg, out / "slave", launch.control_socket_of(s_cfg))
    saved = base / "saved"
    try:
        m = master_on_a_full_disk(m_cfg, base / "small", saved, timeout_s=180.0)
    finally:
        slave.stop()
        slave_rc = slave.wait(30)
    if m.returncode == 97:
        return {"not_measured": f"cannot mount a tmpfs: {_plain(m.stderr).strip()}"}
    st_path = saved / "master" / "stats.json"
    try:
        json.loads(st_path.read_text())
        stats_ok = True
    except (OSError, ValueError) as exc:
        stats_ok = f"invalid: {exc}"
    try:
        data, c, _ = _records(saved / "master")
        rows, t_last = int(data.shape[0]), data[-1, c["t_ns"]]
    except Exception as exc:  # noqa: BLE001
        rows, t_last = f"unreadable: {exc}", None
    sd, sc, _ = _records(out / "slave")
    fresh_t = sd[sd[:, sc["fresh_samples"]] > 0, sc["t_ns"]]
    lines = [_plain(ln) for ln in m.stderr.splitlines() if ln.strip()]
    return {"rc": m.returncode, "stderr_first_line": _short(lines[0] if lines else ""),
            "error_line": _short(_error_line(m.stderr)), "traceback": "Traceback" in m.stderr,
            "stats_json_bytes": st_path.stat().st_size if st_path.exists() else None,
            "stats_json_valid": stats_ok, "records_rows_readable": rows,
            "master_kept_sending_after_its_last_record_s":
                float((fresh_t.max() - t_last) * 1e-9) if (t_last is not None and fresh_t.size) else None,
            "slave_rc": slave_rc}


def disk_full(tmp: Path, quick: bool) -> dict:
    base = tmp / "disk"
    out = base / "run"
    m_cfg, s_cfg = launch.site_configs(out, link="tcp", watchdog_ms=WATCHDOG_MS)
    after: dict = {"disk_full": _full_disk_run(base, out, m_cfg, s_cfg)}
    f = base / "a_file"
    f.write_text("x")
    for name, target in (("out_under_a_regular_file", f / "sub"), ("out_under_proc", Path("/proc/hapbridge-out"))):
        r = _cli(["run", "--config", str(m_cfg), "--out", str(target), "--duration", "1"])
        after[name] = {"rc": r["rc"], "error_line": _short(_error_line(r["stderr"])),
                       "traceback": "Traceback" in r["stderr"]}
    d = after["disk_full"]
    measured = "not_measured" not in d  # else these checks are None: not measured, neither held nor failed
    checks = {
        "disk full: non-zero exit with a clear message, no traceback":
            d.get("rc") not in (0, 1, None) and "recording stopped" in d.get("error_line", "")
            and not d.get("traceback", True) if measured else None,
        "disk full: stats.json is complete JSON": d.get("stats_json_valid") is True if measured else None,
        "disk full: the loop went on (slave kept hearing the master > 2 s after its last record)":
            (d.get("master_kept_sending_after_its_last_record_s") or 0) > 2.0 if measured else None,
        "unwritable --out: exit 2, no traceback": all(after[k]["rc"] == 2 and not after[k]["traceback"]
                                                      for k in ("out_under_a_regular_file", "out_under_proc")),
    }
    return {"scenario": "the master writes into a 256 KiB tmpfs (own mount namespace) for 6 s against a normal "
                        "slave; then `hapbridge run --out` under a regular file and under /proc",
            "after": after, "checks": checks}


# --- 7. a refused second daemon -----------------------------------------------------------


def _rrd_rows(path: Path, entity: str) -> dict:
    import rerun.chunk

    chunks = rerun.chunk.RrdReader(str(path)).stream().to_chunks()
    return {"rows_of_" + entity: sum(ch.num_rows for ch in chunks if not ch.is_static and ch.entity_path == entity),
            "non_static_rows_all_entities": sum(ch.num_rows for ch in chunks if not ch.is_static)}


def second_daemon(tmp: Path, quick: bool) -> dict:
    out = tmp / "second"
    bare_idle_s = _bare_python_s()
    m_cfg, _, master, slave = _start_pair(out, "tcp")
    try:
        time.sleep(1.0)
        r = _cli(["run", "--config", str(m_cfg), "--out", str(out / "master"), "--duration", "1"], 600.0)
        bare_s = _bare_python_s()
        time.sleep(1.0)
    finally:
        codes = _stop(master, slave)
    st = _stats(out / "master")
    data, _, _ = _records(out / "master")
    after = {"second_daemon": {"rc": r["rc"], "error_line": _short(_error_line(r["stderr"])),
                               "traceback": "Traceback" in r["stderr"],
                               "seconds_until_refused": round(r["seconds"], 2),
                               "seconds_of_a_bare_python_-c_pass": {"before the pair": round(bare_idle_s, 2),
                                                                     "while the pair runs": round(bare_s, 2)}},
             "first_daemon": {"steps": st["loop"]["steps"], "records_arrow_rows": int(data.shape[0]),
                              **_rrd_rows(out / "master" / "run.rrd", "/master/safety/safe")},
             "exit_codes": codes}
    # failed starts into fresh folders: the port in use (by another program; another control socket),
    # a bad duration
    cfg = tomllib.loads(m_cfg.read_text())
    with socket.create_server(("127.0.0.1", 0)) as holder:
        cfg["link"]["listen"] = f"127.0.0.1:{holder.getsockname()[1]}"
        cfg["control_socket"] = str(out / "busy.sock")
        busy = out / "busy.toml"
        busy.write_text(tomli_w.dumps(cfg))
        fresh = out / "fresh-port-in-use"
        rp = _cli(["run", "--config", str(busy), "--out", str(fresh), "--duration", "1"])
    fresh_d = out / "fresh-bad-duration"
    rd = _cli(["run", "--config", str(m_cfg), "--out", str(fresh_d), "--duration", "1e300"])
    for key, res, folder in (("failed_start_port_in_use", rp, fresh), ("failed_start_bad_duration", rd, fresh_d)):
        after[key] = {"rc": res["rc"], "error_line": _short(_error_line(res["stderr"])),
                      "files_left": sorted(p.name for p in folder.iterdir()) if folder.exists() else
                      "folder not created"}
    rows = after["first_daemon"]["rows_of_/master/safety/safe"]
    checks = {
        "second daemon refused with exit 2, no traceback": r["rc"] == 2 and not after["second_daemon"]["traceback"],
        "first daemon's records.arrow holds every step": after["first_daemon"]["records_arrow_rows"]
                                                         >= st["loop"]["steps"] - 1,
        "first daemon's run.rrd holds (nearly) every step": rows >= 0.95 * st["loop"]["steps"],
        "failed starts leave nothing behind": all(after[k]["files_left"] in ("folder not created", [])
                                                  for k in ("failed_start_port_in_use", "failed_start_bad_duration")),
    }
    return {"scenario": "TCP, rerun save; 1 s after the pair connected, a second master with the same config and "
                        "--out; the pair runs 1 s more after the refusal; then failed starts into fresh folders (a "
                        "listening port held by another program, --duration 1e300)",
            "after": after, "checks": checks}


# --- 8. validators ------------------------------------------------------------------------


def validators(tmp: Path, quick: bool) -> dict:
    base = tmp / "valid"
    base.mkdir()
    cases: list[tuple[str, list[str]]] = []

    def config(name: str, data: dict | bytes) -> Path:
        p = base / f"{name}.toml"
        if isinstance(data, bytes):
            p.write_bytes(data)
        else:
            data.setdefault("control_socket", str(base / f"{name}.sock"))
            data["link"] = {"kind": "tcp", "listen": "127.0.0.1:0"}
            data.pop("delay", None)
            p.write_text(tomli_w.dumps(data))
        return p

    d = load_template("master")
    d["loop"]["rate_hz"] = 0.01
    cases.append(("rate_hz = 0.01", ["run", "--config", str(config("rate", d)), "--duration", "1"]))
    cases.append(("--duration 1e300",
                  ["run", "--config", str(config("dur", load_template("master"))), "--duration", "1e300"]))
    latin1 = 'title = "Gro\u00dfmutter \u00e9"\n'.encode("latin-1")
    cases.append(("non-UTF-8 config (run)", ["run", "--config", str(config("latin1", latin1)), "--duration", "1"]))
    cases.append(("non-UTF-8 scenario (sim)", ["sim", str(config("latin1_scenario", latin1))]))
    d = load_template("master")
    d["k" * 6_000_000] = 1
    cases.append(("6 MB unknown key", ["run", "--config", str(config("huge", d)), "--duration", "1"]))
    d = load_template("master")
    d["controller"]["alpha_f"] = [[0.5, -0.5], [0.5, 0.5]]
    cases.append(("negative alpha_f weight (run)", ["run", "--config", str(config("neg", d)), "--duration", "1"]))
    d = load_template("master")
    d["out_dir"] = 123
    cases.append(("out_dir = 123 with --out", ["run", "--config", str(config("outdir", d)), "--duration", "1"]))
    d = load_template("slave")  # the thesis' 2 masters / 3 slaves weights: fail the per-port test
    d["controller"].update(alpha_f=[[0.3, 0.3, 0.4], [0.4, 0.5, 0.5]], alpha_v=[[0.3, 0.3], [0.4, 0.4], [0.5, 0.5]])
    d["devices"].append(dict(d["devices"][1], name="slave-2", port=2))
    cases.append(("per-port weight message", ["run", "--config", str(config("weights", d)), "--duration", "1"]))
    results, lines = {}, {}
    for k, (name, args) in enumerate(cases):
        out = base / f"out{k}"
        args = args + ["--out", str(out)]
        r = _cli(args, timeout_s=60.0)
        lines[name] = line = _error_line(r["stderr"])
        results[name] = {"rc": r["rc"], "error_line_chars": len(line), "stderr_chars": len(r["stderr"]),
                         "traceback": "Traceback" in r["stderr"], "seconds": round(r["seconds"], 2),
                         "error_line": _short(line), "out_created": out.exists()}
    wm_repeated = lines["per-port weight message"].count("fail the per-port passivity condition") > 1
    results["per-port weight message"]["first_clause_repeated"] = wm_repeated
    results["SIGTERM at the slowest allowed rate"] = slow = _slow_sigterm(base)
    refused = [n for n in results if n != "SIGTERM at the slowest allowed rate"]
    checks = {
        "every bad input exits 2": all(results[n]["rc"] == 2 for n in refused),
        "no traceback": not any(results[n]["traceback"] for n in refused),
        "every error line < 2000 characters": all(results[n]["error_line_chars"] < 2000 for n in refused),
        "nothing created for a refused config": not any(results[n]["out_created"] for n in refused),
        "the weight message says its first clause once": not wm_repeated,
        "SIGTERM honoured within 1 s at 100 Hz": slow["seconds_to_exit"] is not None and slow["seconds_to_exit"] < 1.0,
    }
    return {"scenario": "each input of the report's item 8 through `hapbridge run` (or `sim`) in a fresh process, "
                        "with --out; the shipped sim_master.toml otherwise (TCP listen on port 0); SIGTERM at "
                        "loop.rate_hz = 100",
            "after": results, "checks": checks}


def _slow_sigterm(base: Path) -> dict:
    """As the suite's test: a master at 100 Hz, no peer; SIGTERM once it runs; seconds until it exits."""
    d = load_template("master")
    d["loop"].update(rate_hz=100.0, spin_us=200.0, wait_peer_s=0.0)
    d["link"] = {"kind": "tcp", "listen": "127.0.0.1:0"}
    d["monitor"] = {"rerun": "off"}
    d.pop("delay", None)
    d["control_socket"] = str(base / "slow.sock")
    cfg = base / "slow.toml"
    cfg.write_text(tomli_w.dumps(d))
    out = base / "slow-out"
    code, took, _ = seconds_to_honour_sigterm(cfg, out, start_timeout_s=60.0, exit_timeout_s=15.0)
    st = _stats(out) if (out / "stats.json").exists() else {}
    return {"rc": code, "seconds_to_exit": took, "stop_reason": st.get("stop_reason"),
            "rate_hz": st.get("loop", {}).get("rate_hz")}


# --- all ------------------------------------------------------------------------------------


def _after_stall(a: dict) -> str:
    items, runs = a["summary"], a["runs"]
    each = ", ".join(f"{i['link']} {i['stalled']} {i['stop_ms']} ms (actual {i['stop_ms_measured']:.0f}): "
                     f"{i['max_cmd_step_n']:.2f} N, {i['slew_limited_steps_stalled_site']}" for i in items)
    whole = max(w["max_cmd_step_n"] for r in runs for w in r["whole_run"].values())
    stale = sum(w["stale_sample_used_steps"] for r in runs for w in r["whole_run"].values())
    seen = sum(i["events_stalled_site"].get("loop_stall", 0) >= 1 for i in items)
    return (f"largest command step at the stalled site, steps the slew limit cut: {each}; {whole:.2f} N anywhere "
            f"in the runs of both sites (slew limit {SLEW_N:g} N); {stale} steps used a sample older than the "
            f"watchdog; {seen}/{len(items)} stalls seen as a loop_stall (safe state, then recovery) on the stalled "
            "site")


def _after_restart(a: dict) -> str:
    link = a["master_link"]
    back = a["master_back_to_g1_after_new_slave_first_step_s"]
    return (f"old slave killed after {a['old_slave_ran_s']:g} s: the master at g = 1 "
            + (f"{back * 1e3:.0f} ms" if back is not None else "NEVER (within 3 s)")
            + f" after the new slave's first step (the new slave's own start-up: "
            f"{a['new_slave_start_up_s (launch to its first step)']:.1f} s); peer_restarts {link['peer_restarts']}; "
            f"received - classified on arrival = {link['received_minus_classified']} (after_last_step "
            f"{link['dropped_reasons']['after_last_step']}), seq_jump {link['dropped_reasons']['seq_jump']}")


def _after_forged(a: dict) -> str:
    parts = [f"{w['link']} {w['variant'].replace('_', ' ')}: safe {w['safe_fraction']:.0%} after "
             f"(baseline {w['safe_fraction_before']:.0%})" for w in a["summary"]]
    reached = [w for w in a["summary"] if w["forged_value_reached_f_mc_n"]]
    jumps = "/".join(str(r["master_counters"]["seq_jump"]) for r in a["runs"])
    return ("; ".join(parts) + f"; the 77 N value in f_mc_n: {'YES' if reached else 'never'}; seq_jump counted "
            f"{jumps}")


def _after_stray(a: dict) -> str:
    m, s = a["sites"]["master"], a["sites"]["slave"]
    base = "safe_steps_in_as_long_before (baseline)"
    return (f"{a['stray_connections']} connects in {a['barrage_s']:g} s ({a['not_established_when_closed']} not "
            f"established when closed): reconnects {m['reconnects']}/{s['reconnects']} (master/slave), watchdog "
            f"trips in the window {m['events_in_window'].get('watchdog_trip', 0)}/"
            f"{s['events_in_window'].get('watchdog_trip', 0)}, safe steps {m['safe_steps_during_and_0.5s_after']}/"
            f"{s['safe_steps_during_and_0.5s_after']} (as long before: {m[base]}/{s[base]}; loop stalls in the "
            f"window {m['events_in_window'].get('loop_stall', 0)}/{s['events_in_window'].get('loop_stall', 0)}); "
            f"idle rogue socket {a['idle_rogue_socket']['bytes_received']} B")


def _after_crash(a: dict) -> str:
    def lag(r):
        return " / ".join(f"{p['last_record_before_kill_s']:.2f} s" if isinstance(p["last_record_before_kill_s"], float)
                          else "unreadable" for p in r["sites"].values())

    def rss(r):
        return " / ".join(f"{p['rss_mb_per_min_second_half']}" for p in r["sites"].values())

    save, off = a["rerun_save"], a["rerun_off"]
    valid = all(p["stats_json_valid"] is True for r in (save, off) for p in r["sites"].values())
    return (f"last readable record before the kill (master / slave): {lag(save)} with rerun save (shipped), "
            f"{lag(off)} with rerun off; stats.json valid: {'yes' if valid else 'NO'}; audit exit "
            f"{save['audit']['rc']} / {off['audit']['rc']}; RSS growth in the second half {rss(save)} MB/min "
            f"(rerun save; off: {rss(off)})")


def _after_disk_full(a: dict) -> str:
    d = a["disk_full"]
    files = f"--out under a regular file / under /proc: exit {a['out_under_a_regular_file']['rc']} / " \
            f"{a['out_under_proc']['rc']}, traceback: " \
            f"{'yes' if a['out_under_a_regular_file']['traceback'] or a['out_under_proc']['traceback'] else 'no'}"
    if "not_measured" in d:
        return f"disk full NOT MEASURED ({d['not_measured']}); {files}"
    kept = d["master_kept_sending_after_its_last_record_s"]
    msg = re.sub(r"/tmp/hb-faults-[^\s:)]*", "…", d["error_line"])
    msg = msg[max(msg.find("recording stopped"), 0):][:150]
    return (f"exit {d['rc']}, traceback: {'yes' if d['traceback'] else 'no'}, \"{msg}…\"; "
            f"stats.json valid: {'yes' if d['stats_json_valid'] is True else 'NO'}; {d['records_rows_readable']} "
            "records readable; the master kept sending "
            + (f"{kept:.1f} s" if kept is not None else "? s") + f" after its last record; {files}")


def _after_second_daemon(a: dict) -> str:
    sd, fd = a["second_daemon"], a["first_daemon"]
    bare = sd["seconds_of_a_bare_python_-c_pass"]["while the pair runs"]
    return (f"second daemon: exit {sd['rc']} after {sd['seconds_until_refused']:g} s (a bare `python -c pass` "
            f"took {bare:g} s meanwhile), traceback: {'yes' if sd['traceback'] else 'no'}; the first daemon's "
            f"run.rrd {fd['rows_of_/master/safety/safe']} of {fd['steps']} steps, records.arrow "
            f"{fd['records_arrow_rows']}; failed starts (port in use / bad duration) leave: "
            f"{a['failed_start_port_in_use']['files_left']} / {a['failed_start_bad_duration']['files_left']}")


def _after_validators(a: dict) -> str:
    slow = a["SIGTERM at the slowest allowed rate"]
    bad = {n: r for n, r in a.items() if n != "SIGTERM at the slowest allowed rate"}
    longest = max(bad, key=lambda n: bad[n]["error_line_chars"])
    took = slow["seconds_to_exit"]
    repeated = bad["per-port weight message"].get("first_clause_repeated")
    return (f"{sum(r['rc'] == 2 for r in bad.values())}/{len(bad)} bad inputs exit 2, "
            f"{sum(r['traceback'] for r in bad.values())} tracebacks, longest error line "
            f"{bad[longest]['error_line_chars']} characters ({longest}, {bad[longest]['seconds']:g} s); weight "
            f"message repeats its first clause: {'yes' if repeated else 'no'}; "
            f"SIGTERM at 100 Hz: exit {slow['rc']} " + (f"in {took:.2f} s" if took is not None else "NOT within 15 s"))


AFTER_FIGURES = {"stall": _after_stall, "restart": _after_restart, "forged_frame": _after_forged,
                 "stray_tcp": _after_stray, "crash": _after_crash, "disk_full": _after_disk_full,
                 "second_daemon": _after_second_daemon, "validators": _after_validators}
"""Per defect: the measured figures of its ``after`` in one line for the table."""


def _load_averages(uptime: str) -> str:
    return uptime.split("load average:")[-1].strip()


def table_rows(results: dict) -> list[dict]:
    """Defect, before (the report's words), after (measured), checks, load: one row per scenario run."""
    rows = []
    for name, res in results.items():
        assert all(x in BEFORE[name] for x in BEFORE_FIGURES[name]), name
        if "error" in res:
            after = f"ERROR {res['error']}"
        else:
            try:
                after = AFTER_FIGURES[name](res["after"])
            except (KeyError, TypeError, ValueError) as exc:
                after = f"(not summarised: {type(exc).__name__}: {exc}; see the JSON)"
        checks = res.get("checks", {})
        rows.append({"defect": name, "before": " … ".join(BEFORE_FIGURES[name]), "after": after,
                     "checks_not_holding": [k for k, v in checks.items() if v is False],
                     "not_measured": [k for k, v in checks.items() if v is None],
                     "load": f"{_load_averages(res['load']['start'])} -> {_load_averages(res['load']['end'])}",
                     "wall_s": res["wall_s"]})
    return rows


def print_table(rows: list[dict]) -> None:
    print("   before (the fault report, quoted) / after (measured here); load averages (1, 5, 15 min) at the start -> end "
          "of each scenario, 2 cores shared", flush=True)
    for r in rows:
        print(f"   {r['defect']}", flush=True)
        print(f"      before: {r['before']}", flush=True)
        print(f"      after:  {r['after']}", flush=True)
        if r["checks_not_holding"]:
            print(f"      checks NOT holding: {'; '.join(r['checks_not_holding'])}", flush=True)
        if r["not_measured"]:
            print(f"      not measured: {'; '.join(r['not_measured'])}", flush=True)
        print(f"      load:   {r['load']} ({r['wall_s']:g} s)", flush=True)


SCENARIOS = {"stall": stall, "restart": restart, "forged_frame": forged_frame, "stray_tcp": stray_tcp,
             "crash": crash, "disk_full": disk_full, "second_daemon": second_daemon, "validators": validators}


def run(quick: bool) -> dict:
    load0 = _uptime()
    results = {}
    with tempfile.TemporaryDirectory(prefix="hb-faults-", dir="/tmp") as tmp:
        for name, fn in SCENARIOS.items():
            folder = Path(tmp) / name
            folder.mkdir()
            results[name] = _scenario(name, fn, folder, quick)
    failing = {n: [k for k, v in r.get("checks", {}).items() if v is False] or (["error"] if "error" in r else [])
               for n, r in results.items()}
    failing = {n: v for n, v in failing.items() if v}
    rows = table_rows(results)
    print_table(rows)
    print(f"   checks that do not hold: {failing or 'none'}", flush=True)
    return {"load": {"start": load0, "end": _uptime()},
            "skipped_in_quick": "zenoh runs (stall, forged frame), the 90/400 ms slave and the master stalls; the "
                                "restart kills after 3 s, the crash run lasts 10 s" if quick else None,
            "table": rows, "defects": results, "checks_not_holding": failing}


if __name__ == "__main__":  # one scenario: python -m bench.bench_faults crash [--quick]
    names = [a for a in sys.argv[1:] if a != "--quick"] or list(SCENARIOS)
    with tempfile.TemporaryDirectory(prefix="hb-faults-", dir="/tmp") as _tmp:
        for _name in names:
            (Path(_tmp) / _name).mkdir()
            _res = _scenario(_name, SCENARIOS[_name], Path(_tmp) / _name, "--quick" in sys.argv)
            print(json.dumps(_res, indent=2))
            print_table(table_rows({_name: _res}))
