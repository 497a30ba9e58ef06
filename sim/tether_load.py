"""The tether's drag load on the arm: the rig's "true" tether, whose parameters may differ
from the twin rigd runs (that is the point of fitting).

Two forms:
- SteadyTetherLoad: the twin's steady-whirl load torque against speed, tabulated and
  interpolated (cheap, and robust to any spin-up). The default table is the
  spiderwire-58in preset's, computed by `steady_table()` (tests/test_plant.py re-derives it).
- TwinTetherLoad: a MuJoCo tether advanced in lockstep with the plant's arm angle (the
  transient load too), by default the rig's own line, the same model rigd's live twin
  runs, so the two agree when their parameters do.
"""
from __future__ import annotations

import bisect
import math


from rigd.twin.engine import Twin
from rigd.twin.presets import load_twin_config

# spiderwire-58in, default settings: (omega rad/s, steady load torque N m)
SPIDERWIRE_TABLE = ((6.0, 2.1418e-05), (12.0, 2.0661e-04), (18.0, 5.1286e-04), (25.0, 1.0008e-03))


def steady_table(preset: str, omegas, overrides: list[str] = ()) -> tuple[tuple[float, float], ...]:
    from rigd.twin.steady import SteadySettings, steady_points
    cfg = load_twin_config(preset, overrides=list(overrides))
    pts = steady_points(cfg, list(omegas), SteadySettings(max_time_s=60))
    return tuple((p.omega_rad_s, p.load_torque_Nm) for p in pts)


class SteadyTetherLoad:
    """tau(omega) = omega^2 * c(|omega|), c interpolated from the table (drag ~ omega^2)."""

    def __init__(self, table=SPIDERWIRE_TABLE):
        # plain floats: np.interp on one scalar per 1 ms step was a tenth of a virtual run
        self._w = [float(p[0]) for p in table]
        self._c = [float(p[1]) / (float(p[0]) * float(p[0])) for p in table]

    def torque(self, t: float, angle_rad: float, omega_rad_s: float) -> float:
        w = abs(omega_rad_s)
        return math.copysign(w * w * self._interp(w), omega_rad_s) if omega_rad_s else 0.0

    def _interp(self, w: float) -> float:
        """c at w, linear between the table's points, its end values beyond (as np.interp)."""
        xs, cs = self._w, self._c
        if math.isnan(w):
            return math.nan
        if w <= xs[0]:
            return cs[0]
        if w >= xs[-1]:
            return cs[-1]
        j = bisect.bisect_right(xs, w) - 1
        return (cs[j + 1] - cs[j]) / (xs[j + 1] - xs[j]) * (w - xs[j]) + cs[j]


class TwinTetherLoad:
    """The tether advanced in chunks of `update_s` (its torque held between them: the motor's
    mechanical time constant is ~0.1 s); an observation for each 1 ms plant step cost the
    virtual rig 60 % of its time."""

    def __init__(self, preset: str = "spiderwire-58in", overrides: list[str] = (), update_s: float = 0.01):
        self.twin = Twin(load_twin_config(preset, overrides=list(overrides)))
        self.update_s = update_s
        self._torque = 0.0

    def torque(self, t: float, angle_rad: float, omega_rad_s: float) -> float:
        if t - self.twin.time >= self.update_s - 1e-9 and self.twin.advance_to(t, angle_rad, omega_rad_s):
            self._torque = self.twin.observe().load_torque_Nm
        return self._torque
