"""Reading a .rrd back in tests: entity paths, rows per entity, the scalars of a series, the
view names of its blueprint."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np


def chunks(path: Path, *, blueprint: bool = False) -> list:
    """Every chunk of the recording, or of its (first) blueprint (a streamed .rrd has no
    footer: rerun warns that it reads it up to its last complete message)."""
    import rerun.chunk

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = rerun.chunk.RrdReader(str(path))
        store = reader.blueprints()[0] if blueprint else None
        return reader.stream(store=store).to_chunks()


def blueprint_view_names(path: Path) -> set[str]:
    """The display names of the views of the recording's blueprint."""
    names = set()
    for c in chunks(path, blueprint=True):
        rb = c.to_record_batch()
        if "ViewBlueprint:display_name" in rb.schema.names:
            names.update(n for row in rb.column("ViewBlueprint:display_name").to_pylist() for n in row or ())
    return names


def entity_paths(path: Path) -> set[str]:
    return {str(c.entity_path) for c in chunks(path)}


def temporal_rows(path: Path) -> dict[str, int]:
    """Entity path -> rows on the ``t`` timeline."""
    rows: dict[str, int] = {}
    for c in chunks(path):
        if not c.is_static and "t" in c.timeline_names:
            rows[str(c.entity_path)] = rows.get(str(c.entity_path), 0) + c.num_rows
    return rows


def scalars(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """``(t_s, values)`` of one scalar series, in time order."""
    t, v = [], []
    for c in chunks(path):
        if str(c.entity_path) != entity or c.is_static:
            continue
        rb = c.to_record_batch()
        t.append(rb.column("t").cast("int64").to_numpy() * 1e-9)
        v.append(np.array([x[0] for x in rb.column("Scalars:scalars").to_pylist()], dtype=float))
    if not t:
        return np.zeros(0), np.zeros(0)
    t_all, v_all = np.concatenate(t), np.concatenate(v)
    order = np.argsort(t_all, kind="stable")
    return t_all[order], v_all[order]
