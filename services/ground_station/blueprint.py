"""The operator's layout, declared in one place: camera with tracks, 3D scene, time series, text logs."""

from __future__ import annotations

import rerun.blueprint as rrb

from services.ground_station import scene
from services.ground_station.timelines import SIM_TIME


def blueprint() -> rrb.Blueprint:
    camera = rrb.Spatial2DView(name="camera: tracks and flow", origin=scene.CAMERA)
    world = rrb.Spatial3DView(name="scene (world NED)", origin=scene.WORLD)
    series = [
        rrb.TimeSeriesView(name="h (m)", origin=scene.H),
        rrb.TimeSeriesView(name="w_z against omega* (1/s)", origin=scene.W_Z),
        rrb.TimeSeriesView(name="w_x, w_y (1/s)", origin=scene.W_XY),
        rrb.TimeSeriesView(name="u (N)", origin=scene.U),
        rrb.TimeSeriesView(name="deck height z_G (m, NED)", origin=scene.DECK_Z),
        rrb.TimeSeriesView(name="eq 34 position estimate vs truth (m)", origin=scene.POSITION),
    ]
    logs = rrb.Vertical(
        rrb.TextLogView(name="phase and alarms", origin=scene.PHASE),
        rrb.TextLogView(name="events", origin=scene.EVENTS),
        rrb.TextLogView(name="commands", origin=scene.COMMANDS),
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(camera, world, row_shares=[1, 1]),
            rrb.Grid(*series, grid_columns=2),
            logs,
            column_shares=[2, 3, 1.5],
        ),
        rrb.TimePanel(timeline=SIM_TIME),
        collapse_panels=False,
    )
