"""The recordings' time columns, in whole nanoseconds rounded as rerun's `set_time` rounds
them (its `TimeColumn` truncates float seconds): a sample sent in a column and an event
logged at the same time then read back at the same time, and at run.json's microsecond-
rounded job and segment times rather than 1 ns before them. Durations ("time") and
timestamps ("wall", seconds since the epoch) alike."""
from __future__ import annotations

import numpy as np
import rerun as rr


def duration_column(timeline: str, seconds) -> rr.TimeColumn:
    nanos = np.rint(np.asarray(seconds, dtype=float) * 1e9).astype("timedelta64[ns]")
    return rr.TimeColumn(timeline, duration=nanos)


def timestamp_column(timeline: str, seconds_since_epoch) -> rr.TimeColumn:
    nanos = np.rint(np.asarray(seconds_since_epoch, dtype=float) * 1e9).astype("datetime64[ns]")
    return rr.TimeColumn(timeline, timestamp=nanos)
