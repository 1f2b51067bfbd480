"""The site log on a fake clock: every change of state becomes one line (rate-limited), and
a site without a peer says why, once and then at a slow rate."""

from __future__ import annotations

import logging

from hapbridge.bridge.runtime.site_log import GRACE_S, SiteLog

from .harness import Bus, load_template
from .test_pairing import BusLink


class Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def text(self) -> list[str]:
        return [r.getMessage() for r in self.records]

    def having(self, part: str) -> list[str]:
        return [t for t in self.text() if part in t]


def _logged(site, name: str):
    logger = logging.getLogger(f"test.site_log.{name}")
    logger.propagate = False
    logger.setLevel(logging.INFO)
    lines = Lines()
    logger.addHandler(lines)
    return SiteLog(site, BusLink(), clock=lambda: 0, logger=logger), lines


def _run(bus: Bus, logs, steps: int, every: int = 100) -> None:
    for _ in range(steps // every):
        bus.step(every)
        for lg in logs:
            lg.tick(bus.clock())


def test_a_pair_that_connects_loses_its_peer_and_recovers_says_each_change():
    bus = Bus()
    m = bus.add("master", load_template("master"))
    s = bus.add("slave", load_template("slave"))
    mlog, mlines = _logged(m, "m")
    slog, slines = _logged(s, "s")
    m.sup.event(bus.clock(), "start", "master site, tdpc channel, 2 port(s), link zenoh")
    _run(bus, (mlog, slog), 1000)
    assert len(mlines.having(f"paired with the slave site at the bus (boot {s.boot:08x})")) == 1
    assert len(slines.having(f"paired with the master site at the bus (boot {m.boot:08x})")) == 1
    assert mlines.having(f"started: master site, tdpc channel, 2 port(s), link zenoh; boot {m.boot:08x}")
    # the slave goes quiet for 0.3 s: the master's watchdog trips, then it recovers
    bus.muted.add("slave")
    _run(bus, (mlog, slog), 300)
    bus.muted.discard("slave")
    _run(bus, (mlog, slog), 700)
    trip = mlines.having("the slave site went quiet: the newest remote sample is")
    assert len(trip) == 1 and "(watchdog_ms = 100): safe state (zero remote force" in trip[0]
    assert len(mlines.having("fresh samples from the slave site again: leaving the safe state")) == 1
    assert [r.levelno for r in mlines.records if "went quiet" in r.getMessage()] == [logging.WARNING]
    assert not slines.having("went quiet")  # the master kept sending: nothing happened on the slave's side
    # it says goodbye: the safe state, and why there is no peer (once, after the grace time)
    s.hello(bus.clock(), bye=True)
    bus.step(1)
    bus.muted.add("slave")
    _run(bus, (mlog, slog), 3000)
    assert len(mlines.having("the slave site said goodbye: safe state")) == 1
    why = mlines.having("no peer: the slave site (boot")
    assert len(why) == 1 and "said goodbye; waiting for it, or a new one, to start" in why[0]
    assert len(mlines.text()) == len(set(mlines.text()))  # nothing said twice


def test_a_twin_says_once_why_it_has_no_peer_then_at_a_slow_rate(monkeypatch):
    from hapbridge.bridge.runtime import site_log

    monkeypatch.setattr(site_log, "REPEAT_S", (2.0, 4.0))  # 10 s and more in the product: shorter here
    bus = Bus()
    bus.add("master", load_template("master"))
    s = bus.add("slave", load_template("slave"))
    bus.step(300)
    twin = bus.add("twin", load_template("slave"))
    tlog, tlines = _logged(twin, "t")
    _run(bus, (tlog,), int((GRACE_S + 1.5) * 1000))
    said = tlines.having(f"is paired with another slave, boot {s.boot:08x}")
    assert len(said) == 1 and said[0].startswith("no peer: the master at the bus is paired with another slave")
    _run(bus, (tlog,), int(site_log.REPEAT_S[0] * 1000))
    again = tlines.having(f"is paired with another slave, boot {s.boot:08x}")
    assert len(again) == 2 and again[1].startswith("no peer for ")


def test_a_burst_of_one_event_kind_is_one_line_a_second():
    bus = Bus()
    m = bus.add("master", load_template("master"))
    mlog, lines = _logged(m, "burst")
    for k in range(50):
        m.sup.event(bus.clock() + k * 10_000_000, "loop_stall", f"no loop step for {k} ms; safe state, then recovery")
    mlog.tick(bus.clock())
    mlog.finish()
    stalls = lines.having("loop stalled")
    assert len(stalls) == 1 and "no loop step for 0 ms" in stalls[0]
    assert lines.having("49 more loop_stall event(s)")
