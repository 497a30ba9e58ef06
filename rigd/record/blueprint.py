"""The default layout of a run in the Rerun viewer: speed, setpoint and duty plots, the 3D
tether with the arm, tip radius and verticality, the twin's lag, and the event log."""
from __future__ import annotations

import rerun.blueprint as rrb


def run_blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(name="speed (rad/s)", origin="/rig",
                                   contents=["/rig/speed_rad_s", "/rig/setpoint_rad_s"]),
                rrb.TimeSeriesView(name="duty", origin="/rig", contents=["/rig/duty"]),
                rrb.TextLogView(name="events", origin="/rig/events"),
            ),
            rrb.Vertical(
                rrb.Spatial3DView(name="tether", origin="/twin", contents=["/twin/tether", "/twin/tip", "/twin/node"]),
                rrb.TimeSeriesView(name="tip radius and verticality (m)", origin="/twin",
                                   contents=["/twin/tip_radius_m", "/twin/verticality_m", "/twin/node_radius_m"]),
                rrb.TimeSeriesView(name="twin lag behind the rig (s)", origin="/twin", contents=["/twin/lag_s"]),
            ),
        ),
        rrb.TimePanel(timeline="time"),       # seconds since run start (MCU clock)
        collapse_panels=True,
    )
