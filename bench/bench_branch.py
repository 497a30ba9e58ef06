"""Issue 7's goals: the full branch of the 5-link benchmark from 0 to 15 rad/s with at least
100 points and both folds in <= 10 s; a fit of one parameter to 14 points in <= 30 s.
Run: python bench/bench_branch.py"""
import time

import numpy as np

from rigd.twin.branch import trace_branch
from rigd.twin.fit import fit, model_curves
from rigd.twin.presets import load_twin_config


def main() -> None:
    cfg = load_twin_config("russell-anderson-1977")
    t = time.perf_counter()
    points, folds = trace_branch(cfg, 0.0, 15.0)
    wall = time.perf_counter() - t
    unstable = sum(not p.stable for p in points)
    at = ", ".join(f"{f['omega_rad_s']:.3f}" for f in folds)
    print(f"branch 0-15 rad/s: {len(points)} points, {len(folds)} folds at {at} rad/s, "
          f"{unstable} unstable points, {wall:.2f} s (goal <= 10 s)")
    for preset, omegas, truth in (("russell-anderson-1977", np.linspace(1.0, 12.0, 14), "drag.cd=1.4"),
                                  ("spiderwire-58in", np.arange(12.0, 26.0), "drag.cd=0.35")):
        data = {"omega_rad_s": omegas,
                "verticality_m": model_curves(load_twin_config(preset, overrides=[truth]), omegas)["verticality_m"]}
        t = time.perf_counter()
        r = fit(load_twin_config(preset), data, ["drag.cd"])
        wall = time.perf_counter() - t
        est = r["params"]["drag.cd"]["estimate"]
        print(f"fit drag.cd on {preset}, 14 points, truth {truth}: {est:.5f} in {wall:.1f} s, "
              f"{r['evaluations']} evaluations (goal <= 30 s)")


if __name__ == "__main__":
    main()
