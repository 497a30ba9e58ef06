"""`rigd identify`: a staircase of duties, then a step, to fit the identified motor model.

Steady speeds at each duty give A (duty per rad/s) and B (friction duty) by least squares;
tau is fitted to the step response by least squares, each measured speed being compared
with the first-order response averaged over that edge's own period (with one marker a
period is a whole revolution, far too coarse to read a 63 % point off).

It runs under the same safety chain as a schedule (limits pushed and verified, confirmed
arm and stop, trips on the rig's state, MCU resets, raw-period overspeed, link loss), with
one difference: there is no motor model yet, so tach loss is "no edge for 2 s while driven".
The stairs are placed by a slow duty ramp first (the probe), which stops where the raw
speed reaches 80 % of `control.max_speed_rad_s`: one stair says nothing about friction, so
nothing about how fast the next stair would turn, but a slow ramp watched edge by edge does.
"""
from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from rigd.control.loop import ControlLoop, LoopSettings, Preempted, RunAborted
from rigd.control.model import MotorModel, tach_speed
from rigd.control.safety import Check, SafetyChain

STAIRS, TOP_DUTY = 7, 0.85
PROBE_DUTY_PER_S = 0.02        # the probe's duty ramp: slow against the tach's lag at low speed
PROBE_START_DUTY = 0.05        # below any useful motor's break-away
PROBE_HEADROOM = 0.8           # the probe stops at this share of the limit (raw speed)
STAIR_S, STEP_S = 4.0, 3.0

# progress(event, fields) as a phase starts or ends, for the command to show (this module prints nothing):
#   "probe"  {"duty_per_s", "headroom", "limit_rad_s", "max_s"} the slow ramp starts
#   "probed" {"top_duty", "low_duty", "stairs", "stair_s"}     the stairs are placed
#   "stair"  {"index", "count", "duty", "omega_rad_s"}         one stair held (omega None: no steady speed)
#   "step"   {"from_duty", "to_duty", "seconds"}                the step starts
Progress = Callable[[str, dict], None]


class NoEdgeWhileDriven(Check):
    """Identify's tach-loss check: no model to predict with, so a plain time bound."""
    key = "(identify)"

    def __init__(self, seconds: float = 2.0, duty: float = 0.1):
        self.seconds, self.duty = seconds, duty

    def arm(self, tel, arm_seq):
        self.edges, self.quiet = tel.edge_count, 0.0

    def check(self, f):
        tel = f.tel
        if tel.edge_count != self.edges:
            self.edges, self.quiet = tel.edge_count, 0.0
            return None
        self.quiet = self.quiet + f.dt if tel.duty / 65535 >= self.duty else 0.0
        if self.quiet >= self.seconds:
            return (f"tach lost: no tach edge for {self.quiet:.1f} s at duty {tel.duty / 65535:.2f}; "
                    "is the tach plugged in?")
        return None


class IdentifyLoop(ControlLoop):
    """The control loop's life cycle and safety chain, with duties set directly."""

    def _new_chain(self) -> SafetyChain:
        standard = self.s.safety_chain().checks
        keep = [c for c in standard if type(c).__name__ not in ("TachLoss", "RejectedEdges")]
        return SafetyChain(keep + [NoEdgeWhileDriven()])

    def hold_duty(self, duty: float, seconds: float) -> list[tuple[float, float]]:
        """Drive `duty` open loop for `seconds`; the (t, speed) of each new edge."""
        out, markers = [], self.s.estimator.markers
        for _ in range(int(round(seconds / self.s.tick_s))):
            if self.preempt:
                raise Preempted(self.preempt)
            edges = self.link.telemetry.edge_count
            self.drive(duty)
            tel = self.link.telemetry
            if tel.edge_count != edges and tel.edge_period_ticks:
                out.append((tel.last_edge_ticks / 2e6, tach_speed(tel.edge_period_ticks, markers)))
        return out


def identify(session, settings: LoopSettings, loop: "IdentifyLoop | None" = None,
             progress: Progress | None = None) -> tuple[MotorModel, dict]:
    """Probe, staircase and step; the motor is stopped (confirmed) however it ends. Raises
    RunAborted on a trip, Preempted when `loop.preempt` is set (a signal). `progress` hears
    of each phase as it starts or ends (see Progress)."""
    loop = loop or IdentifyLoop(session, settings)
    limit = settings.max_speed_rad_s
    tell = progress or (lambda event, fields: None)
    loop.start()
    try:
        tell("probe", {"duty_per_s": PROBE_DUTY_PER_S, "headroom": PROBE_HEADROOM, "limit_rad_s": limit,
                       "max_s": (TOP_DUTY - PROBE_START_DUTY) / PROBE_DUTY_PER_S})
        top_duty, low_duty = _probe(loop, limit)
        tell("probed", {"top_duty": top_duty, "low_duty": low_duty, "stairs": STAIRS, "stair_s": STAIR_S})
        steady: list[tuple[float, float]] = []
        for i, duty in enumerate(np.linspace(low_duty, top_duty, STAIRS), 1):
            edges = loop.hold_duty(float(duty), STAIR_S)
            late = [w for t, w in edges if t >= edges[-1][0] - 1.5] if edges else []
            if late:
                steady.append((round(float(duty), 4), float(np.mean(late))))
            tell("stair", {"index": i, "count": STAIRS, "duty": float(duty),
                           "omega_rad_s": steady[-1][1] if late else None})
        if len(steady) < 3:
            raise RunAborted(f"only {len(steady)} duty stairs gave a steady speed below {PROBE_HEADROOM:.0%} of "
                             f"control.max_speed_rad_s {limit:g}; 3 are needed for the fit")
        d = np.array([s[0] for s in steady])
        w = np.array([s[1] for s in steady])
        a, b = np.polyfit(w, d, 1)                       # duty = a w + b
        lo, hi = steady[0][0], steady[-1][0]              # a step within the stairs that ran
        tell("step", {"from_duty": lo, "to_duty": hi, "seconds": STAIR_S + STEP_S})
        loop.hold_duty(lo, STAIR_S)
        w_lo = (lo - b) / a
        t0 = loop.link.telemetry.time_us / 1e6            # the step starts now
        edges = loop.hold_duty(hi, STEP_S)
        w_hi = (hi - b) / a
        tau = _fit_tau(edges, t0, w_lo, w_hi, settings.estimator.markers)
    finally:
        if loop.armed:
            loop.stop("identify done")
    if a <= 0:
        raise RunAborted(f"the staircase gave no rising speed (slope {a:.4g} duty per rad/s)")
    model = MotorModel(a_duty_per_rad_s=float(a), b_duty=float(min(max(b, 0.0), 0.99)), tau_s=float(tau))
    return model, {"stairs": [{"duty": float(x), "omega_rad_s": float(y)} for x, y in steady],
                   "step": {"from_duty": lo, "to_duty": hi}}


def _probe(loop, limit: float) -> tuple[float, float]:
    """Ramp the duty up slowly until the raw speed reaches PROBE_HEADROOM x limit (or TOP_DUTY):
    (the highest duty to use, a low duty that still turns at 30 % of the top speed)."""
    dt, duty, seen = loop.s.tick_s, PROBE_START_DUTY, []
    markers = loop.s.estimator.markers
    while duty < TOP_DUTY:
        duty = min(duty + PROBE_DUTY_PER_S * dt, TOP_DUTY)
        for _, w in loop.hold_duty(duty, dt):
            seen.append((duty, w))
        if seen and seen[-1][1] >= PROBE_HEADROOM * limit:
            # that speed is the average over the last interval, and the motor lags the duty:
            # back off two intervals' worth of ramp
            period = 2 * math.pi / markers / seen[-1][1]
            duty = max(duty - 2 * period * PROBE_DUTY_PER_S, seen[0][0])
            break
    if not seen:
        raise RunAborted(f"no tach edge up to duty {duty:.2f}: is the tach plugged in?")
    top_w = max(w for _, w in seen)
    low = next(d for d, w in seen if w >= 0.3 * top_w)
    return duty, low


def _fit_tau(edges, t0: float, w_lo: float, w_hi: float, markers: int = 1) -> float:
    """Least-squares time constant of w(t) = w_hi + (w_lo - w_hi) exp(-(t - t0)/tau),
    each edge's speed matched to the mean of w over its period [t - P, t]."""
    edges = [e for e in edges if e[0] > t0]
    if len(edges) < 3:
        return 0.2
    t = np.array([e[0] for e in edges]) - t0
    w = np.array([e[1] for e in edges])
    a, b = t - 2 * np.pi / markers / w, t            # each period, relative to the step
    best, best_err = 0.2, float("inf")
    for tau in np.geomspace(0.01, 5.0, 600):
        a0 = np.maximum(a, 0.0)                      # the part before the step runs at w_lo
        rise = (w_hi * (b - a0) + (w_lo - w_hi) * tau * (np.exp(-a0 / tau) - np.exp(-b / tau)))
        mean = (w_lo * (a0 - a) + rise) / (b - a)
        err = float(np.sum((mean - w) ** 2))
        if err < best_err:
            best, best_err = float(tau), err
    return best
