"""Speed from tach edges, with a model-based observer between them.

With one marker a revolution the measurement is a revolution's average, up to a period
old (0.5 s at 12 rad/s). The observer integrates the motor model with the duty actually
applied and, at each new edge, compares the model's mean speed over that edge interval
with the measured one (marker pitch / period): the difference corrects the speed and,
more slowly, a load-disturbance estimate. Per-marker pitches are learnt when there are
several markers (tape placement error); periods far from the prediction are rejected; and
when edges stop, the speed reported is bounded by what the time since the last edge allows.

Tach faults (issue 21):
- A dropout (edges missing) must not corrupt the observer: the bound on the speed is applied
  to what `omega` reports, never to the observer's own state and angle history, so the first
  good edge after a dropout is compared with what the model really predicted (the bounded
  angle made that edge look 30 % fast, and its correction ran the motor +12 % fast).
- Chatter (spurious extra edges): once the model is confirmed, an edge that comes early (the
  model has turned less than 1 - FIT_PITCHES of a pitch since the last edge) is held; if the
  next edge comes one pitch (within FIT_PITCHES) after the last, the held one was spurious and
  is set aside, else it is taken, one edge late. A spurious edge is indistinguishable from a
  motor twice as fast as the model, so their rate is bounded: `chatter` says when it is too
  high (the rejected-edge check trips on it).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from rigd.config import control_default as _default  # one source of defaults
from rigd.control.model import MotorModel

TICKS_PER_S = 2e6


@dataclass
class EstimatorSettings:
    markers: int = _default("markers")
    observer_gain: float = _default("observer_gain")        # share of the error corrected per edge
    disturbance_gain: float = _default("disturbance_gain")  # share of it moved into the load estimate
    outlier_frac: float = _default("outlier_frac")          # reject a period this far from prediction
    pitch_learning: float = _default("pitch_learning")      # per-marker pitch update rate


FIT_PITCHES = 0.05        # an edge within this of one pitch (model angle) from the last fits
CHATTER_WINDOW = 8        # marker intervals the spurious-edge rate is counted over
CHATTER_LIMIT = 3         # spurious edges in that window (or 2 within one pitch) trip
TRUSTED_EDGES = 3         # accepted edges before an early edge may be called spurious


class SpeedEstimator:
    def __init__(self, model: MotorModel, settings: EstimatorSettings | None = None):
        self.m = model
        self.s = settings = settings or EstimatorSettings()
        self._omega = 0.0                 # observer speed, rad/s (unbounded: see omega)
        self.disturbance = 0.0            # load, in duty units
        self.angle = 0.0                  # observer angle, rad
        self.measured = 0.0               # last accepted revolution-average, rad/s
        self.edges_seen = 0
        self.rejected = 0
        self.rejected_in_row = 0          # consecutive outliers: the safety chain caps it
        self.fast_in_row = 0              # of those, consecutive ones faster than the model
        self.spurious = 0                 # edges set aside as chatter, since the arm
        self.spurious_in_row = 0          # since the last reference edge
        self._spurious_window: deque = deque(maxlen=CHATTER_WINDOW)   # per marker interval
        self._pending: float | None = None    # an early edge, until the next says what it was
        self._history: deque = deque(maxlen=400)   # (t, observer angle)
        self._last_edge_count: int | None = None
        self._last_edge_t: float | None = None
        self._pitch = [2 * math.pi / settings.markers] * settings.markers
        self._marker = 0
        self.t = 0.0

    @property
    def omega(self) -> float:
        """Speed estimate, rad/s: the observer's, bounded when edges stop (a jam) by a pitch
        over the time since the last edge."""
        w = self._omega
        if self._last_edge_t is not None and self.t > self._last_edge_t:
            since = self.t - self._last_edge_t
            bound = max(self._pitch) / since
            if w > bound * 1.05 and since > 2 * max(self._pitch) / max(self.measured, 1e-3):
                return bound
        return w

    @omega.setter
    def omega(self, value: float) -> None:
        self._omega = value

    @property
    def blind_s(self) -> float:
        """Time since the last edge beyond one predicted period, s (0 while edges come on time)."""
        if self._last_edge_t is None or self._omega <= 0:
            return 0.0
        return max(self.t - self._last_edge_t - max(self._pitch) / self._omega, 0.0)

    @property
    def chatter(self) -> int:
        """Spurious edges over the last CHATTER_WINDOW marker intervals (the present one too)."""
        return sum(self._spurious_window) + self.spurious_in_row

    @property
    def last_edge_t(self) -> float | None:
        """MCU time of the last accepted edge, s (None before the first)."""
        return self._last_edge_t

    def predict(self, t: float, duty: float) -> None:
        """Integrate the model from the last call to t with the duty applied since."""
        dt = t - self.t
        if dt <= 0:
            return
        n = max(1, int(math.ceil(dt / 0.002)))
        h = dt / n
        for _ in range(n):
            w0 = self._omega
            self._omega = max(w0 + h * self.m.accel(w0, duty, self.disturbance), 0.0)
            self.angle += 0.5 * (w0 + self._omega) * h
        self.t = t
        self._history.append((t, self.angle))

    def _angle_at(self, t: float) -> float | None:
        h = self._history
        if not h or t < h[0][0]:
            return None
        for i in range(len(h) - 1, 0, -1):          # edges are recent: search from the end
            (t0, a0), (t1, a1) = h[i - 1], h[i]
            if t0 <= t <= t1:
                return a0 + (a1 - a0) * (t - t0) / (t1 - t0) if t1 > t0 else a1
        return h[-1][1]

    def update(self, edge_count: int, last_edge_ticks: int, period_ticks: int) -> bool:
        """Take a telemetry frame's tach facts; returns True if a new edge was used."""
        if self._last_edge_count is None:
            # the baseline (the first frame after an arm): count the edges seen so far, but
            # not their time. The last of them came before this estimator began (before the
            # arm, maybe before a stop, an e-stop and minutes at rest), so the period of the
            # first edge after it spans motion the observer never modelled: taken as a speed
            # it dragged the estimate and the load towards zero and the next good edges
            # tripped "faster than the model". That first edge only resyncs, as at boot.
            self._last_edge_count = edge_count
            self._last_edge_t = None
            return False
        new = edge_count - self._last_edge_count
        if new <= 0:
            return False
        self._last_edge_count = edge_count
        t_edge = last_edge_ticks / TICKS_PER_S
        if new > 1 or self._last_edge_t is None or not period_ticks:
            if self._pending is not None:
                self._marker = (self._marker + 1) % self.s.markers
            self._pending = None
            self._next_interval(t_edge)
            self._marker = (self._marker + new) % self.s.markers
            return False                  # missed telemetry of an edge: only resync
        used = False
        if self._pending is not None:
            held, self._pending = self._pending, None
            if abs(self._model_pitches(t_edge) - 1) <= FIT_PITCHES:
                self.spurious += 1        # a pitch from the reference without it: it was chatter
                self.spurious_in_row += 1
                return self._take(t_edge)
            used = self._take(held)       # it was real after all (e.g. a faster motor): one edge late
        if self.edges_seen >= TRUSTED_EDGES and self._model_pitches(t_edge) < 1 - FIT_PITCHES:
            self._pending = t_edge        # early: real, or chatter? the next edge tells
            return used
        return self._take(t_edge) or used

    def _model_pitches(self, t_edge: float) -> float:
        """Marker pitches the model turned from the reference edge to t_edge."""
        a0, a1 = self._angle_at(self._last_edge_t), self._angle_at(t_edge)
        turned = a1 - a0 if a0 is not None and a1 is not None else self._omega * (t_edge - self._last_edge_t)
        return turned / self._pitch[self._marker]

    def _take(self, t_edge: float) -> bool:
        """An edge taken as real: measured against the model from the reference edge."""
        prev_t = self._last_edge_t
        period = t_edge - prev_t
        self._next_interval(t_edge)
        if period <= 0:
            return False
        a0, a1 = self._angle_at(prev_t), self._angle_at(t_edge)
        model_mean = (a1 - a0) / period if a0 is not None and a1 is not None else self._omega
        pitch = self._pitch[self._marker]
        meas = pitch / period
        if self.measured > 0 and abs(meas - model_mean) > self.s.outlier_frac * max(model_mean, 1e-6):
            self.rejected += 1
            self.rejected_in_row += 1
            self.fast_in_row = self.fast_in_row + 1 if meas > model_mean else 0
            self._marker = (self._marker + 1) % self.s.markers
            return False
        if self.s.markers > 1 and model_mean > 0:
            # learn this marker's share of the revolution, keeping the sum at 2 pi
            self._pitch[self._marker] += self.s.pitch_learning * (model_mean * period - pitch)
            total = sum(self._pitch)
            self._pitch = [p * 2 * math.pi / total for p in self._pitch]
        self._marker = (self._marker + 1) % self.s.markers
        err = meas - model_mean
        self._omega = max(self._omega + self.s.observer_gain * err, 0.0)
        self.disturbance -= self.s.disturbance_gain * err * self.m.a_duty_per_rad_s
        self.measured = meas
        self.edges_seen += 1
        self.rejected_in_row = self.fast_in_row = 0
        return True

    def _next_interval(self, t_edge: float) -> None:
        """A new reference edge: the spurious ones since the last go into the rate window."""
        self._spurious_window.append(self.spurious_in_row)
        self.spurious_in_row = 0
        self._last_edge_t = t_edge
