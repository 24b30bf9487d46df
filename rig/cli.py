"""`rig`: run, command and inspect the optical-flow landing rig."""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path
from typing import Any

from rig.config import ConfigError, load


def add_config_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("config", nargs="?", help="TOML config (default: the embedded default scenario)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key; VALUE is a TOML value (repeatable)")


def resolve_config(args: argparse.Namespace, extra: list[str] | None = None) -> dict[str, Any]:
    sets = list(extra or []) + list(args.sets)
    return load(args.config, sets)


def default_out(tag: str) -> Path:
    return Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-{tag}"


def _link_sets(items: list[str], field: str) -> list[tuple[str, str, str, str]]:
    out = []
    for item in items:
        topic, sep, value = item.rpartition("=")
        if not sep or not topic:
            raise ConfigError(f"expected TOPIC=VALUE, got {item!r}")
        subscriber = "*"
        if "@" in topic:
            topic, subscriber = topic.split("@", 1)
        float(value)
        out.append((topic, subscriber, field, value))
    return out


def cmd_up(args: argparse.Namespace) -> int:
    from rig.runtime.logs import setup_logging
    from rig.supervise.supervisor import Supervisor

    setup_logging("supervisor")
    try:
        cfg = resolve_config(args)
        if args.duration is not None:
            cfg["run"]["duration"] = float(args.duration)
        if args.clock:
            cfg["run"]["clock"] = args.clock
        if args.seed is not None:
            cfg["run"]["seed"] = int(args.seed)
        if args.trace_steps:
            cfg["lockstep"]["trace"] = True
        from rig.supervise.hil import apply_without

        apply_without(cfg, [n for n in (args.without or "").split(",") if n])
        links: dict[tuple[str, str], dict[str, Any]] = {}
        for topic, sub, field, value in _link_sets(args.latency, "latency_ms") + _link_sets(args.rate, "rate_hz"):
            links.setdefault((topic, sub), {"topic": topic, "subscriber": sub})[field] = float(value)
        if links:
            from rig.config import set_key

            set_key(cfg, "links", cfg["links"] + list(links.values()))
        from rig.config import validate

        validate(cfg)
    except (ConfigError, ValueError) as exc:
        print(f"rig up: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out or cfg["run"]["out"] or default_out("up"))
    sup = Supervisor(cfg, out, in_process=args.in_process)

    def on_signal(signum: int, _frame: object) -> None:
        sup.stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    short = _short_of_space(cfg, out)
    if short:
        print(f"rig up: {short}", file=sys.stderr)
        return 1
    code = sup.run()
    from rig.record.summary import RECORDING_STOPPED, apply_verdict

    summary = apply_verdict(out / "summary.json", sup.summary)
    print(format_summary(summary))
    written = "not written (a full disk: it is above)" if sup.summary is not None else out / "summary.json"
    print(f"recording: {out / 'rig.mcap'}\nsummary:   {written}")
    found = summary["run"]["problems"]
    if code == 0 and found:
        landing = [p for p in found if not p.startswith(RECORDING_STOPPED)]
        return EXIT_HARD_LANDING if landing else EXIT_RECORDING_STOPPED
    return code


EXIT_HARD_LANDING = 3  # `rig up`: the run went to its end, but the landing failed: hard, or it left the deck again
EXIT_RECORDING_STOPPED = 4  # the run went to its end, the landing did not fail, but the recording stopped early
# (1: the run failed)


def _short_of_space(cfg: dict[str, Any], out: Path) -> str:
    """Why a run would start with too little space for its recording (run.min_free_mb), or ""."""
    from rig.record.disk_space import free_bytes
    from rig.services import needed

    need = float(cfg["run"]["min_free_mb"])
    if need <= 0 or not needed(cfg, "recorder"):
        return ""
    free = free_bytes(out) / 2**20
    if free >= need:
        return ""
    return (f"{free:.1f} MB free in the file system of {out}, and the recorder stops below "
            f"run.min_free_mb = {need:g} MB: "
            "free some space, record elsewhere (--out), or lower run.min_free_mb")


def format_summary(summary: dict[str, Any]) -> str:
    lines = []
    run = summary.get("run", {})
    lines.append(f"run: {'ok' if run.get('ok') else 'FAILED'} ({run.get('clock')}, stop: {run.get('stop_reason')})")
    for err in run.get("errors", []):
        lines.append(f"  error: {err}")
    for problem in run.get("problems", []):
        lines.append(f"  {problem.upper()}" if problem.startswith("hard landing") else f"  problem: {problem}")
    if "real_time_factor" in run:
        lines.append(f"  sim {run['sim_end_s']:.2f} s in {run['wall_s']:.2f} s wall "
                     f"(x{run['real_time_factor']:.1f} real time)")
    td = summary.get("touchdown")
    if td:
        lines.append(f"touchdown at {td['time_s']:.2f} s: relative vertical speed {td['vertical_speed']:.3f} m/s, "
                     f"lateral {td['lateral_speed']:.3f} m/s" + (" -- HARD LANDING" if td.get("hard") else ""))
    elif "touchdown" in summary:
        lines.append("touchdown: none")
    for ep in summary.get("failsafe", []):
        end = "still in it at the end" if ep.get("ended_in") is None else f"to {ep['ended_in']} at {ep['end_s']:.2f} s"
        lines.append(f"FAILSAFE at {ep['start_s']:.2f} s (h estimate {ep['height_estimate_m']:.2f} m, "
                     f"{ep['reason'] or 'no reason given'}), {end}")
    gc = summary.get("gain_condition")
    if gc:
        lines.append(f"gain condition eq 26: k = {gc['k']:.3g}, k_min = {gc['k_min']:.3g}, margin {gc['margin']:.3g}")
    lr = summary.get("landing")
    if lr and lr.get("decay_rate") is not None:
        lines.append(f"landing decay rate of h: {lr['decay_rate']:.4f} 1/s (alpha = {lr['alpha_predicted']:.4f})")
    pe = summary.get("position_estimate")
    if pe:
        lines.append(f"eq 34 estimate: max error {pe['max_error_m']:.4f} m")
    return "\n".join(lines)


def cmd_experiment(args: argparse.Namespace, rest: list[str]) -> int:
    from rig.experiments import run_experiment

    return run_experiment(args.name, rest)


def cmd_cmd(args: argparse.Namespace) -> int:
    from rig.tools.tools import send_command

    cfg = resolve_config(args)
    return send_command(cfg, args.command, args.args, timeout=args.timeout)


def cmd_echo(args: argparse.Namespace) -> int:
    from rig.tools.tools import echo

    cfg = resolve_config(args)
    return echo(cfg, args.topic, count=args.count, timeout=args.timeout)


def cmd_top(args: argparse.Namespace) -> int:
    from rig.tools.top import top

    cfg = resolve_config(args)
    return top(cfg, once=args.once, window=args.window, include_internal=args.all)


def cmd_view(args: argparse.Namespace) -> int:
    from rig.tools.view import view

    return view(Path(args.path), spawn=not args.no_spawn)


def cmd_replay(args: argparse.Namespace) -> int:
    from rig.record import replay

    mcap = Path(args.file)
    topics = [t for item in args.topics for t in item.split(",") if t]
    try:
        if not args.replace:
            cfg = resolve_config(args)
            n = replay.replay_into(cfg, mcap, topics or None, args.speed)
            print(f"replayed {n} messages into the rig at {cfg['zenoh']['endpoint']}")
            return 0 if n else 1
        from rig.config import defaults, parse_set, set_key, validate
        from rig.runtime.logs import setup_logging
        from rig.supervise.supervisor import Supervisor

        setup_logging("supervisor")
        services = [s for s in args.replace.split(",") if s]
        cfg = replay.overlay(defaults(), replay.recorded_config(mcap))
        for item in args.sets:
            set_key(cfg, *parse_set(item))
        validate(cfg)
        plan = replay.replace_plan(cfg, mcap, services, topics or None)
        out = Path(args.out or default_out("replay"))
        cfg = replay.replace_config(cfg, mcap, services, plan, out, speed=args.speed)
        validate(cfg)
    except (ConfigError, ValueError, FileNotFoundError) as exc:
        print(f"rig replay: {exc}", file=sys.stderr)
        return 2
    print(f"replaying {', '.join(plan)} into {', '.join(services)} ({cfg['run']['clock']})", flush=True)
    sup = Supervisor(cfg, out)

    def on_signal(signum: int, _frame: object) -> None:
        sup.stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    code = sup.run()
    print(f"recording: {out / 'rig.mcap'}")
    return code


def cmd_docs(args: argparse.Namespace) -> int:
    from rig.tools.docs import write_docs

    for path in write_docs(Path(args.root)):
        print(f"wrote {path}")
    return 0


def cmd_mcap(args: argparse.Namespace) -> int:
    from rig.record import rosbag2_metadata
    from rig.record.mcap_tools import recover

    if args.action == "recover":
        if args.output is None:
            print("rig mcap recover: give INPUT and OUTPUT", file=sys.stderr)
            return 2
        n = recover(Path(args.input), Path(args.output))
        print(f"recovered {n} messages into {args.output}")
        return 0
    if args.action == "bag":
        path = rosbag2_metadata.write(Path(args.input))
        if path is None:
            print(f"rig mcap bag: no rig*.mcap in {args.input}", file=sys.stderr)
            return 1
        print(f"wrote {path}")
        return 0
    return 2


def cmd_adapter(args: argparse.Namespace) -> int:
    from rig.adapters import run_adapter

    return run_adapter(args, resolve_config(args))


def cmd_router(args: argparse.Namespace) -> int:
    from rig.supervise.router import run_router

    return run_router(args.config, args.listen)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="rig", description=__doc__)
    sub = ap.add_subparsers(dest="verb", required=True)

    up = sub.add_parser("up", help="start the whole rig from one config and run the scenario",
                        epilog="exit status: 0 ok; 1 the run failed (a service, the start-up, too little free "
                               "space: run.min_free_mb); 2 a bad config; 3 a failed landing (hard, or the vehicle "
                               "left the deck again); 4 the recording stopped early (a full disk, a refused write) "
                               "while the rig flew on (summary.json: recording.complete false)")
    add_config_args(up)
    up.add_argument("--out", help="output folder (default: a new folder under runs/)")
    up.add_argument("--duration", type=float, help="run length in seconds (run.duration)")
    up.add_argument("--clock", choices=("lockstep", "realtime"), help="run.clock")
    up.add_argument("--seed", type=int, help="run.seed")
    up.add_argument("--without", metavar="SERVICE,...", help="leave services out (a hardware adapter "
                    "or another process provides their topics)")
    up.add_argument("--in-process", action="store_true", help="all services in one process over an "
                    "in-memory bus (tests, performance baseline)")
    up.add_argument("--trace-steps", action="store_true", help="lockstep: time every step's phases "
                    "(transit, work, acknowledgement) and write lockstep_profile.json (lockstep.trace)")
    up.add_argument("--latency", action="append", default=[], metavar="TOPIC[@SUB]=MS",
                    help="inject latency on a topic (repeatable)")
    up.add_argument("--rate", action="append", default=[], metavar="TOPIC[@SUB]=HZ",
                    help="rate-limit a topic, decimating (repeatable)")
    up.set_defaults(func=cmd_up)

    ex = sub.add_parser("experiment", help="run a named experiment (fig1, hover, ...); "
                        "`rig experiment NAME --help` for its options", add_help=False)
    ex.add_argument("name")
    ex.set_defaults(func=None)

    c = sub.add_parser("cmd", help="send an operator command: hover, land, abort, resume, "
                       "set KEY=VALUE, link TOPIC KEY=VALUE")
    # The config is an option here: a positional one would swallow the command (`rig cmd set k=8`).
    c.add_argument("--config", help="TOML config of the running rig (for zenoh.endpoint)")
    c.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. zenoh.endpoint (repeatable)")
    c.add_argument("command", choices=("hover", "land", "abort", "resume", "set", "link"))
    c.add_argument("args", nargs="*")
    c.add_argument("--timeout", type=float, default=3.0)
    c.set_defaults(func=cmd_cmd)

    e = sub.add_parser("echo", help="print decoded messages of a topic")
    e.add_argument("topic")
    add_config_args(e)
    e.add_argument("--count", type=int, default=0, help="stop after N messages (0 = never)")
    e.add_argument("--timeout", type=float, default=0.0, help="stop after S seconds (0 = never)")
    e.set_defaults(func=cmd_echo)

    t = sub.add_parser("top", help="live table of topics: rate, latency, drops, publisher, rejections")
    add_config_args(t)
    t.add_argument("--once", action="store_true", help="print one table after --window seconds and exit")
    t.add_argument("--window", type=float, default=2.0, help="measurement window (s)")
    t.add_argument("--all", action="store_true", help="include the runtime-internal lockstep topics")
    t.set_defaults(func=cmd_top)

    v = sub.add_parser("view", help="open a run (ground.rrd, or rig.mcap converted) in Rerun")
    v.add_argument("path", help="run folder, .rrd or .mcap")
    v.add_argument("--no-spawn", action="store_true", help="only convert if needed and print the .rrd path")
    v.set_defaults(func=cmd_view)

    rp = sub.add_parser("replay", help="re-publish a recording into a running rig, or into a new rig "
                        "that replaces a service (--replace)")
    rp.add_argument("file", help="rig.mcap of a recorded run")
    rp.add_argument("--config", help="TOML config of the running rig (without --replace)")
    rp.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key (of the recorded config with --replace)")
    rp.add_argument("--topics", action="append", default=[], metavar="TOPIC[,TOPIC]",
                    help="topics to replay (default: every data topic; with --replace: what the service consumes)")
    rp.add_argument("--speed", type=float, default=1.0, help="real-time replay speed factor")
    rp.add_argument("--replace", metavar="SERVICE[,SERVICE]", help="start a rig with only these services "
                    "(from the recorded config) fed by the recording")
    rp.add_argument("--out", help="output folder of the new rig (with --replace)")
    rp.set_defaults(func=cmd_replay)

    from rig.adapters import add_adapter_parsers

    add_adapter_parsers(sub, add_config_args, cmd_adapter)

    ro = sub.add_parser("router", help="run a Zenoh router (mode router) from the Python package: the rig's "
                        "zenohd for deployments across hosts (deploy/)")
    ro.add_argument("--config", help="Zenoh JSON5 config (deploy/zenoh/*.json5): TLS, users, access control")
    ro.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                    help="listen endpoint, e.g. tls/0.0.0.0:7447 (repeatable; default: the config's)")
    ro.set_defaults(func=cmd_router)

    d = sub.add_parser("docs", help="regenerate docs/protocol.md and docs/config.md")
    d.add_argument("--root", default=".")
    d.set_defaults(func=cmd_docs)

    mc = sub.add_parser("mcap", help="MCAP tools: recover a truncated recording (recover IN OUT); write a run "
                        "folder's rosbag2 metadata.yaml (bag RUN_DIR)")
    mc.add_argument("action", choices=("recover", "bag"))
    mc.add_argument("input")
    mc.add_argument("output", nargs="?")
    mc.set_defaults(func=cmd_mcap)
    return ap


def _exit_now(code: int) -> None:
    """End the program without the interpreter's teardown (a thousand modules, Rerun's runtime: 0.1-0.2 s
    of a short lockstep run's `rig up`). Only once the command has closed what it opened."""
    import logging
    import os

    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def main(argv: list[str] | None = None) -> int:
    program = argv is None  # the `rig` program, not a caller in Python
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = build_parser()
    if argv[:1] == ["experiment"]:
        if len(argv) < 2 or argv[1].startswith("-"):
            from rig.experiments import EXPERIMENTS

            print("usage: rig experiment NAME [options]\nexperiments: " + ", ".join(EXPERIMENTS))
            return 2
        return cmd_experiment(argparse.Namespace(name=argv[1]), argv[2:])
    args = ap.parse_args(argv)
    try:
        code = int(args.func(args) or 0)
        if program and args.verb == "up":  # the supervisor has stopped every service and written the summary
            _exit_now(code)
        return code
    except ConfigError as exc:
        print(f"rig {args.verb}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
