"""The daemon's status reply for people (`rigd status`, `rigd status --watch`): names, units,
the trip's cause and what to do; stale figures marked as stale."""
from __future__ import annotations

import math


# the loop reads the rig every 10 ms: a view older than this is the host's lateness, not the rig's
STATE_STALE_S = 0.25


def speed_words(rad_s) -> str:
    if not isinstance(rad_s, (int, float)):
        return "-"
    return f"{rad_s:.3f} rad/s ({rad_s * 60 / (2 * math.pi):.1f} rpm)"


def status_lines(st: dict) -> list[str]:
    """The status reply for people: names, units, the trip's cause and what to do."""
    link = st.get("link") or {}
    faults = ", ".join(st.get("faults") or []) or "none"
    conn = "connected" if st.get("connected") else "NOT connected (the link reconnects by itself)"
    fw = f", firmware {link['firmware_version']}" if link.get("firmware_version") else ""
    hz = f", telemetry {link['telemetry_hz']:g} Hz" if isinstance(link.get("telemetry_hz"), (int, float)) else ""
    lines = [f"rig:       {st.get('rig_state') or 'unknown'}, {conn}{fw}{hz}; faults: {faults}"]
    duty = st.get("duty")
    duty_text = f", duty {duty:.3f} ({100 * duty:.1f} %)" if isinstance(duty, (int, float)) else ""
    if st.get("speed_is_stale"):                  # disarmed: the loop estimates nothing now
        speed_text = (f"{speed_words(st.get('speed_rad_s'))} estimated and {speed_words(st.get('measured_rad_s'))} measured "
                      "when last armed (STALE: not the speed now)")
    else:
        speed_text = f"{speed_words(st.get('speed_rad_s'))} (estimate), measured {speed_words(st.get('measured_rad_s'))}"
    lines.append(f"speed:     {speed_text}; setpoint {speed_words(st.get('setpoint_rad_s'))}{duty_text}")
    if st.get("true_speed_rad_s") is not None:
        lines.append(f"true:      {speed_words(st.get('true_speed_rad_s'))} (the simulated plant)")
    if st.get("estop"):
        safety = "e-stop LATCHED: `rigd clear-estop`, then `rigd arm`"
    elif st.get("tripped"):
        safety = f"TRIPPED: {st['tripped']}; nothing moves until `rigd arm`"
    else:
        safety = ("armed" if st.get("armed") else "disarmed (the next job arms it)") + ", no trip"
    age = st.get("state_age_s")
    if st.get("armed") and isinstance(age, (int, float)) and age > STATE_STALE_S:
        safety = (f"armed as of {age:.1f} s ago, NOT confirmed since: the control loop has not read the rig "
                  "for that long (the daemon was held up); the rig's own watchdog may have stopped the motor")
    lines.append(f"safety:    {safety}")
    job = st.get("job")
    queued = st.get("queued") or 0
    held = st.get("holding_rad_s", st.get("setpoint_rad_s"))
    if job and st.get("paused"):
        job_text = f"{job} PAUSED ({st['paused']}): `rigd resume` goes on" + (f", {queued} queued" if queued else "")
    elif job:
        job_text = f"{job} running" + _progress_text(st.get("progress")) + (f", {queued} queued" if queued else "")
    elif st.get("armed") and isinstance(held, (int, float)) and held > 0:
        job_text = f"none; HOLDING {speed_words(held)} until `rigd stop` or the next job"
        if st.get("holding"):
            job_text = f"none; HOLDING {speed_words(held)}: {st['holding']}"
    else:
        job_text = "none" + (f", {queued} queued" if queued else "")
    lines.append(f"job:       {job_text}")
    lines.append(f"twin:      {_twin_text(st)}")
    losses = st.get("link_losses") or 0
    lines.append(f"link:      {link.get('frames', '-')} frames, {link.get('bad_crc', 0)} bad CRC, "
                 f"{link.get('seq_gaps', 0)} sequence gaps, {losses} loss{'es' if losses != 1 else ''}")
    lines.append(f"host:      {_host_text(st)}")
    if isinstance(st.get("time_s"), (int, float)):
        lines.append(f"clock:     {st['time_s']:.2f} s of loop time")
    return lines


def _progress_text(p: dict | None) -> str:
    """Where a running job is: its segment, elapsed and remaining (nominal) time."""
    if not isinstance(p, dict):
        return ""
    from rigd.service.lines import hms, remaining_text
    return (f" ({p['job']}): segment {p['segment']} {p['kind']} ({p['index'] + 1} of {p['of']}), "
            f"elapsed {hms(p['elapsed_s'])}, remaining {remaining_text(p['remaining_s'])}")


def _host_text(st: dict) -> str:
    """The host's own timeliness: tick lateness, the scheduling it got, the last warning, and
    whether the rig holds the limits pushed (issue 22)."""
    late, prio = st.get("tick_lateness"), st.get("priority") or {}
    parts = []
    if isinstance(late, dict):
        parts.append(f"ticks late p99 {late.get('p99_ms')} ms, max {late.get('max_ms')} ms, "
                     f"{late.get('ticks_over_warn')} over {late.get('warn_ms')} ms")
    else:
        parts.append("tick lateness not measured (lockstep)")
    if prio.get("loop"):
        parts.append(f"loop {prio['loop']}, reader {prio.get('reader')}")
    if "limits_pushed" in st:
        parts.append("limits pushed" if st["limits_pushed"] else "limits NOT pushed yet")
    if st.get("last_warning"):
        parts.append(f"last warning: {st['last_warning']}")
    return "; ".join(parts)


def _twin_text(st: dict) -> str:
    twin = st.get("twin")
    if isinstance(twin, dict):
        parts = []
        for key, value in twin.items():
            if isinstance(value, float):
                unit = " s" if key.endswith("_s") else " m" if key.endswith("_m") else ""
                parts.append(f"{key.removesuffix('_s').removesuffix('_m').replace('_', ' ')} {value:.4g}{unit}")
            elif value is not None:
                parts.append(f"{key.replace('_', ' ')} {value}")
        return ", ".join(parts) or "running"
    if twin:
        return str(twin)
    return "not reported by this daemon" if "twin" not in st else "none (no lockstep twin)"
