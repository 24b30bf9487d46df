"""The ground station's Rerun recording: always DIR/ground.rrd, plus a live viewer by ground.viewer."""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any
from urllib.parse import quote

import rerun as rr

from services.ground_station.blueprint import blueprint

APPLICATION_ID = "flowdeck-rig"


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
    sinks: list[Any] = [rr.FileSink(rrd_path)]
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
