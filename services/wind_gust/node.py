"""wind-gust node: publishes the gust force (gust.py) on a timer; the vehicle plant adds it to Delta."""

from __future__ import annotations

from typing import Any

from protocol import frames
from protocol import messages as m
from protocol.schema_fields import from_config
from protocol.service_api import ServiceNode
from protocol.topics import DISTURBANCE_GUST
from services.wind_gust.gust import Gust, GustParams


def gust_params(cfg: dict[str, Any]) -> GustParams:
    return from_config(GustParams, cfg, seed=cfg["run"]["seed"] + 11)


def setup(node: ServiceNode) -> None:
    gust = Gust(gust_params(node.cfg))
    pub = node.publisher(DISTURBANCE_GUST)
    state = {"published": 0}

    def publish() -> None:
        fx, fy, fz = gust.at(node.elapsed())
        pub.publish(m.WrenchStamped(header=m.Header(stamp=node.stamp(), frame_id=frames.WORLD),
                                    wrench=m.Wrench(force=m.Vector3(x=fx, y=fy, z=fz))))
        state["published"] += 1

    node.timer("gust", publish)
    node.on_params(lambda: {"mode": gust.params.mode, "published": state["published"]})
