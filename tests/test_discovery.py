"""rig.tools.discovery over real Zenoh sessions on loopback: the answers of every service in one query, one
service's answer with selector parameters, and the subscriber map; rig top's Monitor and the fuzzer ask
through it."""

from __future__ import annotations

import json
from typing import Any

import zenoh

from rig.config import defaults
from rig.runtime.transport import zenoh_config
from rig.tools.discovery import query_params, query_service, subscriber_map, subscriptions
from rig.tools.fuzz_campaign import subscribers
from rig.tools.fuzz_payloads import COMMAND_KEY
from tests.conftest import endpoint


def answer(service: str, subs: list[str]) -> Any:
    def on_query(q: zenoh.Query) -> None:
        body = {"service": service, "subscriptions": subs, "asked": str(q.selector.parameters)}
        q.reply(q.key_expr, json.dumps(body).encode())
    return on_query


def test_every_service_answers_one_query_and_the_maps_follow() -> None:
    cfg = defaults()
    cfg["zenoh"]["endpoint"] = endpoint()
    with zenoh.open(zenoh_config(cfg, listen=True)) as router, zenoh.open(zenoh_config(cfg, tool=True)) as tool:
        router.declare_queryable("rig/param/controller", answer("controller", ["rig/flow", COMMAND_KEY]))
        router.declare_queryable("rig/param/recorder", answer("recorder", ["rig/**"]))
        router.declare_queryable("rig/param/garbage", lambda q: q.reply(q.key_expr, b"not json"))
        got = query_params(tool, timeout=5.0)
        assert set(got) == {"controller", "recorder"}  # an answer that is not a node's is left out
        assert subscriber_map(got) == {"rig/flow": ["controller"], COMMAND_KEY: ["controller"],
                                       "rig/**": ["recorder"]}
        assert subscribers(got) == {COMMAND_KEY: ["controller", "recorder"], "rig/flow": ["controller"],
                                    "rig/**": ["recorder"]}  # the fuzzer's: commands reach every node
        assert subscriptions(got)["controller"] == ["rig/flow", COMMAND_KEY]
        one = query_service(tool, "controller", timeout=5.0, parameters="trace")
        assert one is not None and one["service"] == "controller" and one["asked"] == "trace"  # type: ignore[typeddict-item]
        assert query_service(tool, "nobody", timeout=0.5) is None
