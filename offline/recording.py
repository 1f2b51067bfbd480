"""rerun recordings of offline runs: scalar series sent in batches (``send_columns``) on two
timelines -- ``t`` (simulated time) and ``step`` (the sample index) -- with the runner's
blueprint as the recording's default layout."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np


def open_rrd(path: Path, app_id: str, blueprint=None):
    """A rerun recording stream writing ``path``, with ``blueprint`` as its default layout."""
    import rerun as rr

    rec = rr.RecordingStream(app_id)
    rec.set_sinks(rr.FileSink(str(path)), default_blueprint=blueprint)
    return rec


def send_series(rec, t_s: np.ndarray, series: Mapping[str, np.ndarray]) -> None:
    """Send each ``entity -> values`` (shape (n,)) on the ``t`` and ``step`` timelines;
    non-finite samples are left out (gaps; the caller counts them in its summary)."""
    import rerun as rr

    t_s = np.asarray(t_s, dtype=float)
    step = np.arange(t_s.size, dtype=np.int64)
    for entity, values in series.items():
        values = np.asarray(values, dtype=float)
        ok = np.isfinite(values)
        if not ok.any():
            continue
        rec.send_columns(entity, indexes=[rr.TimeColumn("t", duration=t_s[ok]), rr.TimeColumn("step", sequence=step[ok])],
                         columns=rr.Scalars.columns(scalars=values[ok]))


def set_time(rec, t_s: float, step: int) -> None:
    """Put the next ``log`` calls at ``t_s`` / ``step`` (3-D scenes, events)."""
    rec.set_time("t", duration=float(t_s))
    rec.set_time("step", sequence=int(step))


def save_rrd_series(path: Path, app_id: str, t_s: np.ndarray, series: Mapping[str, np.ndarray],
                    *, events: Sequence[tuple[float, str, str]] = (), blueprint=None) -> None:
    """Write scalar time series to a rerun recording in batches (``send_columns``).

    Parameters
    ----------
    path : Path
        Output ``.rrd`` file.
    app_id : str
    t_s : ndarray, shape (n,)
        Time stamps (s) on the ``t`` timeline; sample ``k`` is step ``k``.
    series : mapping entity path -> ndarray, shape (n,)
        Non-finite samples are dropped from the recording (and should be
        counted in the summary by the caller).
    events : sequence of (t_s, entity_path, text)
        Text log entries (e.g. safety events).
    blueprint : rerun.blueprint.Blueprint, optional
        The recording's default layout.
    """
    import rerun as rr

    rec = open_rrd(path, app_id, blueprint)
    send_series(rec, t_s, series)
    t_s = np.asarray(t_s, dtype=float)
    for t, entity, text in events:
        set_time(rec, t, int(np.searchsorted(t_s, t)))
        rec.log(entity, rr.TextLog(text))
    rec.flush()
    rec.disconnect()


def send_scalar_series(rec, t_s: np.ndarray, series: Mapping[str, np.ndarray]) -> None:
    """Send scalar time series to an open rerun recording in batches (``send_columns``) on the
    ``t`` timeline; non-finite samples are dropped (callers count them in their summaries)."""
    import rerun as rr

    t_s = np.asarray(t_s, dtype=float)
    for entity, values in series.items():
        values = np.asarray(values, dtype=float)
        ok = np.isfinite(values)
        if ok.any():
            rec.send_columns(entity, indexes=[rr.TimeColumn("t", duration=t_s[ok])],
                             columns=rr.Scalars.columns(scalars=values[ok]))


def write_site_configs(out_dir: Path, configs: Sequence[Mapping], title: str) -> list[str]:
    """``master.toml`` and ``slave.toml`` in ``out_dir``: the two site configs (TOML tables) a run
    stepped, each under a comment naming the scenario; returns their file names."""
    import tomli_w

    names = []
    for role, data in zip(("master", "slave"), configs):
        (out_dir / f"{role}.toml").write_text(f"# the {role} site of {title or 'a scenario'} (hapbridge sim)\n"
                                              + tomli_w.dumps(data))
        names.append(f"{role}.toml")
    return names
