"""latency-sweep: onset height and frequency of the self-induced landing oscillation against the
injected flow latency, compared with the delay-margin prediction (docs/theory.md, rig.experiments.theory).

Each run is a lockstep rig (in-process without the ground station, oracle flow with noise flow.noise,
stationary deck, no disturbance) that hovers briefly at h0 and lands with eq 25 (gain k, set-point omega*, pure eq 25:
controller.landing.final_height = 0) while rig/flow reaches the controller `latency` ms late. The
run ends once h is well below the predicted onset (half the smaller of the two predictions, or at
touchdown), so it covers the onset without flying the limit cycle for long. The offline detector
(rig.experiments.oscillation) finds the onset height and frequency on the true divergence.

Runs are the product latency x rate x gain x omega* x repetitions (seed, seed + 1, ...), numbered in
that order; `--shard I/N` runs those with index % N == I, and `rig experiment merge` joins shards.
Every run is deterministic (lockstep), so a run gives the same row wherever it is computed.

    DIR/runs/NAME/{rig.mcap, summary.json, config.resolved.json}
    DIR/sweep.json   {"meta": ..., "rows": [...]}
    DIR/sweep.csv    one row per run (COLUMNS)
    DIR/sweep.png    measured onset height against the prediction, and frequencies
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import csv
import io
import json
import math
import multiprocessing
import os
import shutil
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol.topics import CONTROL_THRUST, CONTROLLER_STATUS, DECK_ODOM, FLOW, VEHICLE_ODOM
from rig.experiments.common import pyplot, write_json
from rig.experiments.oscillation import SIGNAL_TOPICS, DetectorSettings, detect_in_recording
from rig.experiments.theory import (
    discrete_onset_height,
    discrete_oscillation_hz,
    predicted_onset_height,
    predicted_oscillation_hz,
)

BASE = [
    "deck.vertical=[]", "deck.lateral=[]", "vehicle.disturbance=[0.0, 0.0, 0.0]",
    # No ground station: nobody watches a sweep's runs live, and each would cost a Rerun log of its own.
    # The recorder in the run's process (run.fork_start off): the workers keep every core busy already,
    # so a child per run for it (rig.supervise.sink_process) would only compete with them.
    "services.ground-station.enabled=false", "run.fork_start=false",
    "flow.mode=oracle", "scenario.land_at=0.5", "scenario.stop_after_touchdown=0.2",
    "controller.landing.final_height=0.0", "controller.oscillation.enabled=true",
]
COLUMNS = [
    "index", "name", "latency_ms", "rate_hz", "gain", "omega_star", "seed", "h0", "noise",
    "onset_detected", "onset_height", "predicted_onset_height", "predicted_onset_height_exact", "onset_ratio",
    "onset_time", "oscillation_hz", "predicted_oscillation_hz", "predicted_oscillation_hz_exact",
    "zero_crossing_hz", "noise_floor", "flow_age_ms", "command_interval_ms", "min_input_lag_ms",
    "online_detection_height", "touchdown_s", "touchdown_speed", "hard_landing", "failsafe_episodes", "dir",
]


@dataclass(frozen=True)
class RunSpec:
    index: int
    latency_ms: float
    rate_hz: float
    gain: float
    omega_star: float
    seed: int
    h0: float
    noise: float
    flow_hz: float
    vision: bool
    duration: float  # (s) 0 = automatic
    sets: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        return (f"{self.index:04d}_lat{self.latency_ms:g}ms_{self.rate_hz:g}hz_k{self.gain:g}"
                f"_w{self.omega_star:g}_s{self.seed}")

    @property
    def frame_hz(self) -> float | None:
        return self.flow_hz if self.vision else None  # oracle flow: instantaneous sample, no frame term

    def predictions(self) -> dict[str, float]:
        lat = self.latency_ms / 1e3
        return {"predicted_onset_height": predicted_onset_height(self.gain, lat, self.rate_hz, self.frame_hz),
                "predicted_oscillation_hz": predicted_oscillation_hz(lat, self.rate_hz, self.frame_hz)}

    def auto_duration(self) -> float:
        lat = self.latency_ms / 1e3
        age = math.ceil(lat * self.flow_hz - 1e-6) / self.flow_hz  # age on the flow sample grid
        h_end = 0.5 * min(self.predictions()["predicted_onset_height"],
                          discrete_onset_height(self.gain, age, self.rate_hz))
        h_end = max(h_end, 0.06)
        return 0.5 + math.log(self.h0 / h_end) / self.omega_star + 1.0

    def config(self) -> dict[str, Any]:
        from rig.config import load, set_key

        sets = [*BASE, f"vehicle.initial_position=[0.0, 0.0, {-self.h0!r}]", f"controller.rate_hz={self.rate_hz!r}",
                f"controller.landing.k={self.gain!r}", f"controller.landing.omega_star={self.omega_star!r}",
                f"flow.noise={self.noise!r}", f"flow.rate_hz={self.flow_hz!r}", f"camera.rate_hz={self.flow_hz!r}",
                f"run.seed={self.seed}", f"flow.mode={'vision' if self.vision else 'oracle'}",
                f"run.duration={self.duration or self.auto_duration()!r}", *self.sets]
        cfg = load(None, sets)
        cfg["run"]["clock"] = "lockstep"
        if self.latency_ms > 0:
            set_key(cfg, "links", [*cfg["links"], {"topic": FLOW, "subscriber": "controller",
                                                   "latency_ms": float(self.latency_ms)}])
        return cfg


def parse_floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def parse_shard(text: str) -> tuple[int, int]:
    i, sep, n = text.partition("/")
    if not sep:
        raise argparse.ArgumentTypeError(f"--shard expects I/N, got {text!r}")
    si, sn = int(i), int(n)
    if not (sn >= 1 and 0 <= si < sn):
        raise argparse.ArgumentTypeError(f"--shard I/N needs 0 <= I < N, got {text!r}")
    return si, sn


def build_specs(args: argparse.Namespace) -> list[RunSpec]:
    specs: list[RunSpec] = []
    for lat in parse_floats(args.latency):
        for rate in parse_floats(args.rate):
            for gain in parse_floats(args.gain):
                for w in parse_floats(args.omega_star):
                    for r in range(args.runs):
                        specs.append(RunSpec(index=len(specs), latency_ms=lat, rate_hz=rate, gain=gain,
                                             omega_star=w, seed=args.seed + r, h0=args.h0, noise=args.noise,
                                             flow_hz=args.flow_hz, vision=args.vision, duration=args.duration,
                                             sets=tuple(args.sets)))
    return specs


def select_shard(specs: list[RunSpec], shard: tuple[int, int]) -> list[RunSpec]:
    """The runs of shard I/N: every N-th run, those with index % N == I."""
    i, n = shard
    return [s for s in specs if s.index % n == i]


# -- one run (in a worker process) -------------------------------------------------------------------------


def run_one(spec: RunSpec, out: str) -> dict[str, Any]:
    """Run one rig in-process into OUT/runs/NAME and return its table row."""
    from rig.supervise.supervisor import Supervisor

    run_dir = Path(out) / "runs" / spec.name
    if run_dir.exists():  # the recorder never overwrites rig.mcap: start from an empty folder
        shutil.rmtree(run_dir)
    cfg = spec.config()
    sup = Supervisor(cfg, run_dir, in_process=True)
    sup.read_back = (*SIGNAL_TOPICS, CONTROL_THRUST)  # read with the summary's topics, in one pass
    code = sup.run()
    from rig.record.summary import apply_verdict

    summary = apply_verdict(run_dir / "summary.json")  # a hard landing is a row of the table, not a failure
    if code != 0:
        raise RuntimeError(f"run {spec.name} failed: {summary.get('run', {}).get('errors')}")
    row = analyse_run(run_dir, spec, cfg, sup.messages or None)
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text())
    summary["sweep"] = {"spec": asdict(spec), "row": row}
    write_json(summary_path, summary)
    return row


def analyse_run(run_dir: Path, spec: RunSpec, cfg: dict[str, Any],
                got: dict[str, list[Any]] | None = None) -> dict[str, Any]:
    """got: the messages of SIGNAL_TOPICS and CONTROL_THRUST, when read already."""
    from protocol.stamps import to_ns
    from rig.record.analysis import height_series, messages_of, stamp_s

    if got is None:
        got = messages_of(run_dir / "rig.mcap", [*SIGNAL_TOPICS, CONTROL_THRUST])  # one pass over the file
    onset, sig = detect_in_recording(got, DetectorSettings(), min_height=cfg["vehicle"]["gear_height"] + 0.005)
    thrust = got[CONTROL_THRUST]
    status = got[CONTROLLER_STATUS]
    ts = np.array([stamp_s(x) for x in thrust])
    lags = np.array([stamp_s(x) - to_ns(x.input_stamp) / 1e9 for x in thrust if to_ns(x.input_stamp) > 0])
    landing = [s for s in status if s.phase == "landing"]
    ages = np.array([s.flow_age for s in landing if math.isfinite(s.flow_age)])
    age = float(np.median(ages)) if len(ages) else spec.latency_ms / 1e3
    if spec.frame_hz:
        age += 0.5 / spec.frame_hz  # the exact model takes the frame average as extra age
    online = next((s for s in landing if s.oscillation_detected), None)
    online_h = None
    if online is not None:
        h = height_series(got[VEHICLE_ODOM], got[DECK_ODOM])
        online_h = float(np.interp(stamp_s(online), h.t, h.values[:, 0]))
    summary = json.loads((run_dir / "summary.json").read_text())
    td = summary.get("touchdown")
    pred = spec.predictions()
    measured = onset.height if onset is not None and onset.detected else None
    return {
        "index": spec.index, "name": spec.name, "latency_ms": spec.latency_ms, "rate_hz": spec.rate_hz,
        "gain": spec.gain, "omega_star": spec.omega_star, "seed": spec.seed, "h0": spec.h0, "noise": spec.noise,
        "onset_detected": bool(measured is not None),
        "onset_height": measured,
        "predicted_onset_height": pred["predicted_onset_height"],
        "predicted_onset_height_exact": discrete_onset_height(spec.gain, age, spec.rate_hz),
        "onset_ratio": measured / pred["predicted_onset_height"] if measured is not None else None,
        "onset_time": onset.time - sig.start if onset is not None and onset.detected and sig and onset.time is not None
        else None,
        "oscillation_hz": onset.frequency_hz if onset is not None and onset.detected else None,
        "predicted_oscillation_hz": pred["predicted_oscillation_hz"],
        "predicted_oscillation_hz_exact": discrete_oscillation_hz(age, spec.rate_hz),
        "zero_crossing_hz": onset.zero_crossing_hz if onset is not None and onset.detected else None,
        "noise_floor": onset.noise_floor if onset is not None else None,
        "flow_age_ms": age * 1e3 if len(ages) else None,
        "command_interval_ms": float(np.median(np.diff(ts))) * 1e3 if len(ts) > 1 else None,
        "min_input_lag_ms": float(lags.min()) * 1e3 if len(lags) else None,
        "online_detection_height": online_h,
        "touchdown_s": td["time_s"] if td else None,
        "touchdown_speed": abs(td["vertical_speed"]) if td else None,
        "hard_landing": summary.get("hard_landing"),
        "failsafe_episodes": len(summary.get("failsafe") or []),
        "dir": f"runs/{spec.name}",
    }


# -- table -------------------------------------------------------------------------------------------------


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def csv_text(rows: Sequence[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for row in sorted(rows, key=lambda r: r["index"]):
        w.writerow([_cell(row.get(c)) for c in COLUMNS])
    return buf.getvalue()


def write_outputs(out: Path, rows: list[dict[str, Any]], meta: dict[str, Any]) -> None:
    rows = sorted(rows, key=lambda r: r["index"])
    write_json(out / "sweep.json", {"meta": meta, "rows": rows})
    (out / "sweep.csv").write_text(csv_text(rows))
    plot(out / "sweep.png", rows)


def plot(path: Path, rows: list[dict[str, Any]]) -> None:
    plt = pyplot()
    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(14, 4.5))
    pred = np.array([r["predicted_onset_height"] for r in rows], dtype=float)
    meas = np.array([r["onset_height"] if r["onset_height"] is not None else np.nan for r in rows], dtype=float)
    lat = np.array([r["latency_ms"] for r in rows], dtype=float)
    top = float(np.nanmax(np.concatenate([pred, meas, [0.1]]))) * 1.3
    x = np.linspace(0.0, top, 50)
    a1.plot(x, x, "k-", lw=1, label="measured = predicted")
    a1.fill_between(x, x / 2, x * 2, color="0.9", label="factor 2")
    sc = a1.scatter(pred, meas, c=lat, cmap="viridis", zorder=3)
    fig.colorbar(sc, ax=a1, label="latency (ms)")
    a1.set_xlim(0, top)
    a1.set_ylim(0, top)
    a1.set_xlabel("predicted onset h* = 2 k tau / pi (m)")
    a1.set_ylabel("measured onset height (m)")
    a1.legend(fontsize=8, loc="upper left")
    a1.set_title("Onset of the landing oscillation")
    order = np.argsort(lat)
    a2.plot(lat[order], pred[order], "k--", label="h* (T5, tau = L + T/2 [+ T_f/2])")
    exact = np.array([r["predicted_onset_height_exact"] for r in rows], dtype=float)
    a2.plot(lat[order], exact[order], "k:", label="exact sampled loop (T8-T9)")
    a2.plot(lat, meas, "o", label="measured (detector)")
    online = [r["online_detection_height"] for r in rows]
    a2.plot(lat, [np.nan if v is None else v for v in online], "x", label="online de Croon detector")
    a2.set_xlabel("injected latency L (ms)")
    a2.set_ylabel("height (m)")
    a2.legend(fontsize=8)
    fp = np.array([r["predicted_oscillation_hz"] for r in rows], dtype=float)
    fm = np.array([r["oscillation_hz"] if r["oscillation_hz"] is not None else np.nan for r in rows], dtype=float)
    a3.plot(lat[order], fp[order], "k--", label="f* = 1 / (4 tau) (T6)")
    a3.plot(lat, fm, "o", label="measured (spectral peak)")
    a3.set_xlabel("injected latency L (ms)")
    a3.set_ylabel("oscillation frequency (Hz)")
    a3.legend(fontsize=8)
    # Fixed margins: tight_layout drew the figure once more to measure it (half of the sweep's last 0.3 s).
    fig.subplots_adjust(left=0.045, right=0.99, bottom=0.12, top=0.93, wspace=0.22)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# -- driver ------------------------------------------------------------------------------------------------


class Progress:
    """One status line on stderr, rewritten in place on a terminal, one line per update otherwise."""

    def __init__(self, total: int, stream: Any = None) -> None:
        self.total = total
        self.done = 0
        self.t0 = time.monotonic()
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def update(self, text: str) -> None:
        self.done += 1
        el = time.monotonic() - self.t0
        eta = el / self.done * (self.total - self.done)
        width = 24
        fill = round(width * self.done / max(self.total, 1))
        line = (f"[{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} {text} "
                f"({el:.0f} s elapsed, eta {eta:.0f} s)")
        self.stream.write(("\r" + line + "\033[K") if self.tty else line + "\n")
        if self.tty and self.done == self.total:
            self.stream.write("\n")
        self.stream.flush()


def run_specs(specs: list[RunSpec], out: Path, jobs: int, resume: bool = False,
              progress: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    todo = []
    for spec in specs:
        row = _existing_row(out, spec) if resume else None
        if row is not None:
            rows.append(row)
            if progress:
                progress(f"{spec.name} (kept)")
        else:
            todo.append(spec)
    if jobs <= 1 or len(todo) <= 1:
        for spec in todo:
            rows.append(run_one(spec, str(out)))
            if progress:
                progress(_describe(rows[-1]))
        return rows
    from rig.supervise.forked import why_not

    # Forked workers start with this process's imports (half a second each); only from a process without
    # threads (rig.supervise.forked), else new interpreters.
    ctx = multiprocessing.get_context("spawn" if why_not() else "fork")
    workers = min(jobs, len(todo))
    warm: threading.Thread | None = None
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = [pool.submit(run_one, spec, str(out)) for spec in todo]
        for n, fut in enumerate(cf.as_completed(futures), 1):
            rows.append(fut.result())
            if progress:
                progress(_describe(rows[-1]))
            if warm is None and len(futures) - n < workers:
                # A core is idle from now on: import matplotlib for the figure there (0.3 s) instead
                # of after the last run.
                warm = threading.Thread(target=pyplot, daemon=True, name="import-matplotlib")
                warm.start()
    if warm is not None:
        warm.join()
    return rows


def _existing_row(out: Path, spec: RunSpec) -> dict[str, Any] | None:
    path = out / "runs" / spec.name / "summary.json"
    try:
        sweep = json.loads(path.read_text()).get("sweep")
    except (OSError, ValueError):
        return None
    if not sweep or sweep.get("spec") != json.loads(json.dumps(asdict(spec))):
        return None
    return sweep["row"]


def _describe(row: dict[str, Any]) -> str:
    h = row["onset_height"]
    return (f"{row['name']}: onset {'none' if h is None else f'{h:.3f} m'} "
            f"(predicted {row['predicted_onset_height']:.3f} m)")


def format_table(rows: list[dict[str, Any]]) -> str:
    def f(v: Any, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    lines = [f"{'latency':>8} {'rate':>5} {'k':>5} {'onset h':>8} {'pred h*':>8} {'exact':>7} {'ratio':>6} "
             f"{'f (Hz)':>7} {'pred f*':>8} {'exact':>6} {'online h':>8} {'td m/s':>7} {'fs':>3}"]
    for r in sorted(rows, key=lambda r: r["index"]):
        lines.append(f"{r['latency_ms']:>6g}ms {r['rate_hz']:>5g} {r['gain']:>5g} {f(r['onset_height'], '8.3f')} "
                     f"{r['predicted_onset_height']:>8.3f} {r['predicted_onset_height_exact']:>7.3f} "
                     f"{f(r['onset_ratio'], '6.2f')} {f(r['oscillation_hz'], '7.2f')} "
                     f"{r['predicted_oscillation_hz']:>8.2f} {r['predicted_oscillation_hz_exact']:>6.2f} "
                     f"{f(r['online_detection_height'], '8.3f')} {f(r.get('touchdown_speed'), '7.3f')} "
                     f"{r.get('failsafe_episodes', 0):>3}" + ("  HARD LANDING" if r.get("hard_landing") else ""))
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="rig experiment latency-sweep", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--latency", default="0,33,66,100,150", help="flow latencies to the controller (ms, comma list)")
    ap.add_argument("--rate", default="15", help="controller rates (Hz, comma list)")
    ap.add_argument("--gain", default="6", help="gains k of eq 25 (1/s, comma list)")
    ap.add_argument("--omega-star", default="0.1", help="set-points omega* (1/s, comma list); the experiment's 0.1")
    ap.add_argument("--runs", type=int, default=1, help="repetitions per point (seeds seed, seed + 1, ...)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel worker processes")
    ap.add_argument("--shard", type=parse_shard, default=(0, 1), metavar="I/N",
                    help="run only the runs with index %% N == I (0 <= I < N)")
    ap.add_argument("--h0", type=float, default=1.5, help="initial height (m)")
    ap.add_argument("--noise", type=float, default=0.02, help="oracle flow noise std (1/s); keep it > 0")
    ap.add_argument("--flow-hz", type=float, default=30.0, help="flow (and camera) rate (Hz)")
    ap.add_argument("--vision", action="store_true", help="flow.mode=vision (needs the vision estimator)")
    ap.add_argument("--duration", type=float, default=0.0, help="run length (s); 0 = until h is half the "
                    "predicted onset")
    ap.add_argument("--resume", action="store_true", help="keep runs already in DIR/runs with the same spec")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key of every run (repeatable)")
    return ap


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    if args.runs < 1:
        raise SystemExit("--runs must be >= 1")
    if args.vision:
        import importlib.util

        if importlib.util.find_spec("services.flow_estimator.vision_node") is None:
            raise SystemExit("--vision: services/flow_estimator/vision_node.py is not available yet")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    specs = build_specs(args)
    si, sn = args.shard
    mine = select_shard(specs, (si, sn))
    prog = Progress(len(mine))
    t0 = time.monotonic()
    rows = run_specs(mine, out, args.jobs, args.resume, prog.update)
    meta = {"experiment": "latency-sweep", "argv": list(argv), "shard": [si, sn], "total_runs": len(specs),
            "indices": [s.index for s in mine], "specs": [asdict(s) for s in specs],
            "wall_s": time.monotonic() - t0}
    write_outputs(out, rows, meta)
    print(format_table(rows))
    print(f"table: {out / 'sweep.csv'}\nfigure: {out / 'sweep.png'}")
    return 0


def merge_main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="rig experiment merge",
                                 description="Join latency-sweep shards (DIR/sweep.json each) into one table and "
                                 "figure; OUT/runs/NAME become links to the shards' run folders.")
    ap.add_argument("dirs", nargs="+", help="shard output folders")
    ap.add_argument("--out", required=True, help="merged output folder")
    args = ap.parse_args(argv)
    out = Path(args.out)
    rows, meta = merge(out, [Path(d) for d in args.dirs])
    print(format_table(rows))
    missing = meta["missing_indices"]
    if missing:
        print(f"warning: {len(missing)} of {meta['total_runs']} runs missing: {missing[:20]}", file=sys.stderr)
    print(f"table: {out / 'sweep.csv'}\nfigure: {out / 'sweep.png'}")
    return 0


def merge(out: Path, dirs: list[Path]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Join shard folders into OUT: rows by index (identical duplicates allowed), run folders linked."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "runs").mkdir(exist_ok=True)
    by_index: dict[int, dict[str, Any]] = {}
    specs: list[Any] | None = None
    for d in dirs:
        data = json.loads((d / "sweep.json").read_text())
        if specs is None:
            specs = data["meta"]["specs"]
        elif data["meta"]["specs"] != specs:
            raise SystemExit(f"{d}: not a shard of the same sweep (its run list differs)")
        for row in data["rows"]:
            old = by_index.get(row["index"])
            if old is not None and old != row:
                raise SystemExit(f"{d}: run {row['name']} differs from the one already merged")
            by_index[row["index"]] = row
            src = (d / row["dir"]).resolve()
            link = out / "runs" / row["name"]
            if src != link.resolve():
                if link.is_symlink() or link.exists():
                    link.unlink()
                link.symlink_to(os.path.relpath(src, link.parent), target_is_directory=True)
    rows = [by_index[i] for i in sorted(by_index)]
    total = len(specs or [])
    meta = {"experiment": "latency-sweep", "merged_from": [str(d) for d in dirs], "total_runs": total,
            "indices": sorted(by_index), "specs": specs or [],
            "missing_indices": [i for i in range(total) if i not in by_index]}
    write_outputs(out, rows, meta)
    return rows, meta
