"""The offline scenario runners: every port of a scenario in one process, on virtual time.

A scenario file's top-level ``kind`` picks its runner in :data:`RUNNERS`; each
runner module defines ``run_scenario(data, *, source, out_dir, overrides) -> dict``
(the summary it also writes as ``summary.json``). :func:`run_file` reads a file
and dispatches. A name that is not a file but one of the bundled scenarios
(``table3_4_case2`` or ``table3_4_case2.toml``) runs that one, read through
:mod:`importlib.resources` (:func:`bundled_scenario`), so an installed hapbridge
needs no checkout for them.
"""

from __future__ import annotations

import importlib
from importlib import resources
from pathlib import Path
from typing import Any

from hapbridge import extras
from hapbridge.errors import ConfigError
from hapbridge.validate import load_toml

RUNNERS: dict[str, str] = {
    "tdpc": "hapbridge.offline.tdpc",       # chapter 3: n masters x m slaves, TDPC
    "mobile": "hapbridge.offline.mobile",   # chapters 5-6: cooperative mobile manipulators
    "arc": "hapbridge.offline.arc",         # chapter 7: ARC of one master and N mobile-manipulator slaves
}
MAX_STEPS = 5e7
"""The most control steps a scenario may ask for (13.9 h at 1 kHz): more is a typo, and a
huge ``duration_s`` would overflow the step count."""
RUNNER_EXTRAS: dict[str, tuple[str, str]] = {
    "mobile": ("mobile", "the chapter-5/6 mobile scenarios"),
    "arc": ("mobile", "the chapter-7 ARC scenarios (mobile manipulators and the master arm)"),
}
"""Runner kind -> (the extra it needs, what needs it): see :mod:`hapbridge.extras`."""


def bundled_scenario(name: str | Path):
    """The bundled scenario called ``name`` (with or without ``.toml``) as a
    :mod:`importlib.resources` Traversable, or None."""
    name = Path(name)
    if len(name.parts) != 1:
        return None
    entry = resources.files("hapbridge") / "scenarios" / (name.name if name.suffix == ".toml" else f"{name.name}.toml")
    return entry if entry.is_file() else None


def run_file(path: str | Path, out_dir: str | Path, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Validate and run the scenario in ``path``; write its outputs to ``out_dir``; return the summary.

    Raises
    ------
    ConfigError
        A malformed scenario (naming the key, the value and the rule).
    MissingExtraError
        The runner or the figures need an extra that is not installed.
    """
    if not Path(path).exists() and (bundled := bundled_scenario(path)) is not None:
        with resources.as_file(bundled) as real:  # trace files are resolved next to it
            return run_file(real, out_dir, overrides)
    data = load_toml(path, key="scenario")
    kind = data.get("kind", "tdpc")
    if not isinstance(kind, str) or kind not in RUNNERS:
        raise ConfigError("kind", kind, f"must be one of {sorted(RUNNERS)}")
    if kind in RUNNER_EXTRAS:
        extras.require(*RUNNER_EXTRAS[kind])
    if (overrides or {}).get("figures", True):
        extras.require("figures", "PNG figures (--no-figures skips them)")
    module = importlib.import_module(RUNNERS[kind])
    return module.run_scenario(data, source=Path(path), out_dir=Path(out_dir), overrides=overrides or {})
