"""`rig experiment NAME`: named experiments that run the rig and analyse its recording."""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path
from typing import Any

EXPERIMENTS: dict[str, str] = {
    "fig1": "rig.experiments.fig1",
    "hover": "rig.experiments.hover",
    "flow-accuracy": "rig.experiments.flow_accuracy",
    "fig3": "rig.experiments.fig3",
    "latency-sweep": "rig.experiments.sweep",
    "merge": "rig.experiments.merge",
}


def common_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key of the experiment (repeatable)")
    ap.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    ap.add_argument("--in-process", action="store_true",
                    help="run the services in one process (faster; same results in lockstep)")


def run_rig(cfg: dict[str, Any], out: Path, in_process: bool) -> dict[str, Any]:
    from rig.runtime.logs import setup_logging
    from rig.supervise.supervisor import Supervisor

    setup_logging("experiment")
    sup = Supervisor(cfg, out, in_process=in_process)
    code = sup.run()
    from rig.record.summary import apply_verdict

    summary = apply_verdict(out / "summary.json")  # a hard landing is a result here, reported, not a failure
    if code != 0:
        raise SystemExit(f"rig run failed: {summary.get('run', {}).get('errors')}")
    return summary


def landing_note(summary: dict[str, Any]) -> str:
    """One line on a run's touchdown and failsafes for an experiment's report ('' when there is nothing)."""
    notes = [p.upper() for p in summary.get("run", {}).get("problems", [])]
    episodes = summary.get("failsafe") or []
    if episodes:
        notes.append(f"{len(episodes)} failsafe episode(s), first at {episodes[0]['start_s']:.2f} s "
                     f"({episodes[0]['reason']})")
    return "; ".join(notes)


def run_experiment(name: str, argv: list[str]) -> int:
    if name not in EXPERIMENTS:
        print(f"unknown experiment {name!r}; known: {', '.join(EXPERIMENTS)}", file=sys.stderr)
        return 2
    module = importlib.import_module(EXPERIMENTS[name])
    return int(module.main(argv) or 0)
