"""The ground station's Rerun recording: always DIR/ground.rrd, plus a live viewer by ground.viewer."""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any
from urllib.parse import quote

import rerun as rr

from services.ground_station.blueprint import blueprint

APPLICATION_ID = "flowdeck-rig"

# The RRD footer is a manifest of every chunk (random access for the viewer and the `rerun rrd` tools).
# To write it at the end, rerun's FileSink keeps each chunk's entry in memory for the whole run: a few
# kB per chunk, and the batcher makes one chunk per logged entity every 200 ms (~90 chunks/s here), so
# ~20 MB a minute in a real-time hover (docs/reliability.md, ground-station memory). Runs of at most
# FOOTER_MAX_S keep it (tens of MB at most); longer ones stream DIR/ground.rrd without it and stay
# flat. The file is complete either way; `rerun rrd optimize DIR/ground.rrd -o OUT.rrd` writes a
# compacted copy with a footer.
FOOTER_MAX_S = 120.0


def writes_footer(cfg: dict[str, Any]) -> bool:
    """Whether DIR/ground.rrd gets an RRD footer: only for runs of at most FOOTER_MAX_S (run.duration)."""
    return float(cfg["run"]["duration"]) <= FOOTER_MAX_S


def open_recording(cfg: dict[str, Any], rrd_path: Path) -> tuple[rr.RecordingStream, str]:
    """A recording stream with its sinks and the blueprint sent; returns it and where to watch it.

    spawn: start a native viewer (needs a display) listening on ground.grpc_port and stream to it.
    serve: host a gRPC server and a web viewer on 127.0.0.1 (headless machines; open the URL
    returned, or `rerun rerun+http://127.0.0.1:PORT/proxy`).
    none:  the file only.
    """
    g = cfg["ground"]
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
    rrd_path.parent.mkdir(parents=True, exist_ok=True)
    sinks: list[Any] = [rr.FileSink(rrd_path, write_footer=writes_footer(cfg))]
    where = str(rrd_path)
    if g["viewer"] == "serve":
        server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=int(g["grpc_port"]), server_memory_limit="25%")
        sinks.append(server)
        rr.serve_web_viewer(web_port=int(g["web_port"]), open_browser=False, connect_to=server.uri)
        where = f"http://127.0.0.1:{int(g['web_port'])}/?url={quote(server.uri, safe='')}"
    elif g["viewer"] == "spawn":
        port = int(g["grpc_port"])
        rr.spawn(port=port, connect=False, hide_welcome_screen=True)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{port}/proxy"))
        where = f"viewer on port {port}"
    rec.set_sinks(*sinks)
    rec.send_blueprint(blueprint())  # active and default, to every sink (late viewers of serve too)
    rec.send_recording_name(Path(cfg["run"]["out"] or ".").name or "rig")
    return rec, where
