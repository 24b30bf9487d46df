"""Shared pieces of the experiments: configs, windows, figures."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rig.config import load


def experiment_config(base_sets: list[str], user_sets: list[str], clock: str) -> dict[str, Any]:
    cfg = load(None, [*base_sets, *user_sets])
    cfg["run"]["clock"] = clock
    return cfg


def write_json(path: Path, data: dict[str, Any]) -> None:
    path.write_text(json.dumps(data, indent=2, sort_keys=True, default=float))


def pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def run_simple(name: str, doc: str, argv: list[str], base: list[str],
               analyse: Callable[[Path, dict[str, Any]], dict[str, Any]],
               report: Callable[[dict[str, Any]], str]) -> int:
    """The shape of a one-run experiment: parse the common options, run the rig from `base` plus the
    user's --set, analyse the recording, add the result to summary.json under `name`, print."""
    import argparse

    from rig.experiments import common_args, landing_note, run_rig

    ap = argparse.ArgumentParser(prog=f"rig experiment {name}", description=doc,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    common_args(ap)
    args = ap.parse_args(argv)
    out = Path(args.out)
    cfg = experiment_config(base, args.sets, args.clock)
    run = run_rig(cfg, out, args.in_process)
    result = analyse(out, cfg)
    run[name] = result
    write_json(out / "summary.json", run)
    print(f"{name}: {report(result)}")
    if note := landing_note(run):
        print(f"{name}: {note}")
    print(f"figure: {out / (name + '.png')}")
    return 0
