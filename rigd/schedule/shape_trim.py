"""The slow outer loop of a shape segment's hold: the speed setpoint corrected from the
cameras' measured shape, so that a twin whose drag is wrong still brings the line to the
asked shape. The inner speed loop and the safety chain are untouched: this only moves the
setpoint the hold gives them, and only

- after the line has settled at the current setpoint (a few of the branch's slowest time
  constants, from its leading eigenvalue) and the cameras have measured it over a window;
- by a Newton step on the twin's slope of the shape against speed, damped by `gain`;
- at a bounded rate (rad/s^2), and by at most `max_step_frac` of the speed at once;
- within the stretch of the planned branch around the solution where the shape moves one way
  with speed, stable (rigd.twin.invert.BranchMap.stretch): never past control.max_speed_rad_s
  (the schedule's limit), never across a fold (the line would jump to the other whirl), never
  past the shape's turning point (the correction's sign would be wrong). Where a correction
  would, it stops short and says so in an event;
- and while each move does what the twin's slope says: where the measured shape moved the
  other way, or its error grew, the loop stops (an event), back at the speed it measured best.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

MEASURE_WINDOW_S = 3.0        # the cameras' fit over this much of the settled line
SETTLE_TIME_CONSTANTS = 4.0   # wait this many of the slowest mode's time constants after a move
MIN_SETTLE_S, MAX_SETTLE_S = 2.0, 20.0
GAIN = 0.8                    # of the Newton step: the twin's slope is not the line's
MAX_RATE_RAD_S2 = 0.5         # the setpoint's slew while it corrects
MAX_STEP_FRAC = 0.05          # of the speed, per correction
HELD = ("speed limit", "fold", "turning point", "stability")    # ends the loop says it stopped short at
DEADBAND_FRAC = 0.002         # no correction within this of the asked shape (or 3 sigma of the fit)


@dataclass
class Correction:
    t_s: float
    measured_m: float
    from_rad_s: float
    to_rad_s: float
    limited_by: str | None = None      # "speed limit" | "fold" | "turning point" | "stability" | "step": cut there


@dataclass
class ShapeTrim:
    """One shape hold's outer loop. `measure(t0, t1)`: the cameras' fit over [t0, t1] as
    rigd.camera.run.CameraRun.hold_result gives it (over the window's last half; a dict that
    may fill later: `pending` until it has)."""
    quantity: str                      # verticality | tip_radius
    target_m: float
    speed_rad_s: float                 # the twin's inversion: where it starts
    slope_m_per_rad_s: float           # d(shape)/d(speed) on the twin's branch there
    low_rad_s: float                   # the planned branch's stable stretch, within the limit
    high_rad_s: float
    high_is: str                       # what bounds it above: "speed limit" | "fold" | "turning point" | "stability"
    low_is: str
    settle_s: float
    measure: Callable[[float, float], dict]
    on_event: Callable[[str], None] = lambda text: None
    label: str = "shape"
    gain: float = GAIN
    max_rate_rad_s2: float = MAX_RATE_RAD_S2
    corrections: list[Correction] = field(default_factory=list)
    measurements: int = 0
    history: list[tuple[float, float]] = field(default_factory=list)     # (t, measured)
    stopped: str | None = None         # why the loop stopped before the hold's end (the shape misbehaved)

    def __post_init__(self):
        self.sp = self.goal = self.speed_rad_s
        self._moved_t: float | None = None      # when the setpoint last moved (None: at start)
        self._pending: dict | None = None
        self._t_prev: float | None = None
        self._at: list[tuple[float, float]] = []      # (setpoint, measured) of each measurement

    def tick(self, t: float) -> float:
        """The hold's setpoint for this tick (rad/s)."""
        dt = 0.0 if self._t_prev is None else max(t - self._t_prev, 0.0)
        self._t_prev = t
        if self._moved_t is None:
            self._moved_t = t
        if self.sp != self.goal:
            step = self.max_rate_rad_s2 * dt
            self.sp = self.goal if abs(self.goal - self.sp) <= step else self.sp + math.copysign(step, self.goal - self.sp)
            self._moved_t = t
            return self.sp
        if self._pending is None and t - self._moved_t >= self.settle_s + MEASURE_WINDOW_S:
            try:
                self._pending = self.measure(t - 2 * MEASURE_WINDOW_S, t)  # its last half: the window
            except Exception as exc:       # a camera's failure is the loop's end, never the run's
                self.on_event(f"{self.label}: the cameras' measurement failed ({type(exc).__name__}: {exc}): "
                              f"the outer loop stops, the speed stays at {self.sp:.4f} rad/s")
                self.measure = lambda t0, t1: {"measured": False, "reason": "the measurement failed"}
                self._pending = None
                self._moved_t = t
        if self._pending is not None and "pending" not in self._pending:
            result, self._pending = self._pending, None
            self._moved_t = t - self.settle_s      # measure again one window on, unless it moves
            self._correct(t, result)
        return self.sp

    def _correct(self, t: float, result: dict) -> None:
        m, unc = result.get(f"{self.quantity}_m"), result.get(f"{self.quantity}_unc_m")
        if not result.get("measured") or m is None or not math.isfinite(m):
            return
        if self.stopped is not None:
            return
        self.measurements += 1
        self.history.append((t, m))
        self._at.append((self.sp, m))
        err = m - self.target_m
        noise = max(DEADBAND_FRAC * self.target_m, 3 * (unc or 0.0))
        if self._misbehaved(noise):
            return
        if abs(err) <= noise or self.slope_m_per_rad_s == 0:
            return
        step = -self.gain * err / self.slope_m_per_rad_s
        limited = None
        if abs(step) > MAX_STEP_FRAC * self.sp:
            step, limited = math.copysign(MAX_STEP_FRAC * self.sp, step), "step"
        new = self.sp + step
        if new > self.high_rad_s:
            new, limited = self.high_rad_s, self.high_is
        elif new < self.low_rad_s:
            new, limited = self.low_rad_s, self.low_is
        if new == self.sp:
            if limited in HELD and not any(c.limited_by == limited and c.to_rad_s == new
                                                               for c in self.corrections):
                self._say_held(m, new, limited)
                self.corrections.append(Correction(t, m, self.sp, new, limited))
            return
        self.corrections.append(Correction(t, m, self.sp, new, limited))
        words = self.quantity.replace("_", " ")
        self.on_event(f"{self.label}: measured {words} {m:.4f} m (asked {self.target_m:.4f}): setpoint "
                      f"{self.sp:.4f} -> {new:.4f} rad/s")
        if limited in HELD:
            self._say_held(m, new, limited)
        self.goal = new

    def _misbehaved(self, noise: float) -> bool:
        """After a move: did the measured shape change the way the twin's slope says, and its
        error shrink? If not (the line's shape turns, or the twin's slope is wrong there) the
        loop stops, back at the setpoint it measured closest, and says so."""
        if len(self._at) < 2 or self._at[-1][0] == self._at[-2][0]:
            return False
        (sp0, m0), (sp1, m1) = self._at[-2], self._at[-1]
        expected = math.copysign(1.0, self.slope_m_per_rad_s * (sp1 - sp0))
        wrong_way = (m1 - m0) * expected < -noise
        grew = abs(m1 - self.target_m) > abs(m0 - self.target_m) + noise
        if not (wrong_way or grew):
            return False
        best_sp, best_m = min(self._at, key=lambda a: abs(a[1] - self.target_m))
        words = self.quantity.replace("_", " ")
        how = (f"moved the other way from what the twin's slope says ({m0:.4f} -> {m1:.4f} m)" if wrong_way
               else f"moved away from the asked {self.target_m:.4f} m ({m0:.4f} -> {m1:.4f} m)")
        self.stopped = f"the measured {words} {how} as the setpoint went {sp0:.4f} -> {sp1:.4f} rad/s"
        self.on_event(f"{self.label}: {self.stopped}: the outer loop stops, back at {best_sp:.4f} rad/s "
                      f"(measured closest, {best_m:.4f} m)")
        self.corrections.append(Correction(self._t_prev or 0.0, m1, sp1, best_sp, "error grew"))
        self.goal = best_sp
        return True

    def _say_held(self, m: float, at: float, why: str) -> None:
        where = ("the speed limit" if why == "speed limit" else
                 "the fold, past which the line would jump to the other whirl" if why == "fold" else
                 f"the twin's turning point of the {self.quantity.replace('_', ' ')}, past which more speed "
                 "moves it back" if why == "turning point" else "the end of the branch's stable stretch")
        self.on_event(f"{self.label}: the asked {self.quantity.replace('_', ' ')} needs a speed beyond {where}: "
                      f"held at {at:.4f} rad/s, short of it (measured {m:.4f} m)")

    def summary(self) -> dict:
        """For the hold's results: what the outer loop did."""
        return {"measurements": self.measurements, "corrections": [
            {"t_s": round(c.t_s, 3), "measured_m": c.measured_m, "from_rad_s": c.from_rad_s, "to_rad_s": c.to_rad_s,
             "limited_by": c.limited_by} for c in self.corrections],
            "final_rad_s": self.goal, "bounds_rad_s": [self.low_rad_s, self.high_rad_s], "stopped": self.stopped}


def settle_time(growth_rate_1_s: float) -> float:
    """How long the line takes to settle after a small speed change: a few time constants of
    the branch's slowest mode (its leading eigenvalue's real part), bounded."""
    if not (growth_rate_1_s < 0):
        return MAX_SETTLE_S
    return min(max(SETTLE_TIME_CONSTANTS / -growth_rate_1_s, MIN_SETTLE_S), MAX_SETTLE_S)
