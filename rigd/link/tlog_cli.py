"""`rigd tlog FILE|RUN_DIR dump|csv|stats`: read a run's MAVLink telemetry log, and
`rigd-mavlogdump`, pymavlink's own mavlogdump.py with rigd's dialect registered.

Reading is pymavlink's (mavutil.mavlink_connection on the .tlog with the dialect
registered, rigd.link.tlog.register_with_pymavlink); nothing here parses frames.

Three clocks per message:
  timestamp       the tlog's stamp, s since the epoch (wall clock on a real rig; simulated
                  time anchored at the run's start in a --sim run, rigd.link.tlog)
  time_s          that stamp minus the first frame's
  device_time_s   the MCU's clock: a RIG_TELEMETRY's own time_us; any other message, the
                  latest telemetry's time_us plus the tlog time since it (empty before the
                  first telemetry)
A RUN_DIR means its link.tlog, after its archived segments (link.0001.tlog, ...) if any.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections import Counter
from pathlib import Path

HOST_SYSID = 255          # rigd's own frames (rigd.link.link.HOST_SYSID): sent, not received
TELEMETRY = "RIG_TELEMETRY"


def add_parser(sub) -> None:
    p = sub.add_parser("tlog", help="read a run's link.tlog: dump, CSV, stats",
                       description="Read a run's MAVLink telemetry log (every frame sent and received). "
                                   "pymavlink's own tools read it too: `rigd-mavlogdump FILE|RUN_DIR`.",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("path", metavar="FILE|RUN_DIR", help="a .tlog, or a run folder (its link.tlog)")
    tsub = p.add_subparsers(dest="tlog_command", required=True, metavar="{dump,csv,stats}")

    d = tsub.add_parser("dump", help="one line per message (time, device time, type, fields)",
                        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    _types(d)
    d.add_argument("--json", action="store_true", help="JSON lines, one object per message")
    d.set_defaults(func=cmd_dump)

    c = tsub.add_parser("csv", help="one row per message, a column per field, device-clock time",
                        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    _types(c)
    c.add_argument("-o", "--output", default="-", metavar="FILE|-", help="the CSV file; - for stdout")
    c.set_defaults(func=cmd_csv)

    s = tsub.add_parser("stats", help="message counts and rates, sequence and time gaps, bad frames",
                        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("--json", action="store_true", help="the figures as one JSON object")
    s.set_defaults(func=cmd_stats)


def _types(p) -> None:
    p.add_argument("--type", action="append", metavar="MSG", default=None,
                   help="only this message type (repeatable, or comma separated), e.g. RIG_TELEMETRY "
                        "(default: all)")


# ------------------------------------------------------------------ reading
def tlog_files(path: str | Path) -> list[Path]:
    from rigd.config import ConfigError
    p = Path(path)
    if p.is_dir():
        files = sorted(p.glob("link.[0-9]*.tlog")) + ([p / "link.tlog"] if (p / "link.tlog").exists() else [])
        if not files:
            raise ConfigError(f"{p}: no link.tlog (is it a run folder? `rigd run` without --no-record writes one)")
        return files
    if not p.exists():
        raise ConfigError(f"{p}: no such file or run folder")
    return [p]


def read_messages(files: list[Path], types: set[str] | None = None, bad: list | None = None):
    """Yield (message, timestamp, device_time_s) for every message of `files` in order; bad
    frames (pymavlink's BAD_DATA) are appended to `bad` and not yielded."""
    from pymavlink import mavutil

    from rigd.link.tlog import register_with_pymavlink
    dialect = register_with_pymavlink()
    last_tel = None                      # (tlog timestamp, MCU s) of the latest telemetry
    for f in files:
        log = mavutil.mavlink_connection(str(f), dialect=dialect, robust_parsing=True)
        try:
            while True:
                m = log.recv_match()
                if m is None:
                    break
                kind = m.get_type()
                if kind == "BAD_DATA":
                    if bad is not None:
                        bad.append((f.name, m._timestamp, getattr(m, "reason", "")))
                    continue
                ts = m._timestamp
                if kind == TELEMETRY:
                    last_tel = (ts, m.time_us / 1e6)
                    device = last_tel[1]
                else:
                    device = None if last_tel is None else last_tel[1] + (ts - last_tel[0])
                if types is None or kind in types:
                    yield m, ts, device
        finally:
            log.close()


def _wanted(args) -> set[str] | None:
    if not args.type:
        return None
    from rigd.config import ConfigError
    from rigd.link import rigd_mavlink as mav
    known = {cls.msgname for cls in mav.mavlink_map.values()}
    wanted = {t.strip().upper() for arg in args.type for t in arg.split(",") if t.strip()}
    unknown = sorted(wanted - known)
    if unknown:
        import difflib
        hint = difflib.get_close_matches(unknown[0], sorted(known), n=1)
        raise ConfigError(f"--type {unknown[0]}: no such message in the rigd dialect"
                          + (f" (did you mean {hint[0]}?)" if hint else f" (it has {', '.join(sorted(known))})"))
    return wanted


def _fields(m) -> dict:
    return {k: getattr(m, k) for k in m.get_fieldnames()}


def _jsonable(v):
    if isinstance(v, (bytes, bytearray)):
        return v.decode("ascii", "replace")
    return v


# ------------------------------------------------------------------ dump
def _quiet_pipe(fn):
    """`rigd tlog ... | head`: a reader that stops early is no error."""
    def run(args) -> int:
        try:
            return fn(args)
        except (ValueError, OverflowError, OSError) as exc:
            if isinstance(exc, BrokenPipeError):
                raise
            from rigd.config import ConfigError
            # random bytes read as a tlog give absurd timestamps (ValueError: year out of range)
            raise ConfigError(f"{getattr(args, 'path', 'the file')}: not a MAVLink tlog ({exc})") from None
        except BrokenPipeError:
            import os
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())   # no second error at exit
            return 0
    run.__name__ = fn.__name__
    return run


@_quiet_pipe
def cmd_dump(args) -> int:
    files, types = tlog_files(args.path), _wanted(args)
    t0 = None
    out = sys.stdout
    for m, ts, device in read_messages(files, types):
        t0 = ts if t0 is None else t0
        if args.json:
            rec = {"time_s": round(ts - t0, 6), "device_time_s": None if device is None else round(device, 6),
                   "timestamp": ts, "type": m.get_type(), "src_system": m.get_srcSystem(),
                   "src_component": m.get_srcComponent(), "seq": m.get_seq(),
                   "fields": {k: _jsonable(v) for k, v in _fields(m).items()}}
            out.write(json.dumps(rec) + "\n")
        else:
            dev = "-" if device is None else f"{device:.6f}"
            who = "sent" if m.get_srcSystem() == HOST_SYSID else "recv"
            body = " ".join(f"{k}={v}" for k, v in _fields(m).items())
            out.write(f"{ts - t0:12.6f} s  device {dev:>12} s  {who}  {m.get_type()}  {body}\n")
    return 0


# ------------------------------------------------------------------ csv
def csv_columns(types: set[str] | None) -> tuple[list[str], dict[str, list[tuple[str, str]]]]:
    """The CSV's columns: clocks and header first, then a column per field. With one type
    the field columns are its field names (TYPE.field where one is a header's, HEARTBEAT.type);
otherwise TYPE.field (names repeat across types).
    Columns come from the dialect, so they are known before reading."""
    from rigd.link import rigd_mavlink as mav
    classes = sorted((cls for cls in mav.mavlink_map.values() if types is None or cls.msgname in types),
                     key=lambda c: c.id)
    single = len(classes) == 1
    head = ["time_s", "device_time_s", "timestamp", "type", "src_system", "src_component", "seq"]
    per_type = {c.msgname: [(f, f if single and f not in head else f"{c.msgname}.{f}") for f in c.fieldnames]
                for c in classes}
    return head + [col for cols in per_type.values() for _, col in cols], per_type


@_quiet_pipe
def cmd_csv(args) -> int:
    files, types = tlog_files(args.path), _wanted(args)
    columns, per_type = csv_columns(types)
    to_stdout = args.output == "-"
    fh = sys.stdout if to_stdout else open(args.output, "w", newline="")
    rows, t0 = 0, None
    try:
        w = csv.writer(fh)
        w.writerow(columns)
        index = {c: i for i, c in enumerate(columns)}
        for m, ts, device in read_messages(files, types):
            t0 = ts if t0 is None else t0
            row = [""] * len(columns)
            row[:7] = [f"{ts - t0:.6f}", "" if device is None else f"{device:.6f}", f"{ts:.6f}", m.get_type(),
                       m.get_srcSystem(), m.get_srcComponent(), m.get_seq()]
            for field, col in per_type.get(m.get_type(), ()):
                row[index[col]] = _jsonable(getattr(m, field))
            w.writerow(row)
            rows += 1
    finally:
        if not to_stdout:
            fh.close()
    if not to_stdout:
        print(f"rigd tlog: {rows} messages to {args.output}", file=sys.stderr)
    return 0


# ------------------------------------------------------------------ stats
def tlog_stats(files: list[Path]) -> dict:
    """Counts and rates per message type (rates over the tlog's span), sequence gaps per
    source, the longest silences of the telemetry on the device clock, bad frames in the
    file and the MCU's own count of frames it dropped, and MCU resets seen."""
    bad: list = []
    counts: Counter = Counter()
    first_ts = last_ts = None
    last_seq: dict[tuple[int, int], int] = {}
    seq_gaps: Counter = Counter()
    tel_times: list[float] = []
    mcu_bad = 0                  # frames the MCU dropped (its bad_frames counts since its own boot)
    boot_first = boot_last = None
    resets = 0
    for m, ts, _ in read_messages(files, None, bad):
        kind = m.get_type()
        counts[kind] += 1
        first_ts = ts if first_ts is None else first_ts
        last_ts = ts
        src = (m.get_srcSystem(), m.get_srcComponent())
        if src in last_seq:
            seq_gaps[src] += (m.get_seq() - last_seq[src] - 1) % 256
        last_seq[src] = m.get_seq()
        if kind == TELEMETRY:
            t = m.time_us / 1e6
            if tel_times and t < tel_times[-1]:          # the MCU restarted: clock and counters from 0
                resets += 1
                mcu_bad += boot_last - boot_first
                boot_first = 0
                tel_times.append(math.nan)               # no interval across a reset
            tel_times.append(t)
            boot_first = m.bad_frames if boot_first is None else boot_first
            boot_last = m.bad_frames
    if boot_last is not None:
        mcu_bad += boot_last - boot_first
    span = (last_ts - first_ts) if first_ts is not None else 0.0
    intervals = [b - a for a, b in zip(tel_times, tel_times[1:]) if not (math.isnan(a) or math.isnan(b))]
    tel = {"count": counts.get(TELEMETRY, 0), "device_span_s": None, "median_interval_ms": None,
           "max_interval_ms": None, "max_interval_at_device_s": None, "gaps": 0}
    if intervals:
        srt = sorted(intervals)
        median = srt[len(srt) // 2]
        i_max = max(range(len(intervals)), key=intervals.__getitem__)
        starts = [a for a, b in zip(tel_times, tel_times[1:]) if not (math.isnan(a) or math.isnan(b))]
        tel.update(device_span_s=round(sum(intervals), 6), median_interval_ms=round(1e3 * median, 3),
                   max_interval_ms=round(1e3 * intervals[i_max], 3),
                   max_interval_at_device_s=round(starts[i_max], 6),
                   # a gap: telemetry silent for over 1.5 times its usual interval (a frame or more missing)
                   gaps=sum(1 for d in intervals if d > 1.5 * median))
    types = {}
    for kind, n in sorted(counts.items()):
        types[kind] = {"count": n, "rate_hz": round(n / span, 3) if span > 0 else None}
    names = {HOST_SYSID: "rigd"}
    return {
        "files": [str(f) for f in files],
        "messages": sum(counts.values()),
        "span_s": round(span, 6),
        "start": first_ts,
        "types": types,
        "seq_gaps": {f"{names.get(s, 'rig')} {s}/{c}": n for (s, c), n in sorted(seq_gaps.items())}
                    | {f"{names.get(s, 'rig')} {s}/{c}": 0 for (s, c) in sorted(last_seq) if (s, c) not in seq_gaps},
        "telemetry": tel,
        "bad_frames_in_file": len(bad),
        "bad_frames_mcu": None if boot_last is None else mcu_bad,
        "mcu_resets": resets,
    }


@_quiet_pipe
def cmd_stats(args) -> int:
    st = tlog_stats(tlog_files(args.path))
    if args.json:
        print(json.dumps(st, indent=2))
        return 0
    import datetime
    start = datetime.datetime.fromtimestamp(st["start"]).isoformat(sep=" ", timespec="seconds") if st["start"] else "-"
    print(f"{', '.join(st['files'])}: {st['messages']} messages over {st['span_s']:.3f} s (from {start})")
    print(f"  {'type':<18}{'count':>9}{'rate':>12}")
    for kind, v in st["types"].items():
        rate = "-" if v["rate_hz"] is None else f"{v['rate_hz']:.2f} Hz"
        print(f"  {kind:<18}{v['count']:>9}{rate:>12}")
    t = st["telemetry"]
    if t["median_interval_ms"] is not None:
        print(f"  telemetry: {t['device_span_s']:.3f} s of device time, interval median {t['median_interval_ms']} ms, "
              f"longest {t['max_interval_ms']} ms (at device {t['max_interval_at_device_s']} s), "
              f"{t['gaps']} gaps (over 1.5 x the median)")
    print("  sequence gaps: " + ", ".join(f"{k}: {n}" for k, n in st["seq_gaps"].items()))
    print(f"  bad frames: {st['bad_frames_in_file']} in the file, "
          f"{'-' if st['bad_frames_mcu'] is None else st['bad_frames_mcu']} dropped by the MCU; "
          f"MCU resets: {st['mcu_resets']}")
    return 0


# ------------------------------------------------------------------ rigd-mavlogdump
def mavlogdump_main(argv: list[str] | None = None) -> None:
    """`rigd-mavlogdump [mavlogdump.py options] FILE|RUN_DIR`: pymavlink's mavlogdump.py,
    unchanged, with rigd's dialect registered and chosen (--dialect rigd unless given)."""
    import runpy

    from rigd.link.tlog import register_with_pymavlink
    argv = list(sys.argv[1:] if argv is None else argv)
    dialect = register_with_pymavlink()
    if not any(a == "--dialect" or a.startswith("--dialect=") for a in argv):
        argv = ["--dialect", dialect, *argv]
    # a run folder stands for its live link.tlog (mavlogdump reads one file)
    argv = [str(Path(a) / "link.tlog") if Path(a).is_dir() and (Path(a) / "link.tlog").exists() else a
            for a in argv]
    # pymavlink opens a name that is no file as a serial port (a traceback): say so instead
    if argv and not argv[-1].startswith("-") and not Path(argv[-1]).is_file():
        print(f"rigd-mavlogdump: {argv[-1]}: no such tlog (give a .tlog file or a run folder with link.tlog)",
              file=sys.stderr)
        raise SystemExit(2)
    sys.argv = ["mavlogdump.py", *argv]
    try:
        runpy.run_module("pymavlink.tools.mavlogdump", run_name="__main__", alter_sys=True)
    except BrokenPipeError:              # `rigd-mavlogdump ... | head`
        import os
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
