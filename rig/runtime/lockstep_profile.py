"""Where a lockstep run's wall time goes, step by step (`lockstep.trace`, `rig up --trace-steps`).

The clock master times each step it sends (its put, the wait for the acknowledgement) and every
participant times its side (received, began, ended, acknowledged), all on the host's monotonic
clock, so one host only. Joined per (service, step), each step splits into phases in sequence:

    master put -> transit -> hand-off to the service's thread -> service work -> ack put
    -> ack transit -> hand-off to the master's thread; and the master's own work up to its next put.

A message can arrive before its put has returned to its sender (the receiver woke on the other core
while the sender was descheduled): a put then ends at the arrival, and the rest of it counts as
transit, so that no phase is negative and the phases still add up.

In-process runs have no transport: their steps are all work (and the master's own work).
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path
from typing import Any

PHASES = ("master put", "transit", "hand-off to service", "service work", "ack put", "ack transit",
          "hand-off to master", "master work")


def _phases(m_row: list[Any], s_row: list[int] | None) -> dict[str, int]:
    _name, _step, put0, put1, ack_in, resume = m_row
    _n, received, began, ended, acked = s_row if s_row is not None else (0, 0, put0, ack_in, ack_in)
    if not received:  # in-process: the master calls the node
        return {"service work": ended - began}
    put_end, ack_end = min(put1, received), min(acked, ack_in)
    return {"master put": put_end - put0, "transit": received - put_end, "hand-off to service": began - received,
            "service work": ended - began, "ack put": ack_end - ended, "ack transit": ack_in - ack_end,
            "hand-off to master": resume - ack_in}


def profile(out_dir: str | Path, master_rows: list[list[Any]], wall_s: float) -> dict[str, Any]:
    """Per service and phase: median (us) and sum (ms) over the run's steps (registration and the
    stop step left out); `master work` is the gap between one acknowledgement and the next put."""
    out = Path(out_dir)
    services: dict[str, dict[int, list[int]]] = {}
    for f in sorted((out / "logs").glob("*.steps.json")):
        doc = json.loads(f.read_text())
        services[doc["service"]] = {row[0]: row for row in doc["rows"]}
    rows = sorted((r for r in master_rows if r[1] > 0), key=lambda r: r[2])
    per: dict[str, dict[str, list[int]]] = {}
    for prev, row in zip([None, *rows[:-1]], rows, strict=True):
        name, step = row[0], row[1]
        table = services.get(name)
        s_row = table.get(step) if table is not None else None
        if table is not None and (s_row is None or not all(s_row[2:]) or (s_row[1] and not s_row[4])):
            continue  # the stop step, or a step the service did not time in full
        ph = _phases(row, s_row)
        if prev is not None:
            ph["master work"] = row[2] - prev[5]
        for k, v in ph.items():
            per.setdefault(name, {}).setdefault(k, []).append(v)
    result: dict[str, Any] = {"wall_s": wall_s, "steps": len(rows), "services": {}, "total_ms": {}}
    for name, phases in per.items():
        result["services"][name] = {
            "steps": len(phases["service work"]),
            **{k: {"median_us": statistics.median(v) / 1e3, "sum_ms": sum(v) / 1e6}
               for k, v in phases.items()}}
    for k in PHASES:
        total = sum(p[k]["sum_ms"] for p in result["services"].values() if k in p)
        if total or k == "service work":
            result["total_ms"][k] = total
    return result


def write(out_dir: str | Path, master_rows: list[list[Any]], wall_s: float) -> dict[str, Any]:
    result = profile(out_dir, master_rows, wall_s)
    (Path(out_dir) / "lockstep_profile.json").write_text(json.dumps(result, indent=2))
    return result


def table(result: dict[str, Any]) -> str:
    """Markdown: one row per service, phase medians (us) and sums (ms)."""
    cols = [k for k in PHASES if k in result["total_ms"]]
    lines = ["| service | steps | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for name, p in result["services"].items():
        cells = [f"{p[k]['median_us']:.0f} / {p[k]['sum_ms']:.0f}" if k in p else "" for k in cols]
        lines.append(f"| {name} | {p['steps']} | " + " | ".join(cells) + " |")
    lines.append(f"| all (sum, ms) | {result['steps']} | "
                 + " | ".join(f"{result['total_ms'][k]:.0f}" for k in cols) + " |")
    return "\n".join(lines)
