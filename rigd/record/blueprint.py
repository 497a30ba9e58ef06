"""The default layout of a run in the Rerun viewer: speed against setpoint (and the plant's
true speed in simulated runs), the speed error on a scale that shows it, duty, the event
log; in tabs, the 3D tether with the arm and the axis over a ground grid, and the
superposition of the last 2 s of shapes (front and bottom view, with the node; the tether's
ends there are the tip's path over those 2 s); tip radius and verticality against time and, in a tab beside them, against speed (a
point per hold); the twin's lag.

A run folder's recording opens **following** its data, as a live view (`serve_port`) does:
the time cursor rides the newest data the viewer has taken in and, once it has all of it,
stays on the recording's last time, the end of the run's last segment (a run's recording
ends there: the last hold's end for a schedule that ends on a hold, as the thesis staircase
does); the 3D views draw the tether there and every time-series view spans the whole
recording (`WHOLE_RUN`, not a window around the cursor). Clicking the time line pauses it.

Not paused: rerun 0.41's viewer puts a paused cursor where the data it had when the
blueprint arrived ended, and a file's blueprint comes before its data, so the web viewer
(which takes a file in over seconds to minutes) opened on t = 0: the line hanging at the
start, or no tether at all, and plots around 0. The blueprint cannot place the cursor
(TimePanel has no time field in 0.41), and a second blueprint sent at close (to carry the
whole run as the time selection) made the web viewer open on its welcome page, so the file
keeps one blueprint, sent when it is opened."""
from __future__ import annotations

import math

import rerun as rr
import rerun.blueprint as rrb
from rerun.blueprint.encodings import TextLogColumn, TimelineColumn

ERROR_RANGE_RAD_S = 0.2          # the error plot's y range, +-: ramps lag ~0.1, holds ~0.01; steps clip
GRID_SPACING_M = 0.1             # the ground grid's squares: the 3D view's scale
SUPERPOSITION_S = 2.0            # the superposition views show the shapes of the last 2 s
# every time-series view's x axis: the whole recording on the `time` timeline, whatever the cursor
WHOLE_RUN = rrb.VisibleTimeRange("time", start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
CURVES = "/curves"               # hold points against speed (rigd.record.hold_curves)
CURVE_X_PER_RAD_S = 10.0         # the curves view's x: 10 units per rad/s against y in cm
MEASURED_SHAPE = "/rig/shape/tether"   # a measured line, where a run records one
MEASURED_ROOT = "/rig/measured"        # camera-measured tip_radius_m, verticality_m (rigd.camera)
MEASURED_TIP = "/rig/measured/tip"     # the camera-measured tip, 3D, in the twin's frame


def camera_entity(name: str) -> str:
    """Where a camera's images and detections go: /camera/NAME/image(/tip, /line)."""
    return f"/camera/{name}"
# the rig's own line (spiderwire-58in): 9 in arm, 58 in line; used until a run's twin says otherwise
DEFAULT_TOW_RADIUS_M = 0.2286
DEFAULT_LINE_LENGTH_M = 1.4732


def ground_z(line_length_m: float) -> float:
    """The ground plane's height: a little below the line hanging straight down."""
    return -1.05 * line_length_m


def eye(tow_radius_m: float, line_length_m: float) -> rrb.EyeControls3D:
    """An orbital eye that frames the axis, the arm and the whole line, hanging or whirling
    out to the arm plus the line (z up; looking at the middle of the line's height)."""
    reach = tow_radius_m + line_length_m
    target = (0.0, 0.0, -0.45 * line_length_m)
    d = 1.7 * reach
    direction = (0.62, -0.72, 0.32)
    norm = math.sqrt(sum(c * c for c in direction))
    position = tuple(t + d * c / norm for t, c in zip(target, direction))
    return rrb.EyeControls3D(kind="Orbital", position=position, look_target=target, eye_up=(0.0, 0.0, 1.0))


def eye_below(tow_radius_m: float, line_length_m: float) -> rrb.EyeControls3D:
    """Straight up from under the line (the thesis's bottom view), far enough for the whirl."""
    reach = tow_radius_m + line_length_m
    return rrb.EyeControls3D(kind="Orbital", position=(0.0, -0.01 * reach, -1.05 * line_length_m - 2.2 * reach),
                             look_target=(0.0, 0.0, -0.5 * line_length_m), eye_up=(0.0, 1.0, 0.0))


def superposition_views(tow_radius_m: float, line_length_m: float) -> list[rrb.Spatial3DView]:
    """Every tether shape of the last SUPERPOSITION_S seconds drawn together (the visible time
    range runs from the cursor back), the twin's and a measured one: a front view and a
    bottom view, with the node. (Not /twin/tip: each of its values is a trail of the last
    6 s, which would show tips from before the window.)"""
    window = rrb.VisibleTimeRange("time", start=rrb.TimeRangeBoundary.cursor_relative(seconds=-SUPERPOSITION_S),
                                  end=rrb.TimeRangeBoundary.cursor_relative())
    contents = ["/twin/tether", "/twin/axis", "/twin/node", MEASURED_SHAPE]
    front = rrb.Spatial3DView(name=f"superposition, last {SUPERPOSITION_S:g} s (front)", origin="/twin",
                              contents=contents, time_ranges=[window],
                              eye_controls=rrb.EyeControls3D(
                                  kind="Orbital", look_target=(0.0, 0.0, -0.5 * line_length_m),
                                  position=(0.0, -2.2 * (tow_radius_m + line_length_m), -0.5 * line_length_m),
                                  eye_up=(0.0, 0.0, 1.0)))
    bottom = rrb.Spatial3DView(name=f"bottom view, last {SUPERPOSITION_S:g} s", origin="/twin",
                               contents=contents, time_ranges=[window], eye_controls=eye_below(tow_radius_m, line_length_m))
    return [front, bottom]


def run_blueprint(duration_s: float | None = None, live: bool = False,
                  tow_radius_m: float = DEFAULT_TOW_RADIUS_M,
                  line_length_m: float = DEFAULT_LINE_LENGTH_M, cameras: tuple[str, ...] = ()) -> rrb.Blueprint:
    """`duration_s`: the run's length on the `time` timeline, once known: the time selection
    spans it. `live`: a viewer attached to a running service (it follows the data, as a
    recorded run's viewer does; kept for the callers that say which they are). `cameras`:
    a tab per camera beside the tether, its images with the detection drawn over them."""
    selection = None
    if duration_s is not None and duration_s > 0:
        selection = rr.encodings.AbsoluteTimeRange(min=0, max=int(round(duration_s * 1e9)))
    speed = rrb.TimeSeriesView(
        name="speed (rad/s)", origin="/rig",
        contents=["/rig/speed_rad_s", "/rig/setpoint_rad_s", "/rig/true_speed_rad_s"], time_ranges=[WHOLE_RUN])
    error = rrb.TimeSeriesView(
        name="speed error (rad/s): measured and true minus setpoint", origin="/rig",
        contents=["/rig/speed_error_rad_s", "/rig/true_speed_error_rad_s"],
        axis_y=rrb.ScalarAxis(range=(-ERROR_RANGE_RAD_S, ERROR_RANGE_RAD_S), zoom_lock=False),
        time_ranges=[WHOLE_RUN])
    duty = rrb.TimeSeriesView(name="duty", origin="/rig", contents=["/rig/duty"], time_ranges=[WHOLE_RUN])
    events = rrb.TextLogView(
        name="events", origin="/rig/events",
        # the run's time and the text, nothing else: the entity path and level columns
        # (always /rig/events, always INFO) took the width the text needs
        columns=rrb.TextLogColumns(
            timeline_columns=[TimelineColumn("time", visible=True), TimelineColumn("wall", visible=False)],
            text_log_columns=[TextLogColumn("Body", visible=True), TextLogColumn("EntityPath", visible=False),
                              TextLogColumn("LogLevel", visible=False)]),
        format_options=rrb.TextLogFormat(monospace_body=False))
    tether = rrb.Spatial3DView(
        name="tether (grid 0.1 m)", origin="/twin",
        contents=["/twin/tether", "/twin/arm", "/twin/axis", "/twin/scale", "/twin/tip", "/twin/node", MEASURED_TIP],
        line_grid=rrb.LineGrid3D(visible=True, spacing=GRID_SPACING_M,
                                 # z = d for dot(n, P) - d = 0 (rerun's Plane3D)
                                 plane=rr.encodings.Plane3D((0.0, 0.0, 1.0), ground_z(line_length_m)),
                                 stroke_width=1.0, color=[120, 120, 120, 120]),
        eye_controls=eye(tow_radius_m, line_length_m))
    curves = rrb.Spatial2DView(
        name="curves against speed, per hold (x: rad/s, y: cm; Rd blue, h orange)", origin=CURVES)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(speed, error, duty, events, row_shares=[3, 2, 1.5, 2.5]),
            rrb.Vertical(
                rrb.Tabs(tether, *superposition_views(tow_radius_m, line_length_m),
                         *(rrb.Spatial2DView(name=f"camera {c} (tip yellow, line green)", origin=camera_entity(c))
                           for c in cameras), active_tab=0),
                rrb.Tabs(rrb.TimeSeriesView(name="tip radius and verticality (m): twin, and cameras' measured",
                                            origin="/twin",
                                            contents=["/twin/tip_radius_m", "/twin/verticality_m",
                                                      "/twin/node_radius_m", f"{MEASURED_ROOT}/tip_radius_m",
                                                      f"{MEASURED_ROOT}/verticality_m"],
                                            time_ranges=[WHOLE_RUN]),
                         curves, active_tab=0),
                rrb.TimeSeriesView(name="twin lag behind the rig (s)", origin="/twin", contents=["/twin/lag_s"],
                                   time_ranges=[WHOLE_RUN]),
                row_shares=[4, 2, 1],
            ),
        ),
        # seconds since run start (MCU clock); following, a recorded run and a live one alike:
        # the cursor ends on the run's last time (see the module's docstring)
        rrb.TimePanel(timeline="time", play_state="following", loop_mode="off", time_selection=selection),
        collapse_panels=True,
    )
