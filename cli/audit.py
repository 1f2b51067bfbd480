"""``hapbridge audit MASTER_DIR SLAVE_DIR``: the audit of a distributed run, by its channel.

The records name their channel (meta ``channel_kind``): a TDPC run gets the
passivity certificate (:mod:`hapbridge.analysis.audit`, also
``audit_energy.npz``), an ARC run the force-prediction audit
(:mod:`hapbridge.analysis.arc_audit`). Both write ``audit.json`` and print a
short summary. Folders that are not one run's two sites (swapped, two
sessions, a TDPC master with an ARC slave, missing, unreadable) exit 2 with one
line that says why; records cut short by a crash are audited as far as they go.
It ends with the verdict (:mod:`hapbridge.analysis.verdict`), the files written and
the command that opens both recordings; ``--strict`` exits 1 when the verdict fails.

Example::

    hapbridge audit out/demo/master out/demo/slave --out out/demo/audit.json
    hapbridge audit out/arc/master out/arc/slave --transient-s 8
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hapbridge.errors import RESULT_FAILED, ConfigError, OutputError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("master_dir", type=Path, help="the master site's output folder")
    p.add_argument("slave_dir", type=Path, help="the slave site's output folder")
    p.add_argument("--out", type=Path, default=None, help="audit.json path (default: next to the two folders)")
    p.add_argument("--strict", action="store_true",
                   help="exit 1 when the verdict fails: TDPC E(t) below zero; ARC a non-finite value recorded or a "
                        "delayed force prediction")
    p.add_argument("--transient-s", type=float, default=None, metavar="S",
                   help="ARC: errors and lags from this long after the master's first step (default 10)")


def run(args: argparse.Namespace) -> int:
    from hapbridge.analysis.audit import channel_kind, load_pair

    m, s = load_pair(args.master_dir, args.slave_dir)
    out = args.out or (Path(args.master_dir).resolve().parent / "audit.json")
    if channel_kind(m) == "arc":
        return _arc(args, m, s, out)
    if args.transient_s is not None:
        raise ConfigError("--transient-s", args.transient_s, "applies to ARC runs only; these are TDPC records")
    return _tdpc(args, m, s, out)


def _tdpc(args: argparse.Namespace, m: dict, s: dict, out: Path) -> int:
    import numpy as np

    from hapbridge.analysis.audit import audit_sites

    result, t_s, energy = audit_sites(m, s)
    _write(out, result)
    try:
        np.savez_compressed(out.with_name("audit_energy.npz"), t_s=t_s, energy_j=energy)
    except OSError as exc:
        raise OutputError(f"cannot write {out.with_name('audit_energy.npz')}: {exc}") from None
    print(f"audit: channel energy min {result['channel_energy_min_j']:.3g} J, final {result['channel_energy_final_j']:.3g} J, "
          f"{'passive' if result['passive'] else 'NOT passive'} over {result['overlap_s']:.1f} s of overlap "
          f"(clock offset {result['clock_offset_us']:.1f} us from {result['clock_offset_source']})")
    return _close(args, m, s, out, result, [out.name, "audit_energy.npz"])


def verdict_of(audit_result: dict, stats: dict | None = None):
    """The verdict of a pair (:mod:`hapbridge.analysis.verdict`), by the audit's channel;
    ``stats``: ``{"master": ..., "slave": ...}``, the sites' stats.json."""
    from hapbridge.analysis import verdict

    if audit_result.get("channel") == "arc":
        return verdict.arc_pair(audit_result, stats)
    return verdict.tdpc_pair(audit_result, stats)


def exit_status(audit_result: dict, stats: dict | None = None) -> int:
    """0 when the verdict passes, :data:`~hapbridge.errors.RESULT_FAILED` (1) otherwise: a TDPC
    run that was not passive; an ARC run with a non-finite value in either site's records or
    a delayed force prediction (:func:`verdict_of`)."""
    return 0 if verdict_of(audit_result, stats).passed else RESULT_FAILED


def _close(args: argparse.Namespace, m: dict, s: dict, out: Path, result: dict, names: list[str]) -> int:
    """The verdict, the files written, the command that opens both recordings; the exit status."""
    from hapbridge.cli.view import closing_lines

    stats = {"master": m.get("stats") or {}, "slave": s.get("stats") or {}}
    judged = verdict_of(result, stats)
    print(judged.line())
    for line in closing_lines(out.parent, names, view=(Path(args.master_dir), Path(args.slave_dir))):
        print(line)
    return (0 if judged.passed else RESULT_FAILED) if args.strict else 0


def _arc(args: argparse.Namespace, m: dict, s: dict, out: Path) -> int:
    from hapbridge.analysis.arc_audit import DEFAULT_TRANSIENT_S, audit_arc_sites, summary_lines

    transient = DEFAULT_TRANSIENT_S if args.transient_s is None else args.transient_s
    result = audit_arc_sites(m, s, transient_s=transient)
    _write(out, result)
    print(f"audit (arc, session {result['session']}, {result['overlap_s']:.1f} s of overlap):")
    for line in summary_lines(result):
        print(f"  {line}")
    return _close(args, m, s, out, result, [out.name])


def _write(out: Path, result: dict) -> None:
    from hapbridge.outputs import write_json

    try:
        write_json(out, result)
    except OSError as exc:
        raise OutputError(f"cannot write {out}: {exc}") from None
