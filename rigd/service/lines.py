"""What a run says to a person: a progress line as each segment ends, the table of the
segments at the end, and the dry run's plan (rigd run, and rigd run handed to the daemon)."""
from __future__ import annotations

import sys

RPM = 60 / (2 * 3.141592653589793)      # rpm per rad/s, for display only


def say(text: str, file=None) -> None:
    """A line for the operator (stderr): a terminal that went away (EIO, a closed pipe) must
    not end the run it reports on."""
    try:
        print(text, file=file or sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


def print_plan(plan: dict) -> None:
    rpm = RPM
    print(f"{plan['name']}: {len(plan['segments'])} segments, end = {plan['end']}"
          + (f", abort {plan['abort']}" if plan.get("abort") else ""))
    print(f"{'#':>4} {'segment':>9} {'kind':<10} {'start s':>9} {'from rad/s':>11} {'to rad/s':>9} "
          f"{'to rpm':>8} {'duration s':>12}  note")
    for r in plan["segments"]:
        d = r["duration_s"]
        dur = f"{d[0]:g}..{d[1]:g}" if isinstance(d, list) else (f"{d:g}" if isinstance(d, (int, float)) else d)
        extra = []
        if r.get("text"):
            extra.append(repr(r["text"]))
        if r.get("stop"):
            extra.append("motor stopped")
        if r.get("rate_rad_s2"):
            extra.append(f"rate {r['rate_rad_s2']:g} rad/s^2 ({r['rate_rad_s2'] * rpm:.4g} rpm/s)")
        if r.get("abort"):
            extra.append(f"abort {r['abort']}")
        print(f"{r['index'] + 1:4d} {r['segment']:>9} {r['kind']:<10} {r['start_s']:9.2f} {r['from_rad_s']:11.4f} "
              f"{r['to_rad_s']:9.4f} {r['to_rpm']:8.2f} {dur:>12}  {'; '.join(extra)}")
    t = plan["total_s"]
    total = f"{t[0]:g} to {t[1]:g} s ({t[0] / 60:.1f} to {t[1] / 60:.1f} min)" if isinstance(t, list) else \
        f"{t:g} s ({t / 60:.1f} min)"
    pauses = f", plus {plan['pauses']} operator pause(s)" if plan.get("pauses") else ""
    print(f"total {total}{pauses}")


def _f(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def hms(s: float) -> str:
    """Seconds for people: 12.3 s, 4 min 05.0 s."""
    s = max(float(s), 0.0)
    return f"{s:.1f} s" if s < 120 else f"{int(s // 60)} min {s % 60:04.1f} s"


def remaining_text(r) -> str:
    """A remaining time, or its [shortest, longest] range, for people."""
    if r is None:
        return "?"
    if isinstance(r, list):
        return hms(r[0]) if abs(r[1] - r[0]) < 0.05 else f"{hms(r[0])} to {hms(r[1])}"
    return hms(r)


def print_segment(stats: dict, total: int | None = None, file=None) -> None:
    """One progress line as a segment ends (stderr): what it was, how it went, and the
    schedule's elapsed and remaining time."""
    rpm = RPM
    n = f"[{stats.get('index', 0) + 1}/{total}] " if total else ""
    head = f"rigd: {n}segment {stats.get('segment')} {stats.get('kind')}"
    kind = stats.get("kind")
    if kind == "mark":
        body = f" {stats.get('text')!r}"
    elif kind == "pause":
        body = f" resumed after {stats.get('duration_s', 0):.1f} s" + (" (motor was stopped)" if stats.get("stop") else "")
    else:
        sp = stats.get("setpoint_rad_s") or 0.0
        body = (f" {sp:g} rad/s ({sp * rpm:.1f} rpm), {stats.get('duration_s', 0):.2f} s: mean "
                f"{_f(stats.get('mean_rad_s'), '.4f')} rad/s, RMS error {_f(stats.get('rms_error_rad_s'), '.2g')} rad/s, "
                f"settled after {_f(stats.get('settle_s'), '.2f')} s")
        if "settled" in stats:
            body += "" if stats["settled"] else " (NOT settled within timeout_s)"
    tail = ""
    if "elapsed_s" in stats:
        tail = f" | elapsed {hms(stats['elapsed_s'])}, remaining {remaining_text(stats.get('remaining_s'))}"
    say(head + body + tail, file)


def print_table(segments: list[dict], file=None) -> None:
    """The per-segment results as a table (after a run)."""
    out = file or sys.stdout
    print(f"{'#':>4} {'segment':>9} {'kind':<10} {'setpoint rad/s':>14} {'rpm':>7} {'duration s':>10} "
          f"{'mean rad/s':>11} {'RMS err rad/s':>13} {'settle s':>8}", file=out)
    rpm = RPM
    for s in segments:
        if s.get("kind") == "mark":
            print(f"{s['index'] + 1:4d} {s['segment']:>9} {'mark':<10} {s.get('text', '')!r}", file=out)
            continue
        sp = s.get("setpoint_rad_s") or 0.0
        flag = " not settled" if s.get("settled") is False else ""
        print(f"{s['index'] + 1:4d} {s['segment']:>9} {s['kind']:<10} {sp:14.4f} {sp * rpm:7.2f} "
              f"{s.get('duration_s', 0):10.2f} {_f(s.get('mean_rad_s'), '11.4f'):>11} "
              f"{_f(s.get('rms_error_rad_s'), '13.3g'):>13} {_f(s.get('settle_s'), '8.2f'):>8}{flag}", file=out)
