"""``hapbridge audit MASTER_DIR SLAVE_DIR``: the passivity certificate of a
distributed run (:mod:`hapbridge.analysis.audit`).

Example::

    hapbridge audit out/demo/master out/demo/slave --out out/demo/audit.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from hapbridge.analysis.audit import audit
from hapbridge.errors import RESULT_FAILED
from hapbridge.outputs import write_json


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("master_dir", type=Path, help="the master site's output folder")
    p.add_argument("slave_dir", type=Path, help="the slave site's output folder")
    p.add_argument("--out", type=Path, default=None, help="audit.json path (default: next to the two folders)")
    p.add_argument("--strict", action="store_true", help="exit 1 when the run was not passive (E(t) went below zero)")



def run(args: argparse.Namespace) -> int:
    result, t_s, energy = audit(args.master_dir, args.slave_dir)
    out = args.out or (Path(args.master_dir).resolve().parent / "audit.json")
    write_json(out, result)
    np.savez_compressed(out.with_name("audit_energy.npz"), t_s=t_s, energy_j=energy)
    print(f"audit: channel energy min {result['channel_energy_min_j']:.3g} J, final {result['channel_energy_final_j']:.3g} J, "
          f"{'passive' if result['passive'] else 'NOT passive'} over {result['overlap_s']:.1f} s of overlap "
          f"(clock offset {result['clock_offset_us']:.1f} us from {result['clock_offset_source']}); {out}")
    return exit_status(result) if args.strict else 0


def exit_status(audit_result: dict) -> int:
    """0 when the audit says the run was passive, :data:`~hapbridge.errors.RESULT_FAILED` (1) otherwise."""
    return 0 if audit_result["passive"] else RESULT_FAILED
