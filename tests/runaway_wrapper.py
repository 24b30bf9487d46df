"""A test's command prefix (services.NAME.command): `python tests/runaway_wrapper.py TRIGGER` before
`python -m rig.supervise.runner NAME CONFIG [--standby]`. It runs the service as the runner would; once
the node has started (not in a standby), and once the file TRIGGER exists, a runaway begins, by what
the file says:
- native: a thread that the node started (so at its scheduling policy) runs a C loop that holds the
  interpreter lock and never sleeps, as a stuck native call would;
- python: a callback on the node's executor loops in Python for ever, as a service's bug would (the
  process's other threads still get the lock at each switch interval)."""

from __future__ import annotations

import os
import runpy
import sys
import threading
import time


def runaway() -> int:
    return sum(range(10**14))  # one C call: no sleep, no release of the interpreter lock


def python_runaway() -> None:
    n = 0
    while True:  # bytecode: the interpreter hands the lock to a waiting thread every switch interval
        n += 1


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
                with open(trigger) as f:
                    kind = f.read().strip()
                if kind == "python":
                    self.call_soon(python_runaway)
                else:
                    runaway()

            threading.Thread(target=wait_then_run_away, daemon=True, name="runaway").start()

        node.Node.start = started  # type: ignore[method-assign]
    runpy.run_module("rig.supervise.runner", run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
