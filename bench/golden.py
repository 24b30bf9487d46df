"""Golden per-topic digests of four lockstep runs, to show that a refactor changes no output.

    python bench/golden.py --out runs/golden --json before.json      # record
    python bench/golden.py --out runs/golden --compare before.json   # check: exit 1 on a difference

The runs: the default scenario (vision flow), fig1, an oracle-flow landing and a latency-shaped
landing (flow 66 ms late at the controller, at 15 Hz). Each digest is sha256 over the topic's
payloads in publication order. Lockstep runs are deterministic, so equal code gives equal digests
on one machine. Across machines the vision run's may differ: OpenCV picks its SIMD code (AVX2,
AVX-512) by CPU, and the rendered images' rounding with it (bench/golden/before-issue-16.json
was recorded on an earlier machine). Record the baseline again on the machine at hand from its
commit, with the golden.py of that time:

    git archive 58157eb | tar -x -C /tmp/base && git show 6e45e2b:bench/golden.py > /tmp/base/bench/golden.py
    (cd /tmp/base && /path/to/.venv/bin/python bench/golden.py --out /tmp/gold-base --json /tmp/base.json)
    python bench/golden.py --out runs/golden --compare /tmp/base.json
"""

from __future__ import annotations

import argparse
import hashlib
import json
import socket
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SCENARIOS: dict[str, list[str]] = {
    "default": ["up"],
    "fig1": ["experiment", "fig1"],
    "oracle": ["up", "--set", 'flow.mode="oracle"'],
    "latency": ["up", "--set", 'flow.mode="oracle"', "--latency", "rig/flow@controller=66", "--rate",
                "rig/flow@controller=15"],
}


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def digests(mcap: Path) -> dict[str, str]:
    from rig.record.analysis import records

    per: dict[str, list[tuple[int, int, bytes]]] = defaultdict(list)
    for r in records(mcap):
        per[r.topic].append((r.log_ns, r.seq, r.data))
    out = {}
    for topic, items in sorted(per.items()):
        h = hashlib.sha256()
        for *_key, data in sorted(items):
            h.update(data)
        out[topic] = f"{h.hexdigest()[:16]} n={len(items)}"
    return out


def run(name: str, out: Path) -> dict[str, str]:
    args = SCENARIOS[name]
    cmd = [sys.executable, "-m", "rig.cli", *args, "--out", str(out / name),
           "--set", f'zenoh.endpoint="{free_endpoint()}"']
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        raise SystemExit(f"{name}: exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}")
    return digests(out / name / "rig.mcap")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "golden")
    p.add_argument("--json", type=Path, help="write the digests here")
    p.add_argument("--compare", type=Path, help="compare with digests written earlier")
    p.add_argument("--only", nargs="*", choices=sorted(SCENARIOS), help="a subset of the runs")
    a = p.parse_args()
    result = {name: run(name, a.out) for name in (a.only or SCENARIOS)}
    if a.json:
        a.json.write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    if not a.compare:
        print(json.dumps(result, indent=1, sort_keys=True))
        return 0
    before = json.loads(a.compare.read_text())
    differ = 0
    for name, topics in result.items():
        old = before.get(name, {})
        for topic in sorted(set(old) | set(topics)):
            if old.get(topic) != topics.get(topic):
                differ += 1
                print(f"{name} {topic}: {old.get(topic)} -> {topics.get(topic)}")
        same = sum(old.get(t) == d for t, d in topics.items())
        print(f"{name}: {same} of {len(set(old) | set(topics))} topics identical")
    return 1 if differ else 0


if __name__ == "__main__":
    raise SystemExit(main())
