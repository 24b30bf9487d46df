"""Fuzz campaign against a real-time rig with all services (issue 8): >= 10,000 random and mutated
payloads per subscribed topic of every service, over Zenoh, from a fake publisher.

    .venv/bin/python bench/fuzz.py [--per-topic 10000] [--rate 1500] [--seed 1] [--out runs/bench-fuzz]

The rig hovers (scenario.land_at = -1, vision in the loop). rig.tools.fuzz_payloads builds every payload with one
thing broken and so knows the reason it must be rejected for; the campaign passes when every
subscriber rejected exactly what was expected, no service process died or was replaced, every
liveliness token stayed, no callback raised and the controller kept publishing its status in
hover. Writes OUT/fuzz.json and prints the table of docs/reliability.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.rigrun import RigRun
from rig.config import defaults
from rig.runtime.validation import limits_from_config
from rig.tools.fuzz_rig import fuzz_rig


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--per-topic", type=int, default=10_000)
    ap.add_argument("--rate", type=float, default=500.0,
                    help="payloads per second (half of validation.untrusted_rate_hz: content, not a flood)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="runs/bench-fuzz")
    args = ap.parse_args()
    out = Path(args.out)
    run = out / "rig"
    # auto_resume: a vision frame whose tracking fails (about one a minute or two on a loaded 2-core
    # machine, fuzzed or not) sends the controller to failsafe; it comes back by itself, and those
    # episodes are reported (failsafe_alarms) rather than ending the hover.
    rig = RigRun(run, "--clock", "realtime", "--set", "scenario.land_at=-1", "--duration", "3600",
                 "--set", "controller.failsafe.auto_resume=true")
    try:
        rig.wait_ready()
        report = fuzz_rig(rig.session(), run, limits_from_config(defaults()), args.per_topic, seed=args.seed,
                          rate_hz=args.rate, tolerate=("flow status failed", "flow stale", "flow too old"),
                          log=lambda text: print(text, flush=True))
    finally:
        code = rig.close()
    report["rig_exit_code"] = code
    report["command"] = " ".join(sys.argv)
    (out / "fuzz.json").write_text(json.dumps(report, indent=2))
    print("\n| topic | payloads | subscribers | predicted = observed rejections |")
    print("|---|---|---|---|")
    total: Counter[str] = Counter()
    for r in report["per_topic"]:
        total.update(r["kinds"])
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(r["predicted"].items()))
        ok = "yes" if not r["mismatches"] else "NO: " + "; ".join(r["mismatches"])
        print(f"| `{r['topic']}` | {r['sent']} | {', '.join(r['subscribers'])} | {ok} ({reasons}) |")
    print(f"\nkinds: {dict(sorted(total.items()))}")
    print(f"payloads {report['payloads']}, deliveries {report['deliveries']}, {report['seconds']} s, "
          f"status messages {report['status_messages']}, phases {report['phases']}, failsafe statuses "
          f"{report.get('failsafe_statuses')} {report.get('failsafe_alarms')}, rig exit {code}, "
          f"ok {report['ok']}: {report['problems']}")
    return 0 if report["ok"] and code == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
