"""Two sites stepped in lock-step on one fake clock, joined by an in-process wire.

This is how ``hapbridge sim`` runs a scenario (:mod:`hapbridge.offline`) and how
the tests run a pair of sites: the very :class:`~hapbridge.bridge.runtime.site.Site`
objects a daemon steps (devices, channel half, safety supervisor, receiver with
its emulated delay profile, recorder), with the link replaced by a
:class:`Wire` per direction. A wire takes every frame a site puts in its
outbox -- the encoded bytes, as a link would send them -- and hands it to the
other site's :meth:`~hapbridge.bridge.runtime.receiver.Receiver.on_frame`
``delay_ns`` later (the network delay; 0 by default: the emulated delay is the
receiving site's own profile, ``[delay.forward]`` / ``[delay.backward]``).
No threads, no sockets, no sleeping: each :meth:`Lockstep.step` is one loop
period at the clock's present, after which the clock moves on by one period.

Order within a period (time ``t``): every frame due by ``t`` is delivered; the
master site steps, then the slave site (each reads its devices, releases the
newest remote sample due, computes, commands, records); what each sent is put
on its wire, to arrive at ``t + delay_ns`` at the earliest, so a sample is seen
by the other site one period later at the soonest. With ``prime = True`` the
sites' HELLOs are exchanged before the first period until the two are paired
(as two daemons that found each other before their loops started), so samples
flow from the first step.
"""

from __future__ import annotations

import gc
import time
from time import perf_counter_ns
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

from hapbridge.bridge.config import make_delay_profile, parse_site_config
from hapbridge.bridge.runtime.sender import Outbox
from hapbridge.bridge.runtime.site import Site
from hapbridge.drivers import registry
from hapbridge.sim_devices.clock import FakeClock


class Wire:
    """One direction: frames from ``src.outbox`` reach ``dst.receiver.on_frame`` ``delay_ns`` later.

    Parameters
    ----------
    src, dst : Site
    clock : FakeClock
    delay_ns : int
        The network delay of every frame.
    """

    def __init__(self, src: Site, dst: Site, clock: FakeClock, delay_ns: int = 0) -> None:
        self.src, self.dst, self.clock, self.delay_ns = src, dst, clock, int(delay_ns)
        self.in_flight: deque = deque()

    def enqueue(self) -> None:
        """Take what the source sent this period (to arrive ``delay_ns`` after now)."""
        at = self.clock() + self.delay_ns
        q = self.src.outbox.q
        while q:
            item = q.popleft()
            self.transmit(at, item() if callable(item) else item)

    def transmit(self, at_ns: int, data: bytes) -> None:
        """Put one frame on the wire, to arrive at ``at_ns`` (a subclass may lose, copy or hold it)."""
        self.in_flight.append((at_ns, data))

    def deliver(self) -> None:
        """Hand over the frames that are due."""
        now = self.clock()
        q, on_frame = self.in_flight, self.dst.receiver.on_frame
        while q and q[0][0] <= now:
            t, d = q.popleft()
            on_frame(d, t)


class Lockstep:
    """A master site and a slave site on one fake clock (see the module docstring).

    Parameters
    ----------
    master, slave : Site
        Built on devices that run on ``clock``.
    clock : FakeClock
    m2s, s2m : Wire, optional
        The two directions (default: :class:`Wire` with ``net_delay_ns``).
    net_delay_ns : int
    prime : bool
        Exchange the HELLOs before the first period.
    """

    def __init__(self, master: Site, slave: Site, clock: FakeClock, *, m2s: Wire | None = None,
                 s2m: Wire | None = None, net_delay_ns: int = 0, prime: bool = True) -> None:
        self.master, self.slave, self.clock = master, slave, clock
        self.m2s = m2s if m2s is not None else Wire(master, slave, clock, net_delay_ns)
        self.s2m = s2m if s2m is not None else Wire(slave, master, clock, net_delay_ns)
        self.period_ns = master.period_ns
        if slave.period_ns != self.period_ns:
            raise ValueError(f"the two sites run at different rates ({master.cfg.loop.rate_hz} and "
                             f"{slave.cfg.loop.rate_hz} Hz)")
        self.k = 0
        self.site_ns = [0, 0]
        """The wall time (ns) the master's and the slave's steps took, summed."""
        for site in (master, slave):  # what the daemon does before its loop starts
            site.hello(clock())
        if prime:
            self._prime()

    def _prime(self) -> None:
        """Exchange HELLOs at the clock's present until both sites are paired (a HELLO names
        the incarnation its sender has adopted; the pairing is mutual after two round trips)."""
        now = self.clock()
        sites = (self.master, self.slave)
        for _ in range(4):
            if all(site.receiver.paired for site in sites):
                return
            for wire in (self.m2s, self.s2m):
                wire.enqueue()
                q, on_frame = wire.in_flight, wire.dst.receiver.on_frame
                while q:
                    on_frame(q.popleft()[1], now)
            for site in sites:
                site.receiver.release(now)  # the inbox holds HELLOs only: it is read, nothing is released
        raise RuntimeError("the two sites did not pair: "
                           + "; ".join(f"{s.role} refused {dict((k, v) for k, v in s.receiver.refused.items() if v)}"
                                       for s in sites))

    def step(self) -> None:
        """One period at the clock's present; then the clock moves on by one period."""
        self.m2s.deliver()
        self.s2m.deliver()
        now = self.clock()
        t0 = perf_counter_ns()
        self.master.step(now, 0)
        t1 = perf_counter_ns()
        self.slave.step(now, 0)
        ns = self.site_ns
        ns[0] += t1 - t0
        ns[1] += perf_counter_ns() - t1
        self.m2s.enqueue()
        self.s2m.enqueue()
        self.k += 1
        self.clock.advance_ns(self.period_ns)

    @classmethod
    def from_configs(cls, master: Mapping[str, Any], slave: Mapping[str, Any], *, net_delay_ns: int = 0,
                     start_ns: int = 1_000_000_000) -> Lockstep:
        """The two sites of two site configs (TOML tables, parsed as a daemon parses them) on one
        fake clock, their devices from the registry on it, opened and activated, each receiver
        with its config's emulated delay profile."""
        clock = FakeClock(start_ns)
        sites = []
        for data in (master, slave):
            cfg = parse_site_config(data, overrides={"out_dir": "/nonexistent/hapbridge-lockstep"})
            devices = [registry.create(d.type, d.options, clock=clock) for d in cfg.devices]
            for dev in devices:
                dev.open()
                dev.activate()
            profile = make_delay_profile(cfg.delay, key="delay") if cfg.delay else None
            sites.append(Site(cfg, devices, Outbox(), delay_profile=profile, clock=clock))
        return cls(sites[0], sites[1], clock, net_delay_ns=net_delay_ns)

    def run(self, steps: int, *, stop: Callable[[int], bool] | None = None,
            progress: Callable[[int], None] | None = None) -> dict:
        """Step ``steps`` times (or until ``stop(k)``, called after step ``k``, says so).

        Returns
        -------
        dict
            ``{"master": chunks, "slave": chunks, "wall_time_s": s, "steps": n}``: every record
            chunk of each site (rows x columns, in order), the wall time of the steps alone and
            how many ran. The cyclic garbage collector is paused meanwhile: nothing here forms
            reference cycles, and a collection in the middle of a run is pure jitter.
        """
        out: dict = {"master": [], "slave": []}
        sites = (("master", self.master), ("slave", self.slave))
        every = self.master.recorder.chunk_steps
        was = gc.isenabled()
        gc.disable()
        try:
            t0 = time.perf_counter()
            step = self.step
            k = 0
            while k < steps:
                step()
                k += 1
                if not k % every:
                    for role, site in sites:
                        out[role] += site.recorder.take()
                    if progress is not None:
                        progress(k)
                if stop is not None and stop(k - 1):
                    break
            out["wall_time_s"] = time.perf_counter() - t0
        finally:
            if was:
                gc.enable()
        for role, site in sites:
            site.recorder.flush_partial()
            out[role] += site.recorder.take()
        out["steps"] = k
        return out
