"""The offline scenario runners: every port of a scenario in one process, on virtual time.

A scenario file's top-level ``kind`` picks its runner in :data:`RUNNERS`; each
runner module defines ``run_scenario(data, *, source, out_dir, overrides) -> dict``
(the summary it also writes as ``summary.json``). :func:`run_file` reads a file
and dispatches.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from hapbridge.errors import ConfigError
from hapbridge.validate import load_toml

RUNNERS: dict[str, str] = {
    "tdpc": "hapbridge.offline.tdpc",       # chapter 3: n masters x m slaves, TDPC
    "mobile": "hapbridge.offline.mobile",   # chapters 5-6: cooperative mobile manipulators
    "arc": "hapbridge.offline.arc",         # chapter 7: ARC of one master and N mobile-manipulator slaves
}


def run_file(path: str | Path, out_dir: str | Path, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Validate and run the scenario in ``path``; write its outputs to ``out_dir``; return the summary.

    Raises
    ------
    ConfigError
        A malformed scenario (naming the key, the value and the rule).
    """
    data = load_toml(path)
    kind = data.get("kind", "tdpc")
    if kind not in RUNNERS:
        raise ConfigError("kind", kind, f"must be one of {sorted(RUNNERS)}")
    module = importlib.import_module(RUNNERS[kind])
    return module.run_scenario(data, source=Path(path), out_dir=Path(out_dir), overrides=overrides or {})
