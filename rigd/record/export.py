"""`rigd export RUN_DIR --csv FILE` (`--csv -`: to stdout): the scalar channels of run.rrd (and of a daemon's
archived segments, run.NNNN.rrd, oldest first) on one time base.

The base is the rig's control ticks (/rig/speed_rad_s); every other scalar is sampled at
those times by linear interpolation (the twin's come at its own steps; link statistics at
the end only, so they are left out)."""
from __future__ import annotations

import csv
import os
import shutil
import struct
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
from rerun.chunk import RrdReader

BASE = "/rig/speed_rad_s"
# an .rrd: a 12-byte stream header ("RRF2", version, options), then messages, each a 16-byte
# header (kind, payload length: little-endian u64s) and its payload; kind 0 ends the stream
# (a footer follows it)
_STREAM_HEADER, _MESSAGE_HEADER, _END = 12, 16, 0


def complete_length(path: Path) -> int | None:
    """The bytes of `path` up to its last complete message, or None when the file is whole
    (ends with its end message, or with a complete message: a killed writer's)."""
    size = os.path.getsize(path)
    with open(path, "rb") as fh:
        if fh.read(4) != b"RRF2":
            return None                            # not ours to cut: the reader says what it is
        offset = _STREAM_HEADER
        while offset + _MESSAGE_HEADER <= size:
            fh.seek(offset)
            kind, length = struct.unpack("<QQ", fh.read(_MESSAGE_HEADER))
            if kind == _END:
                return None
            if offset + _MESSAGE_HEADER + length > size:
                break
            offset += _MESSAGE_HEADER + length
    return None if offset == size else offset


def _stream(path: Path):
    """The chunks of one .rrd. A file cut mid-message (the disk filled under its writer) is
    read up to its last complete message, from a copy of that much in the temp folder: the
    reader refuses the whole file otherwise."""
    cut = complete_length(path)
    with warnings.catch_warnings():                 # a killed or cut run has no footer: expected
        warnings.filterwarnings("ignore", message="RRD file has no footer")
        if cut is None:
            yield from RrdReader(str(path)).stream()
            return
        with tempfile.TemporaryDirectory(prefix="rigd-cut-rrd-") as tmp:
            whole = Path(tmp) / path.name
            with open(path, "rb") as src, open(whole, "wb") as dst:
                shutil.copyfileobj(_Limited(src, cut), dst)
            try:
                chunks = RrdReader(str(whole)).stream()
            except ValueError:          # cut before its recording began: nothing to read
                raise RuntimeError(f"cut at {cut} bytes, before its recording began") from None
            yield from chunks


class _Limited:
    """The first `n` bytes of a file, for copyfileobj."""

    def __init__(self, fh, n: int):
        self.fh, self.left = fh, n

    def read(self, size: int = -1) -> bytes:
        size = self.left if size < 0 else min(size, self.left)
        data = self.fh.read(size)
        self.left -= len(data)
        return data


def _chunks(rrd):
    """Chunks of one .rrd, or of several in order (a daemon's segments)."""
    for path in ([rrd] if isinstance(rrd, (str, Path)) else rrd):
        yield from _stream(Path(path))              # also reads a killed or cut run (no footer)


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
