"""Vision flow accuracy benchmark: `rig experiment flow-accuracy` (rig/experiments/flow_accuracy.py)."""

from rig.experiments.flow_accuracy import main

if __name__ == "__main__":
    raise SystemExit(main())
