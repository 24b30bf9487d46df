"""A test's command prefix (services.NAME.command): `python tests/runaway_wrapper.py TRIGGER` before
`python -m rig.supervise.runner NAME CONFIG [--standby]`. It runs the service as the runner would; once
the node has started (not in a standby), and once the file TRIGGER exists, a thread of the service that
the node started (so at its scheduling policy) runs a C loop that holds the interpreter lock and never
sleeps: a runaway, as a stuck native call would be."""

from __future__ import annotations

import os
import runpy
import sys
import threading
import time


def runaway() -> int:
    return sum(range(10**14))  # one C call: no sleep, no release of the interpreter lock


def main() -> None:
    trigger, rest = sys.argv[1], sys.argv[2:]
    if rest[1:3] != ["-m", "rig.supervise.runner"]:
        raise SystemExit(f"runaway_wrapper: expected `PYTHON -m rig.supervise.runner ...`, got {rest}")
    sys.argv = ["rig.supervise.runner", *rest[3:]]
    if "--standby" not in rest:
        from rig.runtime import node

        start = node.Node.start

        def started(self: node.Node) -> None:
            start(self)

            def wait_then_run_away() -> None:
                while not os.path.exists(trigger):
                    time.sleep(0.05)
                runaway()

            threading.Thread(target=wait_then_run_away, daemon=True, name="runaway").start()

        node.Node.start = started  # type: ignore[method-assign]
    runpy.run_module("rig.supervise.runner", run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
