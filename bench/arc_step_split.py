"""The ARC slave site's step cost, split by stage, in-process (no threads, no sockets).

Run as a script (``python bench/arc_step_split.py STEPS ROUNDS``) by
:mod:`bench.bench_arc_loop`, once per tree (this one and a baseline commit put on
``PYTHONPATH``), so the numbers of both come from the same code here. It prints
one JSON object.

What it does: the master and slave sites of ``configs/arc_master.toml`` /
``configs/arc_slave.toml`` (rerun off) on one fake clock, stepped in lock-step,
every frame moved to the other site's ``on_frame`` one period later (the
daemon's link thread does that; here it is timed on its own, not in the step).
Like the daemon's loop thread, it asks for SCHED_FIFO priority 50 and paces the
pair of steps to absolute 1 ms deadlines with the daemon's wait (sleep, then
spin 200 us), so the steps meet the caches and the scheduler as in a run, and a
machine busy with other processes delays them less. After a warm-up it
alternates blocks of plain steps (the step's real cost, no timers) and blocks
of instrumented steps, in which the bench -- not the loop code -- wraps the
objects' methods with ``perf_counter_ns``:

- ``physics``: the team simulator's step (``MobileSim.step``); its own
  ``timing_ns`` gives the sub-split model / solve / integrate / outputs;
- ``plant_read``: ``MobileTeamPlant.read`` (the environment force sensor and the
  finiteness checks);
- the slave laws (``SlaveTeamARC``): ``sense`` (kinematics, object state from the
  grasps, the inertia estimate every ``m_hat_period_s``), ``estimate``,
  ``object_wrench`` (reference, object ARC, distribution), ``bases``, ``torques``;
- ``link_receive``: ``Receiver.release``; ``link_send``: the frame encoder and
  ``Outbox.put``;
- ``record``: ``ArcSlaveHalf.record`` and ``Recorder.write``;
- ``site_rest``: the rest of ``Site.step`` (supervisor, reference input, checks,
  the site row), i.e. the instrumented step minus the stages above.

The wrappers cost ~0.2 us each; ``instrumented_total`` against ``plain_total``
shows it.
"""

from __future__ import annotations

import gc
import json
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

import hapbridge
from hapbridge.bridge.config import parse_site_config
from hapbridge.bridge.runtime.sender import Outbox
from hapbridge.bridge.runtime.site import Site
from hapbridge.drivers import registry
from hapbridge.realtime import setup_thread, wait_until_ns
from hapbridge.sim_devices.clock import FakeClock

ns = time.perf_counter_ns
ROOT = Path(hapbridge.__file__).parent
STAGES = ("physics", "plant_read", "sense", "estimate", "object_wrench", "bases", "torques", "link_receive",
          "link_send", "record")
PHYSICS_PARTS = ("model", "solve", "integrate", "outputs")


def make_site(role: str, clock: FakeClock) -> Site:
    data = tomllib.loads((ROOT / "configs" / f"arc_{role}.toml").read_text())
    data["monitor"] = {"rerun": "off"}
    cfg = parse_site_config(data, source=Path(f"arc_{role}.toml"), overrides={"out_dir": "/tmp/hb-bench-unused"})
    devices = [registry.create(d.type, d.options, clock=clock) for d in cfg.devices]
    for dev in devices:
        dev.open()
        dev.activate()
    return Site(cfg, devices, Outbox(), clock=clock)


class _Encoder:
    """Stands in for the site's SampleEncoder (slotted: its method cannot be wrapped in place)."""

    def __init__(self, enc, acc) -> None:
        self.enc, self.acc = enc, acc

    def encode(self, seq, send_ns, values):
        t = ns()
        out = self.enc.encode(seq, send_ns, values)
        self.acc["link_send"] += ns() - t
        return out


def _wrap(obj, name: str, key: str, acc: dict) -> None:
    fn = getattr(obj, name)

    def timed(*a, **kw):
        t = ns()
        r = fn(*a, **kw)
        acc[key] += ns() - t
        return r

    setattr(obj, name, timed)


class Pair:
    def __init__(self) -> None:
        self.clock = FakeClock(1_000_000_000)
        self.master = make_site("master", self.clock)
        self.slave = make_site("slave", self.clock)
        self.in_flight = {"master": [], "slave": []}
        self.on_frame_ns = 0
        for s in (self.master, self.slave):
            s.hello(self.clock())

    def _move(self, src: Site, dst: Site, key: str) -> None:
        q = src.outbox.q
        now = self.clock()
        rx = dst.receiver
        for item in self.in_flight[key]:
            t = ns()
            rx.on_frame(item, now)
            self.on_frame_ns += ns() - t
        self.in_flight[key] = [it() if callable(it) else it for it in q]
        q.clear()

    deadline_ns = 0
    """Wall-clock deadline of the next pair of steps (0: unpaced)."""

    def step(self, out: np.ndarray | None = None, k: int = 0) -> None:
        if self.deadline_ns:
            self.deadline_ns = max(self.deadline_ns + 1_000_000, ns() - 1_000_000)   # never a burst
            wait_until_ns(self.deadline_ns, 200_000, yield_gil=False)
        self._move(self.master, self.slave, "slave")
        self._move(self.slave, self.master, "master")
        now = self.clock()
        t0 = ns()
        self.master.step(now, 0)
        t1 = ns()
        self.slave.step(now, 0)
        t2 = ns()
        if out is not None:
            out[k, 0] = t2 - t1
            out[k, 1] = t1 - t0
        self.clock.advance_ns(self.master.period_ns)
        for s in (self.master, self.slave):
            if len(s.recorder.full) > 4:
                s.recorder.take()


def instrument(site: Site, acc: dict) -> list:
    """Wrap the slave site's stages; returns what :func:`restore` needs."""
    half, laws, plant = site.half, site.half.laws, site.plant
    targets = [(plant.sim, "step", "physics"), (plant, "read", "plant_read"), (laws, "sense", "sense"),
               (laws, "estimate", "estimate"), (laws, "object_wrench", "object_wrench"), (laws, "bases", "bases"),
               (laws, "torques", "torques"), (site.receiver, "release", "link_receive"),
               (site.outbox, "put", "link_send"), (half, "record", "record"), (site.recorder, "write", "record")]
    for obj, name, key in targets:
        _wrap(obj, name, key, acc)
    enc = site._samples
    site._samples = _Encoder(enc, acc)
    return [(obj, name) for obj, name, _ in targets] + [("encoder", enc)]


def restore(site: Site, undo: list) -> None:
    for obj, name in undo:
        if obj == "encoder":
            site._samples = name
        else:
            delattr(obj, name)    # the instance attribute goes; the class method is found again


def main(steps: int, rounds: int) -> dict:
    realtime = [r.detail for r in setup_thread(50)]
    pair = Pair()
    for _ in range(1500):                       # the team settles, the link is up
        pair.step()
    gc.collect()
    gc.freeze()
    pair.deadline_ns = ns()
    block = max(1, steps // rounds)
    plain = np.zeros((block * rounds, 2))
    inst = np.zeros((block * rounds, 2))
    stage = {k: np.zeros(block * rounds) for k in STAGES}
    parts = {k: np.zeros(block * rounds) for k in PHYSICS_PARTS}
    on_frame = np.zeros(block * rounds)
    slave = pair.slave
    sim_timing = slave.plant.sim.timing_ns
    for r in range(rounds):
        for k in range(block):
            pair.step(plain, r * block + k)
        acc = dict.fromkeys(STAGES, 0)
        undo = instrument(slave, acc)
        for k in range(block):
            i = r * block + k
            for key in acc:
                acc[key] = 0
            before = dict(sim_timing)
            pair.on_frame_ns = 0
            pair.step(inst, i)
            for key in STAGES:
                stage[key][i] = acc[key]
            for key in PHYSICS_PARTS:
                parts[key][i] = sim_timing[key] - before[key]
            on_frame[i] = pair.on_frame_ns
        restore(slave, undo)

    def q(a) -> dict:
        a = np.asarray(a) * 1e-3
        return {"p50": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
                "mean": float(a.mean())}

    rest = inst[:, 0] - sum(stage.values())
    return {
        "steps": int(block * rounds), "rounds": rounds, "realtime": realtime, "paced_to_ms": True,
        "slave_step_plain_us": q(plain[:, 0]), "slave_step_instrumented_us": q(inst[:, 0]),
        "master_step_plain_us": q(plain[:, 1]),
        "stages_us": {**{k: q(v) for k, v in stage.items()}, "site_rest": q(rest)},
        "laws_total_us": q(sum(stage[k] for k in ("sense", "estimate", "object_wrench", "bases", "torques"))),
        "physics_parts_us": {k: q(v) for k, v in parts.items()},
        "link_receive_thread_on_frame_us": q(on_frame),
    }


if __name__ == "__main__":
    print(json.dumps(main(int(sys.argv[1]), int(sys.argv[2]))))
