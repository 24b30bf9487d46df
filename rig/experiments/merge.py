"""merge: join latency-sweep shards into one table and figure (see rig.experiments.sweep)."""

from __future__ import annotations

from rig.experiments.sweep import merge_main


def main(argv: list[str]) -> int:
    return merge_main(argv)
