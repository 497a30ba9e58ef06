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


def test_the_rigs_line_converges_at_second_order_with_its_drag_at_each_links_com():
    """Issue 24: the rig's line has no end mass, so the way each link's drag is placed shows.
    The ADAMS dataset's records put it at the link's lower end, half a link down the line: an
    error of first order in the link length (29/58/116 links: order 0.66). At the COM, as the
    preset now has it, the chain converges at second order (29/58/116: 1.95-1.96, 10-25 rad/s)."""
    cfg = load_twin_config("spiderwire-58in")
    assert cfg.drag.applied_at == "com"
    (c,) = converge(cfg, [18.0], links=8)                          # 8, 16, 32 links
    assert c.order == pytest.approx(1.8, abs=0.15), c              # measured 1.77 at 8 links
    lower_end = cfg.model_copy(update={"drag": cfg.drag.model_copy(update={"applied_at": "lower-end"})})
    (e,) = converge(lower_end, [18.0], links=8)
    # not converging at all in this range (8/16/32: 0.4518/0.4502/0.4538 m): no order claimed
    assert e.order is None or e.order < 1.0, e
    # both tend to the same line: the lower end's 32 links are still 2 % short of the COM's limit
    assert e.tip_radius_m[2] == pytest.approx(c.tip_radius_extrapolated_m, rel=0.025)
    assert (c.tip_radius_extrapolated_m - e.tip_radius_m[2]) / c.tip_radius_extrapolated_m > 0.01
