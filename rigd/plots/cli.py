"""`rigd plot superposition|tip-path|curves|gallery RUN_DIR`: the thesis's pictures of a
recorded run as PNG (default: in the run folder), with the numbers behind them on stdout
(--json, SI); lengths and speeds drawn in --units (rigd.display_units, default cm,rad/s)."""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from rigd.config import ConfigError
from rigd.display_units import add_option as add_units_option
from rigd.display_units import chosen as chosen_units
from rigd.record.run_names import add_run_argument

RPM = 2 * math.pi / 60


def add_parser(sub) -> None:
    plot = sub.add_parser("plot", help="pictures of a recorded run (PNG)")
    psub = plot.add_subparsers(dest="plot_command", required=True)
    for name, what in (("superposition", "every tether shape of a window together, front and bottom view"),
                       ("tip-path", "the tip's path over a window, top and side view")):
        p = psub.add_parser(name, help=what)
        add_run_argument(p)                 # RUN_DIR: a path, a name or latest (rigd.record.run_names)
        p.add_argument("--from-s", type=float, help="window start, s since the run began")
        p.add_argument("--to-s", type=float, help="window end, s since the run began")
        p.add_argument("--speed", type=float, metavar="W",
                       help="the window: the hold segment at W rad/s (its settled last half)")
        p.add_argument("--rpm", action="store_true", help="--speed is in revolutions per minute")
        p.add_argument("--segment", metavar="NAME", help="the window: that hold segment (its settled last half), "
                                                         "e.g. where several holds share a speed; its path "
                                                         "(1.2#7), in a daemon session JOB/PATH (3/1.2#7)")
        p.add_argument("-o", "--output", help="PNG to write (default: RUN_DIR/<picture>.png)")
        p.add_argument("--json", action="store_true")
        add_units_option(p)
        p.set_defaults(func=cmd_shape_picture, picture=name)
    p = psub.add_parser("curves", help="verticality and tip radius against speed, per hold segment, "
                                       "over the twin's branch")
    add_run_argument(p)
    p.add_argument("-o", "--output", help="PNG to write (default: RUN_DIR/curves.png)")
    p.add_argument("--no-branch", action="store_true", help="leave out the twin's branch (it is traced: slow)")
    p.add_argument("--json", action="store_true")
    add_units_option(p)
    p.set_defaults(func=cmd_curves)
    p = psub.add_parser("gallery", help="the twin's shape at each hold segment, small multiples, with its "
                                        "speed, tip radius and verticality")
    add_run_argument(p)
    p.add_argument("-o", "--output", help="PNG to write (default: RUN_DIR/gallery.png)")
    p.add_argument("--json", action="store_true")
    add_units_option(p)
    p.set_defaults(func=cmd_gallery)


def _load(run_dir: str):
    from rigd.plots.run_data import RunData, RunDataError
    try:
        return RunData.load(run_dir)
    except RunDataError as exc:
        raise ConfigError(str(exc)) from None


def _window(run, args) -> tuple[float, float, str]:
    from rigd.plots.run_data import RunDataError
    from rigd.plots.curves import settled
    if args.speed is not None or args.segment is not None:
        if args.from_s is not None or args.to_s is not None:
            raise ConfigError(f"{'--speed' if args.speed is not None else '--segment'}: give either "
                              "--speed/--segment or --from-s/--to-s, not both")
        if args.speed is not None and not math.isfinite(args.speed):
            raise ConfigError(f"--speed {args.speed}: not a number")
        w_rad_s = (args.speed * RPM if args.rpm else args.speed) if args.speed is not None else 0.0
        try:
            hold = run.hold_at(w_rad_s, args.segment)
        except RunDataError as exc:
            raise ConfigError(str(exc)) from None
        if args.speed is not None and args.segment is not None:
            raise ConfigError("--segment: give either --speed or --segment, not both")
        t0, t1 = settled(hold)
        return t0, t1, hold.label + (": the last half of what ran, not settled" if hold.cut else ", settled half")
    if args.rpm:
        raise ConfigError("--rpm: only with --speed")
    t0 = 0.0 if args.from_s is None else args.from_s
    t1 = run.end_s if args.to_s is None else args.to_s
    if math.isnan(t0) or math.isnan(t1) or t1 <= t0:
        raise ConfigError(f"--from-s {t0:g} --to-s {t1:g}: the window needs from < to")
    return max(t0, 0.0), min(t1, run.end_s), ""


def cmd_shape_picture(args) -> int:
    from rigd.plots.figures import plot_superposition, plot_tip_path
    from rigd.plots.run_data import MEASURED_SHAPE, TWIN_SHAPE
    from rigd.plots.shapes import in_window
    from rigd.plots.output import check_output
    units = chosen_units(args)
    run = _load(args.run_dir)
    out = check_output(args.output or Path(args.run_dir) / f"{args.picture}.png", "-o", (".png",), [args.run_dir])
    t0, t1, what = _window(run, args)
    times, lines = in_window(*run.shapes(TWIN_SHAPE), t0, t1)
    if len(lines) == 0:
        have = run.shapes(TWIN_SHAPE)[0]
        span = f"the twin's shapes cover {have[0]:.2f} s to {have[-1]:.2f} s" if len(have) else \
            "the run has no twin shapes (recorded with --twin-preset none?)"
        asked = what or (f"{args.from_s if args.from_s is not None else 0:g} s to "
                         f"{args.to_s if args.to_s is not None else run.end_s:g} s")
        raise ConfigError(f"{args.run_dir}: no tether shapes in {asked} ({span})")
    if not what:            # a window by time: say what the data covers, not what was asked
        what = f"{times[0]:.2f} s to {times[-1]:.2f} s"
    title = f"{run.name}: {what}"
    result = {"run": str(run.path), "picture": str(out), "from_s": round(t0, 6), "to_s": round(t1, 6),
              "shapes": int(len(lines))}
    if args.picture == "superposition":
        measured = in_window(*run.shapes(MEASURED_SHAPE), t0, t1)[1]
        env = plot_superposition(lines, out, "superposition, " + title, measured if len(measured) else None, units)
        result["measured_shapes"] = int(len(measured))
        result["node"] = None if env.node is None else dict(zip(("arc_m", "radius_m", "height_m"), env.node))
        line = "node: " + ("none" if env.node is None else
                           f"{units.length_of(env.node[1]):.2f} {units.length} from the axis, "
                           f"{units.length_of(env.node[0]):.2f} {units.length} down the line")
    else:
        from rigd.plots.figures import orbit_caption
        twin_r = run.mean("/twin/tip_radius_m", t0, t1)
        tp = plot_tip_path(lines, out, "tip path, " + title, twin_r, units)
        result.update(path_radius_m=tp.radius_m, path_radius_spread_m=tp.radius_spread_m,
                      orbit_centre_m=list(tp.centre_m), orbit_radius_m=tp.orbit_radius_m,
                      radial_rms_m=tp.radial_rms_m, twin_tip_radius_m=twin_r, tip_height_m=tp.height_m)
        line = orbit_caption(tp, units)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"{out}: {len(lines)} shapes, {what}; {line}")
    return 0


def cmd_curves(args) -> int:
    from rigd.plots.curves import branch_for, hold_points, plot_curves
    from rigd.twin.reference import reference_points
    from rigd.plots.output import check_output
    units = chosen_units(args)
    run = _load(args.run_dir)
    out = check_output(args.output or Path(args.run_dir) / "curves.png", "-o", (".png",), [args.run_dir])
    points = hold_points(run)
    if not points:
        raise ConfigError(f"{args.run_dir}: the run has no hold segment that ran to its end, for the curves")
    if all(p["twin_tip_radius_m"] is None and p["measured_tip_radius_m"] is None for p in points):
        raise ConfigError(f"{args.run_dir}: the run recorded no tip radius (no twin: --twin-preset none?)")
    branch, reference = None, []
    twin_meta = run.meta.get("twin")
    if twin_meta:
        from rigd.config import TwinConfig
        try:
            cfg = TwinConfig.model_validate(twin_meta)
        except ValueError as exc:
            raise ConfigError(f"{run.path / 'run.json'}: field twin: not a twin configuration ({exc})") from None
        reference = reference_points(cfg, run.meta.get("twin_preset"))
        if not args.no_branch:
            branch = branch_for(cfg, points, reference)
    plot_curves(points, out, branch, reference, title=f"{run.name}: verticality and tip radius against speed",
                units=units)
    if args.json:
        print(json.dumps({"run": str(run.path), "picture": str(out), "holds": points,
                          "folds": branch["folds"] if branch else None, "reference": reference}, indent=2))
    else:
        print(f"{out}: {len(points)} hold segments" + (f", {len(branch['folds'])} folds on the twin's branch"
                                                         if branch else ""), file=sys.stdout)
    return 0


def cmd_gallery(args) -> int:
    from rigd.plots.gallery import gallery_data, plot_gallery
    from rigd.plots.output import check_output
    units = chosen_units(args)
    run = _load(args.run_dir)
    out = check_output(args.output or Path(args.run_dir) / "gallery.png", "-o", (".png",), [args.run_dir])
    if not run.holds():
        raise ConfigError(f"{args.run_dir}: the run has no hold segment, for the gallery")
    panels = gallery_data(run)
    if not panels:
        raise ConfigError(f"{args.run_dir}: no hold segment that ran to its end has a twin shape "
                          "(recorded with --twin-preset none?)")
    plot_gallery(panels, out, f"{run.name}: the twin's shape at each hold", units)
    if args.json:
        print(json.dumps({"run": str(run.path), "picture": str(out), "holds": [
            {k: v for k, v in p.items() if k != "profile_m"} | {"profile_m": p["profile_m"].tolist()}
            for p in panels]}, indent=2))
    else:
        print(f"{out}: {len(panels)} hold segments")
    return 0
