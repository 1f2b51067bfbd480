"""rerun recordings of offline runs: scalar series sent in batches (``send_columns``)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np


def save_rrd_series(path: Path, app_id: str, t_s: np.ndarray, series: Mapping[str, np.ndarray],
                    *, events: Sequence[tuple[float, str, str]] = ()) -> None:
    """Write scalar time series to a rerun recording in batches (``send_columns``).

    Parameters
    ----------
    path : Path
        Output ``.rrd`` file.
    app_id : str
    t_s : ndarray, shape (n,)
        Time stamps (s) on the ``t`` timeline.
    series : mapping entity path -> ndarray, shape (n,)
        Non-finite samples are dropped from the recording (and should be
        counted in the summary by the caller).
    events : sequence of (t_s, entity_path, text)
        Text log entries (e.g. safety events).
    """
    import rerun as rr

    rec = rr.RecordingStream(app_id)
    rec.save(str(path))
    send_scalar_series(rec, t_s, series)
    for t, entity, text in events:
        rec.set_time("t", duration=float(t))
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
