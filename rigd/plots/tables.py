"""The per-segment table of a run (what `rigd report` shows and `rigd export --segments`
writes): run.json's figures for each segment, its window on the recording's clock, and for
holds the twin's (and a measured line's) tip radius and verticality over the settled half
(run.json's figures where the hold has them: rigd.plots.curves.hold_point). The CSV is SI
(m, rad/s, s) whatever --units the tables and pictures are shown in."""
from __future__ import annotations

import csv
import sys
from pathlib import Path

from rigd.plots.curves import hold_point
from rigd.plots.run_data import RunData

STAT_COLUMNS = ("kind", "setpoint_rad_s", "duration_s", "samples", "edges", "rejected_edges", "mean_rad_s", "rms_error_rad_s",
                "settle_s", "overshoot_frac", "true_mean_rad_s", "true_rms_error_rad_s", "true_settle_s",
                "true_overshoot_frac")
SHAPE_COLUMNS = ("twin_tip_radius_m", "twin_verticality_m", "measured_tip_radius_m", "measured_verticality_m")
COLUMNS = ("index", "segment", "from_s", "to_s") + STAT_COLUMNS + SHAPE_COLUMNS


def segment_rows(run: RunData) -> list[dict]:
    """One row per segment of run.json (marks and pauses included, numbered as there, from 1),
    each with its window where the recording has one; a folder whose run.json has no
    per-segment figures (a daemon's) gets a row per window."""
    stats = [s for s in run.meta.get("segments") or [] if isinstance(s, dict) and "kind" in s]
    windows = list(run.windows)
    rows = []
    for k, st in enumerate(stats or [w.stats for w in windows]):
        w = None
        if stats:
            w = next((x for x in windows if x.stats is st), None)
        else:
            w = windows[k]
        row = {"index": (st.get("index", k) if stats else k) + 1, "segment": w.name if w else st.get("segment", ""),
               "from_s": round(w.t0, 6) if w else None, "to_s": round(w.t1, 6) if w else None}
        row.update({c: st.get(c) for c in STAT_COLUMNS + SHAPE_COLUMNS})    # run.json's own, where it has them
        row["kind"] = st.get("kind") or (w.kind if w else None)
        if w is not None and w.setpoint_rad_s is not None and row["setpoint_rad_s"] is None:
            row["setpoint_rad_s"] = w.setpoint_rad_s
        if w is not None and w.kind == "hold":
            point = hold_point(run, w)
            row.update({c: point.get(c) for c in SHAPE_COLUMNS})
        rows.append(row)
    return rows


def write_segments_csv(run: RunData, path: str) -> int:
    rows = segment_rows(run)
    to_stdout = path == "-"
    fh = sys.stdout if to_stdout else open(Path(path), "w", newline="")
    try:
        w = csv.writer(fh, lineterminator="\n" if to_stdout else "\r\n")
        w.writerow(COLUMNS)
        for r in rows:
            w.writerow(["" if r.get(c) is None else (f"{r[c]:.9g}" if isinstance(r[c], float) else r[c])
                        for c in COLUMNS])
    finally:
        if not to_stdout:
            fh.close()
    return len(rows)
