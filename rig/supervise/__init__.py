"""Process supervision: `rig up`'s supervisor, the per-service runner, standbys and restarts, in-
process runs, hardware-in-the-loop checks, the Zenoh router and the missing-topic watch.
"""
