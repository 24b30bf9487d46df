"""Ground station: what the operator looks at. Logs the rig to Rerun (live viewer and DIR/ground.rrd)."""
