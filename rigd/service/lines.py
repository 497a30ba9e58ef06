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


class RunProgress:
    """A run's progress for a person, standalone or handed to the daemon alike: one line per
    segment as it ends (print_segment), and on a terminal a bar of the segments done under
    them (rigd.progress: stderr, a TTY only, or RIGD_PROGRESS=1), the lines written above it."""

    def __init__(self, total: int | None = None):
        self.total, self._bar, self.shown = total, None, 0

    def start(self, total: int) -> None:
        """The segment count, when it is known only once the run started (the daemon's)."""
        if self.total is None:
            self.total = total

    def segment(self, stats: dict) -> None:
        import io
        line = io.StringIO()
        print_segment(stats, self.total, file=line)
        if self._bar is None and self.total:
            from rigd.progress import bar
            self._bar = bar(total=self.total, desc="segments", unit="seg")
            self._bar.update(stats.get("index", 0))       # a resumed run starts part-way
        if self._bar is not None and not self._bar.disable:
            try:
                self._bar.write(line.getvalue().rstrip("\n"), file=sys.stderr)
            except (OSError, ValueError):
                pass
            self._bar.update(1)
        else:
            say(line.getvalue().rstrip("\n"))
        self.shown += 1

    def close(self) -> None:
        if self._bar is not None:
            try:
                self._bar.close()
            except (OSError, ValueError):
                pass
            self._bar = None


def lead_in_text(stats: dict, segment: str) -> str:
    """The line a resumed run prints once its lead-in settled (rigd.service.engine.resumed)."""
    sp = stats.get("setpoint_rad_s") or 0.0
    done = "settled" if stats.get("settled", True) else "NOT settled within 60 s, going on"
    return (f"rigd: lead-in: {done} at {sp:g} rad/s after {stats.get('duration_s', 0):.1f} s; "
            f"segment {segment} starts now")


def print_table(segments: list[dict], file=None, units=None) -> None:
    """The per-segment results as a table (after a run): each hold's twin tip radius and
    verticality (and the cameras' where they measured them) beside its speed figures, in
    `units` (rigd.display_units.Units; default: $RIGD_UNITS, else cm,rad/s)."""
    from rigd.config import ConfigError
    from rigd.display_units import DIGITS, Units, default
    out = file or sys.stdout
    if units is None:
        try:
            units = default()
        except ConfigError as exc:      # after the run: the table still comes, in the default units
            say(f"rigd: {exc}; the table is in cm,rad/s")
            units = Units()
    sw, lw, ow = units.speed, units.length, units.other_speed
    sd, ld, od = DIGITS[sw], DIGITS[lw], DIGITS[ow]
    measured = any(s.get("measured_tip_radius_m") is not None for s in segments)
    shapes = [("twin_tip_radius_m", f"tip radius {lw}"), ("twin_verticality_m", f"verticality {lw}")]
    if measured:
        shapes += [("measured_tip_radius_m", f"meas. tip r {lw}"), ("measured_verticality_m", f"meas. vert. {lw}")]
    print(f"{'#':>4} {'segment':>9} {'kind':<10} {'setpoint ' + sw:>14} {ow:>7} {'duration s':>10} "
          f"{'mean ' + sw:>11} {'RMS err ' + sw:>13} {'settle s':>8}"
          + "".join(f" {h:>{max(len(h), 9)}}" for _, h in shapes), file=out)
    for s in segments:
        if s.get("kind") == "mark":
            print(f"{s['index'] + 1:4d} {s['segment']:>9} {'mark':<10} {s.get('text', '')!r}", file=out)
            continue
        sp = s.get("setpoint_rad_s") or 0.0
        flag = " not settled" if s.get("settled") is False else ""
        figures = "".join(f" {_f(units.length_of(s.get(k)), f'.{ld}f'):>{max(len(h), 9)}}" for k, h in shapes)
        print(f"{s['index'] + 1:4d} {s['segment']:>9} {s['kind']:<10} {units.speed_of(sp):14.{sd}f} "
              f"{units.other_speed_of(sp):7.{od}f} "
              f"{s.get('duration_s', 0):10.2f} {_f(units.speed_of(s.get('mean_rad_s')), f'11.{sd}f'):>11} "
              f"{_f(units.speed_of(s.get('rms_error_rad_s')), '13.3g'):>13} {_f(s.get('settle_s'), '8.2f'):>8}"
              f"{figures}{flag}", file=out)
