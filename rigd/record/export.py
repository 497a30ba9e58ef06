"""`rigd export RUN_DIR --csv FILE` (`--csv -`: to stdout): the scalar channels of run.rrd (and of a daemon's
archived segments, run.NNNN.rrd, oldest first) on one time base.

The base is the rig's control ticks (/rig/speed_rad_s); every other scalar is sampled at
those times by linear interpolation (the twin's come at its own steps; link statistics at
the end only, so they are left out)."""
from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np
from rerun.chunk import RrdReader

BASE = "/rig/speed_rad_s"


def _chunks(rrd):
    """Chunks of one .rrd, or of several in order (a daemon's segments)."""
    for path in ([rrd] if isinstance(rrd, (str, Path)) else rrd):
        yield from RrdReader(str(path)).stream()    # also reads a killed run (no footer)


def _times(batch) -> np.ndarray:
    return batch.column("time").to_numpy().astype("timedelta64[ns]").astype(np.int64) / 1e9


def read_channels(rrd, shapes: tuple[str, ...] = ()) -> tuple[dict, list, dict]:
    """One pass over an .rrd (or a list of segment files): (scalars: entity -> (t, values),
    events: [(t, text)] of /rig/events in time order, shapes: entity -> [(t, (P, 3) array)]
    for each LineStrips3D entity in `shapes`, its first strip per row)."""
    series: dict[str, list] = {}
    events: list[tuple[float, str]] = []
    lines: dict[str, list] = {e: [] for e in shapes}
    for chunk in _chunks(rrd):
        if chunk.is_static:
            continue
        entity = str(chunk.entity_path)
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if "time" not in names:
            continue
        if entity in lines:
            col = next((n for n in names if n.endswith("LineStrips3D:strips")), None)
            if col is not None:
                for ti, strips in zip(_times(batch), batch.column(col).to_pylist()):
                    if strips:
                        lines[entity].append((float(ti), np.asarray(strips[0], dtype=float)))
            continue
        if entity == "/rig/events":
            col = next((n for n in names if n.endswith("TextLog:text")), None)
            if col is not None:
                for ti, txt in zip(_times(batch), batch.column(col).to_pylist()):
                    events.append((float(ti), txt[0] if isinstance(txt, list) else txt))
            continue
        col = next((n for n in names if n.endswith("Scalars:scalars")), None)
        if col is None:
            continue
        v = np.array([x[0] if x is not None and len(x) else np.nan for x in batch.column(col).to_pylist()])
        series.setdefault(entity, []).append((_times(batch), v))
    out = {}
    for path, parts in series.items():
        t = np.concatenate([p[0] for p in parts])
        v = np.concatenate([p[1] for p in parts])
        order = np.argsort(t, kind="stable")
        out[path] = (t[order], v[order])
    return out, sorted(events, key=lambda e: e[0]), lines     # stable: same-time events keep their order


def read_scalars(rrd) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Scalar series of an .rrd (or a list of segment .rrd files): entity -> (t, values)."""
    return read_channels(rrd)[0]


def export_csv(run_dir: Path, csv_path: Path) -> int:
    from rigd.record.run_folder import recording_files
    rrd = run_dir / "run.rrd"
    if not rrd.exists():
        raise ValueError(f"{run_dir}: no run.rrd (is it a run folder?)")
    series = read_scalars(recording_files(run_dir))     # every segment kept, oldest first
    if BASE not in series:
        raise ValueError(f"{rrd}: no {BASE} channel")
    base_t = series[BASE][0]
    columns = [p for p in sorted(series) if not p.startswith("/rig/link/")]
    to_stdout = str(csv_path) == "-"                  # `--csv -`: the CSV on stdout, not a file named -
    fh = sys.stdout if to_stdout else open(csv_path, "w", newline="")
    try:
        w = csv.writer(fh, lineterminator="\n" if to_stdout else "\r\n")
        w.writerow(["time_s"] + [p.strip("/").replace("/", ".") for p in columns])
        values = [np.interp(base_t, *series[p], left=np.nan, right=np.nan) if p != BASE else series[p][1]
                  for p in columns]
        for i, t in enumerate(base_t):
            w.writerow([f"{t:.6f}"] + [f"{v[i]:.9g}" for v in values])
    finally:
        if to_stdout:
            fh.flush()
        else:
            fh.close()
    return len(base_t)


def read_events(rrd) -> list[tuple[float, str]]:
    """(time, text) of /rig/events, in time order (an .rrd or a list of segments)."""
    return read_channels(rrd)[1]
