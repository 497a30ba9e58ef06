"""`rigd twin ...`: export, config, run and steady (a contract other tools call exactly so)."""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from dataclasses import asdict
from pathlib import Path

from rigd.config import ConfigError, TwinConfig
from rigd.twin.motion import ConstantSpeed, parse_profile


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", help="named tether preset (russell-anderson-1977, russell-anderson-1977-physical, "
                                    "spiderwire-58in)")
    p.add_argument("--config", metavar="FILE.toml", help="TOML over the preset (may set `preset`)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="SI override of one key, e.g. drag.cd=0.3 (repeatable)")
    p.add_argument("--accurate", action="store_true",
                   help="the preset's accurate setting (its [accurate] table: more links, a shorter step; "
                        "slower) instead of its live one")


def _load(args) -> TwinConfig:
    from rigd.twin.presets import load_twin_config
    return load_twin_config(args.preset, args.config, args.overrides, accurate=args.accurate)


def _floats(text: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one number")
    return values


MAX_OMEGA = 200.0      # rad/s: far past any rig (the thesis motor tops out near 48)


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return v


def add_parser(sub) -> None:
    twin = sub.add_parser("twin", help="the MuJoCo tether twin")
    tsub = twin.add_subparsers(dest="twin_command", required=True)

    p = tsub.add_parser("export", help="write the twin's MJCF")
    _add_config_args(p)
    p.add_argument("-o", "--output", help="file to write (default: stdout)")
    p.set_defaults(func=cmd_export)

    p = tsub.add_parser("config", help="print the resolved configuration in SI")
    _add_config_args(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_config)

    p = tsub.add_parser("steady", help="steady whirl at each speed, by time integration")
    _add_config_args(p)
    p.add_argument("--omega", type=_floats, required=True, metavar="W1,W2,...", help="rad/s")
    p.add_argument("--approach", choices=["up", "down"], default="up",
                   help="up: spin up from rest; down: come down from --from-omega")
    p.add_argument("--from-omega", type=float, help="start speed for --approach down (default 2x)")
    p.add_argument("--spinup-s", type=float, default=10.0, help="s, smooth spin-up from rest (default 10)")
    p.add_argument("--ramp-s", type=float, default=20.0, help="down: ramp time to the target, s (default 20)")
    p.add_argument("--tolerance", type=float, default=1e-3,
                   help="steadiness: peak-to-peak over the window, fraction of tether length")
    p.add_argument("--window-s", type=float, default=3.0, help="s, the steadiness window (default 3)")
    p.add_argument("--max-time-s", type=float, default=300.0, help="s of simulated time at most (default 300)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_steady)

    p = tsub.add_parser("branch", help="steady whirl solved directly, traced through the folds")
    _add_config_args(p)
    p.add_argument("--omega", type=_omega_range, required=True, metavar="START:STOP", help="rad/s")
    p.add_argument("--ds", type=_ds, default=0.12, help="largest continuation step (default 0.12, at most 2)")
    p.add_argument("--png", metavar="FILE", help="picture: tip radius against speed, unstable dashed, folds marked")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_branch)

    p = tsub.add_parser("invert", help="the speed(s) that give a shape (verticality or tip radius), their "
                                       "stability, and the path to reach each")
    _add_config_args(p)
    shape = p.add_mutually_exclusive_group(required=True)
    shape.add_argument("--verticality", metavar="LENGTH", help='with its unit: "60 cm", "24 in", "0.6 m"')
    shape.add_argument("--tip-radius", metavar="LENGTH", help='with its unit: "21 cm", "8 in", "0.21 m"')
    p.add_argument("--branch", choices=["auto", "wide", "narrow"], default="auto",
                   help="which whirl where the line has a jump (auto: the stable one at the lowest speed)")
    p.add_argument("--max-speed", type=_positive, default=30.0, metavar="RAD_S",
                   help="the speed limit the speed and its path must keep, rad/s (default 30: control.max_speed_rad_s)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_invert)

    p = tsub.add_parser("converge", help="discretisation error of steady results: N, 2N, 4N links, "
                                         "observed order, Richardson extrapolation")
    _add_config_args(p)
    p.add_argument("--omega", type=_floats, required=True, metavar="W1,W2,...", help="rad/s")
    p.add_argument("--links", type=int, help="N (default: the configuration's)")
    p.add_argument("--branch", choices=["first", "narrow"], default="first",
                   help="first: where sweeping up from rest first meets the speed; narrow: the smallest "
                        "tip radius there (past the jump)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_converge)

    p = tsub.add_parser("stability", help="one speed's steady whirl and its stability, as configured and "
                                          "with each candidate change (the branch solver's eigenvalues)")
    _add_config_args(p)
    p.add_argument("--omega", type=_positive, required=True, metavar="W", help="rad/s")
    p.add_argument("--branch", choices=["first", "narrow"], default="narrow",
                   help="narrow (default): the smallest tip radius at that speed (past the jump); "
                        "first: where sweeping up from rest first meets it")
    p.add_argument("--candidate", action="append", default=[], metavar="'KEY=V [KEY=V ...]'",
                   help="SI overrides tried together, over the configuration (repeatable: one row each)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_stability)

    p = tsub.add_parser("experiment", help="Table A.1: the published experiment, ADAMS and the benchmark "
                                           "presets, with errors (markdown)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_experiment)

    p = tsub.add_parser("sweep", help="the steady branch for each value of a config key")
    _add_config_args(p)
    p.add_argument("--param", required=True, metavar="KEY=V1,V2,...", help="e.g. tow_radius=0.18,0.23,0.28")
    p.add_argument("--omega", type=_omega_range, required=True, metavar="START:STOP")
    p.add_argument("--workers", type=int, help="processes or Dask workers (default: all cores)")
    p.add_argument("--dask", metavar="ADDRESS|local", help="run on a Dask cluster (local: start one here)")
    p.add_argument("--csv", help="table: value, omega, tip radius, verticality, stable")
    p.add_argument("--png", help="plot of the curves (dashed: unstable)")
    p.add_argument("--record", metavar="FILE.rrd", help="the curves in Rerun")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_sweep)

    p = tsub.add_parser("stiffness-study", help="the jump's folds against joint (bushing) stiffness")
    _add_config_args(p)
    p.add_argument("--stiffness", required=True, metavar="K1,K2,...",
                   help="N m/rad at every joint, e.g. 0,5.73e-9,5.73e-5 (the thesis's 1e-7..1e-3 N mm/deg)")
    p.add_argument("--omega-stop", type=float, default=15.0,
                   help="rad/s; traced again to twice this while fewer than two folds show")
    p.add_argument("--omega-max", type=float, default=500.0, help="rad/s, the furthest a branch is traced")
    p.add_argument("--ds", type=_ds, default=0.12, help="largest continuation step at --omega-stop (at most 2)")
    p.add_argument("--no-stability", action="store_true", help="skip the eigenvalues (faster; no dashes)")
    p.add_argument("--png", help="plot: fold speeds against stiffness")
    p.add_argument("--branches", nargs="?", const="all", metavar="K1,K2,...",
                   help="with --png, overlay the branches too (all, or these stiffness values)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_stiffness_study)

    p = tsub.add_parser("fit", help="fit parameters to measured steady verticality/tip radius")
    _add_config_args(p)
    p.add_argument("--data", required=True, help="CSV (omega_rad_s, verticality_m and/or tip_radius_m), "
                                                 "or a run folder: its cameras' per-hold measurements (weighted "
                                                 "by their uncertainty; the run's twin preset unless --preset), "
                                                 "or its marks carrying verticality_m=...")
    p.add_argument("--param", action="append", required=True, metavar="KEY", help="e.g. drag.cd (repeatable)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_fit)

    p = tsub.add_parser("run", help="integrate the twin along an arm motion")
    _add_config_args(p)
    motion = p.add_mutually_exclusive_group(required=True)
    motion.add_argument("--omega", type=float, help="constant speed, rad/s (smooth spin-up)")
    motion.add_argument("--profile", help="const:W[:SPINUP] | ramp:T=W,... | adams-angle:X0,H0,X1,H1 "
                                          "| adams-speed:X0,H0,X1,H1")
    p.add_argument("--spinup-s", type=float, default=5.0, help="spin-up time with --omega, s (default 5)")
    p.add_argument("--duration", type=float, required=True, help="simulated seconds")
    p.add_argument("--csv", help="write every sample (one per 10 physics steps)")
    p.add_argument("--record", metavar="FILE.rrd", help="write a Rerun recording")
    p.add_argument("--superposition", metavar="PNG", help="draw every shape of the window together (front, bottom view)")
    p.add_argument("--tip-path", metavar="PNG", help="draw the tip's path over the window (top, side view)")
    p.add_argument("--window-s", type=_range, metavar="START:STOP",
                   help="the pictures' window, simulated s (default: the last 2 s)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_run)


def _range(text: str) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:STOP, got {text!r}") from None
    if not 0 <= a < b:
        raise argparse.ArgumentTypeError(f"need 0 <= START < STOP, got {text!r}")
    return a, b


def _omega_range(text: str) -> tuple[float, float]:
    a, b = _range(text)
    if b > MAX_OMEGA:
        raise argparse.ArgumentTypeError(f"STOP above {MAX_OMEGA:g} rad/s, got {text!r}")
    return a, b


MAX_DS = 2.0           # continuation step: wider jumps over folds onto another branch


def _ds(text: str) -> float:
    v = _positive(text)
    if v > MAX_DS:
        raise argparse.ArgumentTypeError(f"at most {MAX_DS:g} (a larger step can jump to another branch), got {text!r}")
    return v


def cmd_branch(args) -> int:
    from rigd.twin.branch import MAX_POINTS, trace_branch, write_png
    if args.png:
        from rigd.plots.output import check_output
        check_output(args.png, "--png", (".png",))      # before any work
    cfg = _load(args)
    raw: list = []
    points, folds = trace_branch(cfg, *args.omega, ds=args.ds, raw=raw)
    stop = args.omega[1]
    # why it ended short: the point budget (a step past the end lands on it exactly)
    short = None
    if points[-1].omega_rad_s < stop - 1e-9:
        short = (f"the trace stopped at {points[-1].omega_rad_s:.3f} rad/s, short of {stop:g}: "
                 + (f"{MAX_POINTS} points is its limit (a larger --ds goes further)" if len(raw) >= MAX_POINTS
                    else "the corrector did not converge at the end"))
    if args.png:
        write_png(points, args.png, f"steady whirl, {args.preset or args.config or 'twin'}, "
                                    f"{args.omega[0]:g} to {stop:g} rad/s")
    if args.json:
        out = {"points": [{k: getattr(p, k) for k in ("omega_rad_s", "tip_radius_m", "verticality_m", "stable")}
                          for p in points], "folds": folds}
        print(json.dumps(out, indent=2))
        if short:
            print(f"rigd: {short}", file=sys.stderr)
        return 0
    _print_branch(points, short)
    if args.png:
        print(f"picture: {args.png}")
    return 0


BRANCH_ROWS = 30           # table rows at most, besides the folds and stability changes


def _print_branch(points, short: str | None) -> None:
    from rigd.twin.branch import fold_jumps, stability_runs
    folds = {f.index: f for f in fold_jumps(points)}
    changes = {i for i in range(1, len(points)) if points[i].stable != points[i - 1].stable}
    every = max(1, math.ceil(len(points) / BRANCH_ROWS))
    rows = sorted(set(range(0, len(points), every)) | {len(points) - 1} | set(folds) | changes)
    shown = "all shown" if every == 1 else f"every {every}th shown, with each fold and change of stability; --json: all"
    print(f"steady whirl from {points[0].omega_rad_s:.3f} to {points[-1].omega_rad_s:.3f} rad/s: "
          f"{len(points)} points along the branch ({shown})")
    print(f"{'omega rad/s':>12} {'tip radius m':>13} {'verticality m':>14} {'stable':>7}")
    for i in rows:
        p = points[i]
        notes = [f"{folds[i].kind} fold"] if i in folds else []
        if i in changes:
            notes.append("stable again" if p.stable else "loses stability")
        note = f"  <- {', '.join(notes)}" if notes else ""
        print(f"{p.omega_rad_s:12.3f} {p.tip_radius_m:13.4f} {p.verticality_m:14.4f} "
              f"{'yes' if p.stable else 'NO':>7}{note}")
    if not folds:
        print("no fold: one steady whirl at each speed, no jump")
    for f in folds.values():
        way = "sweeping up past it" if f.kind == "upper" else "sweeping down past it"
        to = (f"jumps to tip radius {f.to_tip_radius_m:.4f} m" if f.to_tip_radius_m is not None
              else "jumps to a branch beyond the speeds traced")
        print(f"{f.kind} fold (turning point) at {f.omega_rad_s:.4f} rad/s, tip radius {f.tip_radius_m:.4f} m: "
              f"{way} the whirl {to}")
    print("stability along the branch: " + ", ".join(
        f"{'stable' if st else 'UNSTABLE'} {a:.3f} -> {b:.3f} rad/s" for st, a, b in stability_runs(points)))
    print(short or f"traced to {points[-1].omega_rad_s:.3f} rad/s, as asked")


def _length_arg(flag: str, text: str) -> float:
    from rigd.schedule.model import UnitError, parse_length
    try:
        v = parse_length(text.strip())
    except UnitError as exc:
        raise ConfigError(f"{flag} {text}: {exc}") from None
    if not (math.isfinite(v) and 0 < v <= 100):
        raise ConfigError(f"{flag} {text}: a length above 0, at most 100 m")
    return v


def cmd_invert(args) -> int:
    from rigd.twin.invert import BranchMap, ShapeError, ceiling_for, check_path, choose, inversion_report, plan_path
    quantity, flag, text = (("verticality", "--verticality", args.verticality) if args.verticality is not None
                            else ("tip_radius", "--tip-radius", args.tip_radius))
    target = _length_arg(flag, text)
    if args.max_speed > MAX_OMEGA:
        raise ConfigError(f"--max-speed {args.max_speed:g}: at most {MAX_OMEGA:g} rad/s")
    cfg = _load(args)
    name = args.preset or (Path(args.config).name if args.config else None)
    bmap = BranchMap(cfg, ceiling_for(args.max_speed))
    report = inversion_report(bmap, quantity, target, args.max_speed, name)
    try:                                   # the one a schedule would hold, or why none
        chosen = choose(bmap.invert(quantity, target), args.branch, bmap, quantity, target, args.max_speed, name,
                        auto_words="--branch auto")
        chosen.path = plan_path(chosen, bmap, 0.0, limit=args.max_speed)
        check_path(chosen, args.max_speed, quantity, target, bmap, name)
    except ShapeError as exc:
        if args.json:                      # the report still, with why none is held (the line as well)
            print(json.dumps(report | {"chosen_rad_s": None, "branch_asked": args.branch,
                                       "refused": f"{flag} {text}: {exc}"}, indent=2))
        raise ConfigError(f"{flag} {text}: {exc}") from None
    report["chosen_rad_s"] = chosen.omega_rad_s
    report["branch_asked"] = args.branch
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    words = quantity.replace("_", " ")
    band = report["band_rad_s"]
    print(f"{words} {target:.4g} m on {name}: {len(report['solutions'])} steady whirl(s) up to "
          f"{bmap.ceiling:g} rad/s" + (f"; the jump's hysteresis band {band[0]:.3f}-{band[1]:.3f} rad/s"
                                       if band else "; no jump (one steady whirl at each speed)"))
    for s in report["solutions"]:
        mark = "  <- chosen" if s["omega_rad_s"] == chosen.omega_rad_s else ""
        state = "stable" if s["stable"] else "UNSTABLE"
        limit = "" if s["within_limit"] else f", above the limit {args.max_speed:g} rad/s"
        print(f"  {s['omega_rad_s']:8.4f} rad/s  {s['branch']} branch{' (in the band)' if s['in_band'] else ''}, "
              f"{state} (growth rate {s['growth_rate_1_s']:+.3g} 1/s){limit}; tip radius {s['tip_radius_m']:.4f} m, "
              f"verticality {s['verticality_m']:.4f} m{mark}")
        if s["stable"] and s["within_limit"]:
            steps = " -> ".join(["0"] + [f"{w['speed_rad_s']:.3f}" + (f" (hold {w['dwell_s']:g} s)" if w["dwell_s"]
                                                                       else "") for w in s["path"]])
            why = "; ".join(w["why"] for w in s["path"])
            past = "" if s["path_within_limit"] else " (past the speed limit: refused)"
            print(f"      path from rest (rad/s): {steps}: {why}{past}")
    print(bmap.reachable_text(quantity, args.max_speed, name, target))
    return 0


def cmd_converge(args) -> int:
    from rigd.twin.convergence import converge
    bad = [w for w in args.omega if not (math.isfinite(w) and 0 < w <= MAX_OMEGA)]
    if bad:
        raise ConfigError(f"--omega {bad[0]:g}: speeds are above 0, at most {MAX_OMEGA:g} rad/s")
    if args.links is not None and not 1 <= args.links <= 50:
        raise ConfigError(f"--links {args.links}: 1 to 50 (4N links are solved too)")
    cfg = _load(args)
    if args.links is None and cfg.tether.links > 50:      # the configuration's own N, e.g. --accurate's
        raise ConfigError(f"rigd twin converge: the configuration has {cfg.tether.links} links, so 4N = "
                          f"{4 * cfg.tether.links} would be solved (minutes to hours of work); give --links N (1 to 50)")
    results = converge(cfg, args.omega, args.links, args.branch)
    if args.json:
        print(json.dumps([asdict(c) for c in results], indent=2))
        return 0
    n = results[0].links
    print(f"{'omega rad/s':>12} " + " ".join(f"{f'Rd@{k} m':>11}" for k in n)
          + f" {'order':>6} {'Rd@inf m':>11} {f'error@{n[0]}':>11}")
    for c in results:
        order = f"{c.order:6.2f}" if c.order is not None else f"{'-':>6}"
        print(f"{c.omega_rad_s:12.4f} " + " ".join(f"{r:11.6f}" for r in c.tip_radius_m)
              + f" {order} {c.tip_radius_extrapolated_m:11.6f} {c.tip_radius_error_m:+11.2e}")
    return 0


def cmd_stability(args) -> int:
    from rigd.twin.stability import candidates, split_candidate
    if args.omega > MAX_OMEGA:
        raise ConfigError(f"--omega {args.omega:g}: above {MAX_OMEGA:g} rad/s")
    cfg = _load(args)
    changes = [split_candidate(c) for c in args.candidate]
    if not all(changes):
        raise ConfigError("--candidate: empty (give KEY=VALUE, several separated by spaces)")
    rows = candidates(cfg, args.omega, changes, args.branch)
    if args.json:
        print(json.dumps([asdict(r) for r in rows], indent=2))
        return 0
    print(f"{args.branch} branch at {args.omega:g} rad/s")
    print(f"{'growth 1/s':>11} {'period s':>9} {'tip radius m':>13} {'verticality m':>14}  candidate")
    for r in rows:
        period = f"{r.mode_period_s:.3f}" if r.mode_period_s is not None else "-"
        print(f"{r.growth_rate_1_s:+11.4f} {period:>9} {r.tip_radius_m:13.5f} {r.verticality_m:14.5f}  "
              f"{r.candidate}{'' if r.stable else '  (unstable)'}"
              f"{'  (the only steady whirl at this speed)' if args.branch == 'narrow' and r.solutions == 1 else ''}")
    return 0


def cmd_experiment(args) -> int:
    from rigd.twin.experiment import experiment_table, markdown
    rows = experiment_table()
    if args.json:
        print(json.dumps([asdict(r) for r in rows], indent=2))
    else:
        print(markdown(rows))
    return 0


def cmd_sweep(args) -> int:
    from rigd.twin.sweep import sweep, write_png, write_rerun
    cfg = _load(args)
    key, _, vals = args.param.partition("=")
    try:
        values = [float(v) for v in vals.split(",") if v.strip()]
        assert key and values
    except (ValueError, AssertionError):
        raise ConfigError(f"--param {args.param}: expected KEY=V1,V2,...") from None
    from rigd.plots.output import check_output
    for flag, path, kinds in (("--csv", args.csv, ()), ("--png", args.png, (".png",)),
                              ("--record", args.record, (".rrd",))):
        if path:
            check_output(path, flag, kinds)       # before any work: a bad path costs no sweep
    results = sweep(cfg, key, values, *args.omega, workers=args.workers, dask=args.dask)
    if args.csv:
        with open(args.csv, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow([key, "omega_rad_s", "tip_radius_m", "verticality_m", "stable"])
            for r in results:
                for p in r["points"]:
                    w.writerow([r["value"], p["omega_rad_s"], p["tip_radius_m"], p["verticality_m"], p["stable"]])
    if args.png:
        write_png(results, key, args.png)
    if args.record:
        write_rerun(results, key, args.record)
    if args.json:
        print(json.dumps(results))
        return 0
    _print_sweep(key, results, args.omega)
    for what, path in (("table", args.csv), ("picture", args.png), ("recording", args.record)):
        if path:
            print(f"{what}: {path}")
    return 0


def _print_sweep(key: str, results: list[dict], omega: tuple[float, float]) -> None:
    """One row per value: its folds (where the whirl jumps) and where it is unstable."""
    from rigd.twin.branch import fold_jumps, stability_runs

    def fold(f):
        return f"{f.omega_rad_s:8.3f} {f.tip_radius_m:9.4f}" if f else f"{'-':>8} {'-':>9}"
    width = max(len(key), 10)
    print(f"steady branch for each {key}, {omega[0]:g} to {omega[1]:g} rad/s (--json: every point)")
    print(f"{key:>{width}} {'points':>6} {'to rad/s':>8} {'upper fold':>18} {'lower fold':>18}  unstable")
    print(f"{'':>{width}} {'':>6} {'':>8} {'rad/s':>8} {'tip m':>9} {'rad/s':>8} {'tip m':>9}")
    for r in results:
        pts = r["points"]
        folds = fold_jumps(pts)
        upper = next((f for f in folds if f.kind == "upper"), None)
        lower = next((f for f in folds if f.kind == "lower"), None)
        unstable = ", ".join(f"{min(a, b):.3f}-{max(a, b):.3f}" for st, a, b in stability_runs(pts) if not st)
        extra = f"  ({len(folds)} folds)" if len(folds) > 2 else ""
        print(f"{r['value']:>{width}g} {len(pts):6d} {pts[-1]['omega_rad_s']:8.3f} {fold(upper)} {fold(lower)}  "
              f"{unstable + ' rad/s' if unstable else 'none'}{extra}")
    print("upper fold: where, sweeping up, the whirl jumps to another branch; lower fold: where, sweeping "
          "down, it jumps back; -: no fold")


def _value_list(flag: str, text: str) -> list[float]:
    try:
        return _floats(text)
    except argparse.ArgumentTypeError as exc:
        raise ConfigError(f"{flag} {text}: {exc}") from None


def cmd_stiffness_study(args) -> int:
    import math
    from rigd.twin.study import N_MM_PER_DEG, stiffness_study, write_png
    values = _value_list("--stiffness", args.stiffness)
    bad = [v for v in values if not math.isfinite(v) or v < 0]
    if bad:
        raise ConfigError(f"--stiffness {args.stiffness}: values must be finite and >= 0 (N m/rad)")
    if not 0 < args.omega_stop <= args.omega_max:
        raise ConfigError(f"--omega-stop {args.omega_stop:g} / --omega-max {args.omega_max:g}: "
                          "need 0 < omega-stop <= omega-max")
    if args.ds <= 0:
        raise ConfigError(f"--ds {args.ds:g}: must be > 0")
    overlay = None
    if args.branches not in (None, "all"):
        overlay = _value_list("--branches", args.branches)
    if args.branches is not None and not args.png:
        raise ConfigError("--branches: only with --png")
    cfg = _load(args)
    if cfg.tether.bending_stiffness > 0:
        print(f"rigd: the line's own EI adds {cfg.tether.bending_stiffness / cfg.link_length:.3g} N m/rad "
              "between links (tether.bending_stiffness); k is the bushings' on top", file=sys.stderr)
    results = stiffness_study(cfg, values, keep_points=bool(args.png and args.branches),
                              omega_stop=args.omega_stop, omega_max=args.omega_max, ds=args.ds,
                              stability=not args.no_stability)
    if args.png:
        write_png(results, args.png, f"{args.preset or args.config}: folds against joint stiffness",
                  overlay=overlay)
    if args.json:
        print(json.dumps([r.summary() for r in results], indent=2))
        return 0
    print(f"{'k N m/rad':>10} {'N mm/deg':>9} {'upper fold':>18} {'lower fold':>18} {'width':>7} "
          f"{'traced to':>9}  middle")
    print(f"{'':>10} {'':>9} {'rad/s':>8} {'tip m':>9} {'rad/s':>8} {'tip m':>9} {'rad/s':>7} {'rad/s':>9}")
    for r in results:
        head = f"{r.stiffness:10.3g} {r.stiffness / N_MM_PER_DEG:9.3g}"
        up = f"{r.upper.omega_rad_s:8.3f} {r.upper.tip_radius_m:9.4f}" if r.upper else f"{'no fold':>18}"
        low = f"{r.lower.omega_rad_s:8.3f} {r.lower.tip_radius_m:9.4f}" if r.lower else f"{'no fold' if not r.upper else 'beyond':>18}"
        width = f"{r.upper.omega_rad_s - r.lower.omega_rad_s:7.3f}" if r.upper and r.lower else f"{'-':>7}"
        middle = {True: "unstable", False: "NOT all unstable", None: "-"}[r.middle_unstable]
        print(f"{head} {up} {low} {width} {r.omega_stop:9.1f}  {middle}" + (f"  ({r.note})" if r.note else ""))
    return 0


def cmd_fit(args) -> int:
    from rigd.twin.fit import fit, read_data
    if not Path(args.data).exists():
        raise ConfigError(f"--data {args.data}: no such file or folder")
    repeated = sorted({k for k in args.param if args.param.count(k) > 1})
    if repeated:
        raise ConfigError(f"--param {repeated[0]}: given twice")
    if Path(args.data).is_dir() and not args.preset and not args.config:
        try:                               # a run folder: the twin it ran with, unless told otherwise
            meta = json.loads((Path(args.data) / "run.json").read_text())
            args.preset = meta.get("twin_preset")
            args.accurate = args.accurate or meta.get("twin_accurate") is True
        except (OSError, ValueError, AttributeError):
            pass
    cfg = _load(args)
    data = read_data(Path(args.data))
    result = fit(cfg, data, args.param)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for k, v in result["params"].items():
            print(f"{k} = {v['estimate']:.6g}  (95 % CI {v['ci95'][0]:.6g} .. {v['ci95'][1]:.6g})")
        print(f"rms residual {result['rms_residual_m']:.4g} m over {result['points']} points")
    return 0


def cmd_export(args) -> int:
    from rigd.twin.mjcf import build_mjcf
    xml = build_mjcf(_load(args), for_export=True)     # with an arm actuator and a camera for MuJoCo's viewer
    if args.output:
        Path(args.output).write_text(xml)
    else:
        sys.stdout.write(xml + "\n")
    return 0


def cmd_config(args) -> int:
    cfg = _load(args)
    if args.json:
        print(json.dumps(cfg.model_dump(), indent=2))
    else:
        for key, value in _dotted(cfg.model_dump()):
            print(f"{key} = {json.dumps(value)}")
    return 0


def _dotted(d: dict, prefix: str = ""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _dotted(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def cmd_steady(args) -> int:
    from rigd.twin.steady import SteadySettings, steady_points
    bad = [w for w in args.omega if not (math.isfinite(w) and 0 <= w <= MAX_OMEGA)]
    if bad:
        raise ConfigError(f"--omega {bad[0]:g}: speeds are 0 to {MAX_OMEGA:g} rad/s")
    for flag, v in (("--spinup-s", args.spinup_s), ("--ramp-s", args.ramp_s), ("--window-s", args.window_s),
                    ("--tolerance", args.tolerance), ("--max-time-s", args.max_time_s)):
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"{flag} {v:g}: must be > 0")
    if args.max_time_s < args.spinup_s + args.window_s:
        raise ConfigError(f"--max-time-s {args.max_time_s:g}: shorter than the spin-up and one window "
                          f"({args.spinup_s + args.window_s:g} s)")
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers {args.workers}: at least 1")
    cfg = _load(args)
    settings = SteadySettings(approach=args.approach, spinup_s=args.spinup_s, from_omega=args.from_omega,
                              ramp_s=args.ramp_s, window_s=args.window_s, tolerance=args.tolerance,
                              max_time_s=args.max_time_s)
    points = steady_points(cfg, args.omega, settings, args.workers)
    if args.json:
        print(json.dumps([asdict(p) for p in points], indent=2))
    else:
        print(f"{'omega rad/s':>12} {'tip radius m':>13} {'verticality m':>14} {'settled':>8} {'sim s':>7}")
        for p in points:
            print(f"{p.omega_rad_s:12.4f} {p.tip_radius_m:13.5f} {p.verticality_m:14.5f} "
                  f"{str(p.settled):>8} {p.sim_s:7.1f}")
    return 0


CSV_COLUMNS = ["time_s", "arm_angle_rad", "omega_rad_s", "tip_radius_m", "verticality_m",
               "tip_x_m", "tip_y_m", "tip_z_m", "load_torque_Nm"]


def _twin_pictures(args, shapes: list, window: tuple[float, float], tip_radius_m: float) -> dict:
    import numpy as np
    from rigd.plots.figures import plot_superposition, plot_tip_path
    lines = np.asarray(shapes)
    if len(lines) == 0:
        raise ConfigError(f"--window-s {window[0]:g}:{window[1]:g}: no sample in it (samples come every 10 ms)")
    what = f"twin run, {window[0]:g} s to {window[1]:g} s"
    out = {"window_s": list(window), "shapes": len(lines)}
    if args.superposition:
        env = plot_superposition(lines, args.superposition, "superposition, " + what)
        out["node"] = None if env.node is None else dict(zip(("arc_m", "radius_m", "height_m"), env.node))
    if args.tip_path:
        tp = plot_tip_path(lines, args.tip_path, "tip path, " + what, tip_radius_m)
        out["path_radius_m"] = tp.radius_m
    return out


def cmd_run(args) -> int:
    from rigd.twin.engine import Twin
    cfg = _load(args)
    try:
        motion = parse_profile(args.profile) if args.profile else ConstantSpeed(args.omega, args.spinup_s)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise ConfigError(f"--duration {args.duration}: must be > 0")
    if args.omega is not None and not (math.isfinite(args.omega) and abs(args.omega) <= MAX_OMEGA):
        raise ConfigError(f"--omega {args.omega}: speeds are -{MAX_OMEGA:g} to {MAX_OMEGA:g} rad/s")
    if not math.isfinite(args.spinup_s) or args.spinup_s < 0:
        raise ConfigError(f"--spinup-s {args.spinup_s}: must be >= 0")
    from rigd.plots.output import check_output
    for flag, path, kinds in (("--superposition", args.superposition, (".png",)), ("--tip-path", args.tip_path, (".png",)),
                              ("--csv", args.csv, ()), ("--record", args.record, (".rrd",))):
        if path:
            check_output(path, flag, kinds)       # before any work: nothing half-written on a bad path
    if args.window_s and not (args.superposition or args.tip_path):
        raise ConfigError("--window-s: only with --superposition or --tip-path")
    window = args.window_s or (max(args.duration - 2.0, 0.0), args.duration)
    window = (window[0], min(window[1], args.duration))
    if window[0] >= args.duration:
        raise ConfigError(f"--window-s {window[0]:g}:{window[1]:g}: starts after the run ends ({args.duration:g} s)")
    pictures = bool(args.superposition or args.tip_path)
    shapes: list = []
    twin = Twin(cfg)
    writer = stream = rec = None
    csv_file = open(args.csv, "w", newline="") if args.csv else None
    if csv_file:
        writer = csv.writer(csv_file)
        writer.writerow(CSV_COLUMNS)
    if args.record:
        from rigd.record.twin_stream import TwinStream, file_recording
        rec = file_recording(args.record)
        stream = TwinStream(rec)

    from rigd.progress import bar
    progress = bar(total=round(args.duration, 3), desc="twin run", unit="sim s")

    def sample(tw) -> None:
        progress.n = round(tw.time, 3)
        progress.refresh() if progress.n >= progress.total else progress.update(0)
        in_window = pictures and window[0] - 1e-9 <= tw.time <= window[1] + 1e-9
        if writer is None and stream is None and not in_window:
            return
        o = tw.observe()
        if in_window:
            shapes.append(o.polyline_m.copy())
        if writer is not None:
            writer.writerow([f"{o.time_s:.6f}", o.arm_angle_rad, o.omega_rad_s, o.tip_radius_m,
                             o.verticality_m, *o.tip_position_m, o.load_torque_Nm])
        if stream is not None:
            stream.add(o)

    t0 = time.perf_counter()
    try:
        twin.follow(motion, args.duration, sample)
    finally:
        progress.close()
        wall = time.perf_counter() - t0
        if csv_file:
            csv_file.close()
        if stream is not None:
            stream.flush()
            rec.flush()
    o = twin.observe()
    result = {"sim_s": round(twin.time, 9), "steps": int(round(twin.time / twin.dt)), "wall_s": wall,
              "tip_radius_m": o.tip_radius_m, "verticality_m": o.verticality_m,
              "omega_rad_s": o.omega_rad_s, "load_torque_Nm": o.load_torque_Nm}
    if pictures:
        result.update(_twin_pictures(args, shapes, window, o.tip_radius_m))
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(" ".join(f"{k}={v:.6g}" for k, v in result.items() if isinstance(v, (int, float))))
        for flag in ("superposition", "tip_path"):
            if getattr(args, flag):
                print(f"{getattr(args, flag)}: {result['shapes']} shapes, {window[0]:g} s to {window[1]:g} s")
    return 0
