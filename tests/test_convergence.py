"""Convergence as a feature (issue 17): steady results at N, 2N, 4N links, the observed
order and a Richardson estimate of the discretisation error, on the physical benchmark."""
import math

import pytest

from rigd.twin.convergence import converge, richardson
from rigd.twin.presets import load_twin_config

INCH = 0.0254


def test_richardson_recovers_a_known_order_and_limit():
    f = [3.0 + 0.5 * n ** -2.0 for n in (4, 8, 16)]
    p, limit = richardson(*f)
    assert p == pytest.approx(2.0, abs=1e-9) and limit == pytest.approx(3.0, abs=1e-12)
    assert richardson(1.0, 1.1, 1.0) == (None, 1.0)            # not converging: no order claimed


def test_the_benchmark_converges_at_second_order_and_the_preset_is_within_its_stated_error():
    cfg = load_twin_config("russell-anderson-1977-physical")
    results = converge(cfg, [3.872, 5.808], links=5)              # 5, 10, 20 links
    for c in results:
        # the links are straight chords of a curved line: second order (measured 2.03, 2.09)
        assert 1.9 <= c.order <= 2.2, c
        # the preset's 20 links against the limit: within 0.05 % (measured 0.03 %, 0.05 %)
        assert abs(c.tip_radius_m[2] - c.tip_radius_extrapolated_m) / c.tip_radius_extrapolated_m < 5e-4, c
    wide = results[1]
    # 5 links are off by 4.6 mm (0.18 in) at 5.808 rad/s; the estimate says so
    assert wide.tip_radius_error_m == pytest.approx(4.6e-3, rel=0.05)


def test_the_narrow_branch_past_the_jump_is_found_and_converged():
    cfg = load_twin_config("russell-anderson-1977-physical")
    (c,) = converge(cfg, [8.711], links=5, branch="narrow")
    # [RA77] published 5.15 in; the physical model 5.18 in at every link count (within 0.03 %)
    assert all(r / INCH == pytest.approx(5.18, abs=0.01) for r in c.tip_radius_m), c
    assert math.isfinite(c.tip_radius_error_m) and abs(c.tip_radius_error_m) < 1e-4
