"""Wall time of the issue-18 latency sweep: `rig experiment latency-sweep --latency 0,33,66,100,150
--runs 3 --jobs 2` (15 lockstep runs, oracle flow, in-process, two workers), with the machine's
sum(range(3e7)) time before and after it.

    .venv/bin/python bench/sweep_time.py [--root DIR] [--before REV] [--pairs N]

--root DIR: time the code of another checkout. --before REV: also time commit REV (default 0660d85,
the code before the issue-18 work), extracted with `git archive` into a temporary folder, in N
alternated pairs with this tree, and give the ratio of the medians. Goal (issue 18): at most 0.4 of
the time it took before (37.4 s at 0660d85 when the issue was worked on, sum(range(3e7)) 0.48-0.55 s).
The before tree runs with this tree's venv, and (as at the time, where PYTHONDONTWRITEBYTECODE is set)
without byte-compiled modules.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["--latency", "0,33,66,100,150", "--runs", "3", "--jobs", "2"]
BEFORE_S = 37.4  # 0660d85, measured once before the issue-18 work on this kind of machine


def yardstick() -> float:
    t0 = time.perf_counter()
    sum(range(3 * 10**7))
    return time.perf_counter() - t0


def _children_cpu() -> float:
    """User + system CPU seconds of the waited-for children (the sweep and its workers)."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def run(root: Path = ROOT) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        before = yardstick()
        cpu0 = _children_cpu()
        t0 = time.monotonic()
        proc = subprocess.run([sys.executable, "-m", "rig.cli", "experiment", "latency-sweep", "--out", tmp, *ARGS],
                              capture_output=True, text=True, cwd=root, timeout=1800)
        wall = time.monotonic() - t0
        cpu = _children_cpu() - cpu0
        if proc.returncode != 0:
            raise RuntimeError(proc.stdout[-2000:] + proc.stderr[-2000:])
        rows = json.loads((Path(tmp) / "sweep.json").read_text())["rows"]
        loops = [json.loads((Path(tmp) / r["dir"] / "summary.json").read_text())["run"]["wall_s"] for r in rows]
    return {"wall_s": wall, "cpu_s": cpu, "runs": len(rows), "loops_wall_s": sum(loops), "before_s": BEFORE_S,
            "ratio_to_before": wall / BEFORE_S, "sum_range_3e7_s": [before, yardstick()]}


BEFORE_REV = "0660d85"


def extract(rev: str, into: Path) -> Path:
    """The tree of commit `rev` of this repository, in `into` (git archive)."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", rev], capture_output=True,
                             check=True, timeout=120).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True, timeout=120)
    return into


def compare(rev: str = BEFORE_REV, pairs: int = 1) -> dict[str, Any]:
    """This tree and commit `rev`, alternated in `pairs` pairs: the medians and their ratio."""
    import statistics

    with tempfile.TemporaryDirectory() as tmp:
        before_root = extract(rev, Path(tmp))
        now: list[dict[str, Any]] = []
        then: list[dict[str, Any]] = []
        for i in range(pairs):
            order = [(now, ROOT), (then, before_root)] if i % 2 == 0 else [(then, before_root), (now, ROOT)]
            for into, root in order:
                into.append(run(root))
    after_s = statistics.median(r["wall_s"] for r in now)
    before_s = statistics.median(r["wall_s"] for r in then)
    loops_s = statistics.median(r["loops_wall_s"] for r in now)
    cpu_after, cpu_before = (statistics.median(r["cpu_s"] for r in runs) for runs in (now, then))
    return {"wall_s": after_s, "runs": now[0]["runs"], "loops_wall_s": loops_s,
            "before_rev": rev, "before_s": before_s, "ratio_to_before": after_s / before_s, "side_by_side": True,
            # CPU seconds move less than wall time when the host takes cores away (a shared VM's steal)
            "cpu_s": cpu_after, "before_cpu_s": cpu_before, "cpu_ratio_to_before": cpu_after / cpu_before,
            "pair_ratios": [a["wall_s"] / b["wall_s"] for a, b in zip(now, then, strict=True)],
            "after_runs": now, "before_runs": then}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=ROOT)
    ap.add_argument("--before", metavar="REV", help=f"also time commit REV side by side (e.g. {BEFORE_REV})")
    ap.add_argument("--pairs", type=int, default=1, help="alternated pairs with --before (default 1)")
    args = ap.parse_args()
    print(json.dumps(compare(args.before, args.pairs) if args.before else run(args.root), indent=2))


if __name__ == "__main__":
    main()
