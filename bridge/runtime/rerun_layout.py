"""What a site shows in rerun, as its channel half declares it.

Every channel half (TDPC: :mod:`~hapbridge.bridge.runtime.ports`; ARC:
:mod:`~hapbridge.bridge.runtime.arc`) has ``rerun_layout() -> RerunLayout``:
which record columns go to which entity paths, constant reference lines, an
optional 3-D scene drawn from the records, and the shipped blueprint. The
monitor (:class:`~hapbridge.bridge.runtime.monitor.RerunSink`) sends whatever
the layout says, the same way for every channel, from the monitor thread.

The site's own series (delays, loop lateness, safety; :data:`SITE_SERIES`)
are the same on every site: a layout starts from :func:`site_series` and
places :func:`site_views` in its blueprint.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


@dataclass(frozen=True)
class Series:
    """One record column sent as the scalar series ``entity``.

    A step is sent only where the value is finite, the flag column of ``valid =
    (column, value)`` has that value (a sensor flag) and the column
    ``with_finite`` is finite (``remote_age_ms``: a remote sample exists, so the
    received values are not the zeros they start from): a masked step is a gap,
    never a zero. ``scale`` multiplies the values (the entity's name says so).
    """

    entity: str
    column: str
    valid: tuple[str, float] | None = None
    with_finite: str | None = None
    scale: float = 1.0


@dataclass(frozen=True)
class Constant:
    """A reference line at ``value`` (a bound, a simulated truth); not sent when not finite."""

    entity: str
    value: float


class Scene(Protocol):
    """A picture drawn from the records, at most ``hz`` frames per second of the ``t`` timeline."""

    hz: float

    def log_static(self, rec) -> None:
        """What never changes (once, when the sink opens)."""

    def send(self, rec, t_s: np.ndarray, rows: np.ndarray, col: dict[str, int], *, step=None, wall_ns=None) -> None:
        """The frames of ``rows`` (decimated record rows, every column; ``col``: column -> index) at ``t_s``
        (and at their record rows ``step`` and wall-clock times ``wall_ns``, the sink's other timelines)."""


@dataclass(frozen=True)
class RerunLayout:
    """What a site sends to rerun (see the module docstring).

    Attributes
    ----------
    role : str
    series : sequence of Series
    constants : sequence of Constant
    scene : Scene, optional
    blueprint : callable, optional
        ``blueprint() -> rerun.blueprint.Blueprint``: the default layout of the viewer.
    """

    role: str
    series: Sequence[Series] = ()
    constants: Sequence[Constant] = ()
    scene: Scene | None = None
    blueprint: Callable[[], Any] | None = field(default=None, compare=False)


SITE_SERIES = {
    "channel/power_w": "power_w",
    "channel/energy_local_j": "energy_j",
    "delay/network_ms": "delay_net_ms",
    "delay/emulated_ms": "delay_emul_ms",
    "delay/total_ms": "delay_total_ms",
    "delay_rate/abs_dT_dt": "delay_rate",
    "loop/late_us": "late_us",
    "safety/remote_gain": "remote_gain",
    "safety/safe": "safe",
}
"""Entity path (below ``/<role>/``) -> site record column
(:data:`~hapbridge.bridge.runtime.recorder.SITE_COLUMNS`)."""


def site_series(role: str, *, channel_energy: bool = True, eps: float = math.inf) -> tuple[list[Series], list[Constant]]:
    """The site's series (the local channel power and energy where the channel has them), and
    the delay-rate bound ``eps`` as ``/<role>/delay_rate/eps`` (when finite)."""
    series = [Series(f"/{role}/{entity}", column) for entity, column in SITE_SERIES.items()
              if channel_energy or not entity.startswith("channel/")]
    return series, [Constant(f"/{role}/delay_rate/eps", float(eps))] if math.isfinite(eps) else []


def site_views(role: str, *, channel_energy: bool = True) -> list:
    """The site's views: local channel energy (where the channel has one), delays, the
    delay rate, loop lateness, safety and the safety events."""
    import rerun.blueprint as rrb

    views = [rrb.TimeSeriesView(origin=f"/{role}/channel", name="local channel energy / power")] if channel_energy else []
    return views + [
        rrb.TimeSeriesView(origin=f"/{role}/delay", name="delays (ms)"),
        rrb.TimeSeriesView(origin=f"/{role}/delay_rate", name="delay rate |dT/dt| and eps"),
        rrb.TimeSeriesView(origin=f"/{role}/loop", name="loop lateness (us)"),
        rrb.TimeSeriesView(origin=f"/{role}/safety", name="safety"),
        rrb.TextLogView(origin=f"/{role}/events", name="safety events"),
    ]


def two_site_blueprint(tabs: dict) -> Any:
    """The shipped blueprint: one tab per site (``tabs``: role -> that site's container,
    master first), the ``t`` timeline selected. Both sites of a session ship the same one, so
    their two ``.rrd`` files open as one recording with both tabs."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(rrb.Tabs(*(tabs[r] for r in ("master", "slave") if r in tabs)),
                         rrb.TimePanel(timeline="t"), collapse_panels=True)

