"""The node: a pronounced interior minimum of the line's radius (distance from the rotation
axis), which the thesis sees past the jump (Observation.find_node defines it).

The finder on synthetic lines, the twin in steady whirl on the benchmark (a node past the
jump, none before it), and the node in both Rerun recordings of the twin.
"""
import math
import time

import numpy as np
import pytest
from rerun.chunk import RrdReader

from rigd.twin.engine import Observation, Twin
from rigd.twin.motion import ConstantSpeed

INCH = 0.0254
find_node = Observation.find_node


def _radius(p):
    return math.hypot(p[0], p[1])


# ---------------------------------------------------------------- the finder, synthetic lines
def test_v_shaped_line_has_its_node_inside_a_link_not_at_a_vertex():
    # the middle link passes 2 cm from the axis at its midpoint; its ends are 10 cm out
    line = np.array([[0.2, 0.02, 0.0], [0.1, 0.02, -0.1], [-0.1, 0.02, -0.2], [-0.2, 0.02, -0.3]])
    s, r, p = find_node(line)
    assert r == pytest.approx(0.02)
    assert s == pytest.approx(math.hypot(0.1, 0.1) + 0.5 * math.hypot(0.2, 0.1))
    assert p == pytest.approx([0.0, 0.02, -0.15])
    assert _radius(p) == pytest.approx(r)


def test_node_through_the_axis_and_its_position_on_the_line():
    line = np.array([[0.2, 0.0, 0.0], [0.05, 0.05, -0.2], [-0.05, -0.05, -0.4], [0.15, 0.0, -0.6]])
    s, r, p = find_node(line)
    assert r == pytest.approx(0.0, abs=1e-12)
    assert p == pytest.approx([0.0, 0.0, -0.3])
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    assert s == pytest.approx(seg[0] + 0.5 * seg[1])


@pytest.mark.parametrize("radii", [
    [0.2, 0.22, 0.27, 0.33, 0.4, 0.48],        # rising from the tow point (the wide branch's idea)
    [0.2, 0.15, 0.11, 0.08, 0.06, 0.05],       # falling all the way: the minimum is the tip
    [0.05, 0.08, 0.12, 0.15, 0.17, 0.18],      # rising: the minimum is the tow point
    [0.2] * 6,                                 # hanging straight at rest
])
def test_monotonic_or_end_minimum_is_no_node(radii):
    line = np.array([[r * math.cos(0.3), r * math.sin(0.3), -0.1 * k] for k, r in enumerate(radii)])
    assert find_node(line) is None
    assert find_node(line, depth=0.0, floor=0.0) is None   # not even without a margin


def test_a_shallow_waist_is_no_node():
    """Like the benchmark's wide branch at 5.808 rad/s (13 % below the tow radius)."""
    line = np.array([[0.2286, 0, 0], [0.1985, 0, -0.066], [0.2238, 0, -0.128], [0.293, 0, -0.188],
                     [0.386, 0, -0.247], [0.493, 0, -0.306]])
    assert find_node(line) is None
    s, r, _ = find_node(line, depth=0.1)
    assert r / 0.2286 == pytest.approx(0.868, abs=0.005) and 0.0 < s < 0.15


def test_margin_is_two_thirds_of_the_nearer_end():
    def v(r_mid, r_tip=0.1):
        return np.array([[0.2, 0.0, 0.0], [r_mid, 0.0, -0.2], [r_tip, 0.0, -0.4]])
    assert find_node(v(0.032)) is not None            # 68 % below the tip
    assert find_node(v(0.035)) is None                # 65 %
    assert find_node(v(0.035, r_tip=0.3)) is not None  # the nearer end is now the tow point
    # the floor: a line lying within a few mm of the axis everywhere has no node
    tiny = np.array([[0.003, 0.0, 0.0], [0.0, 0.0, -0.25], [0.003, 0.0, -0.5]])
    assert find_node(tiny) is None and find_node(tiny, floor=0.0) is not None


def test_vertical_links_and_degenerate_lines():
    line = np.array([[0.2, 0, 0], [0.2, 0, -0.1], [0.01, 0, -0.2], [0.01, 0, -0.3], [0.15, 0, -0.4]])
    s, r, _ = find_node(line)       # the minimum is a whole vertical link: its top is reported
    assert r == pytest.approx(0.01) and s == pytest.approx(0.1 + math.hypot(0.19, 0.1))
    assert find_node(line[:2]) is None and find_node(np.zeros((0, 3))) is None


# ---------------------------------------------------------------- the twin in steady whirl
SPEEDS = (3.872, 5.808, 8.711, 10.066)


@pytest.fixture(scope="module")
def whirl(benchmark_cfg):
    """Observations over 20-23 s at constant speed after a 10 s spin-up from rest (the
    twin's steady_point settles these by 16-21 s to 1e-3 of the length)."""
    out = {}
    for w in SPEEDS:
        t0 = time.perf_counter()
        twin, obs = Twin(benchmark_cfg), []
        twin.follow(ConstantSpeed(w, 10.0), 23.0,
                    lambda tw: None if tw.time < 20.0 - 1e-9 else obs.append(tw.observe()))
        out[w] = obs
        print(f"\n{w} rad/s: {len(obs)} samples, wall {time.perf_counter() - t0:.1f} s", end="")
    return out


def _summary(obs):
    s = np.array([o.node_s_m for o in obs], dtype=float)
    r = np.array([o.node_radius_m for o in obs], dtype=float)
    return s, r


@pytest.mark.parametrize("omega", [3.872, 5.808])
def test_no_node_before_the_jump(whirl, omega):
    obs = whirl[omega]
    tip = np.mean([o.tip_radius_m for o in obs]) / INCH
    print(f"\n{omega} rad/s: tip radius {tip:.2f} in, nodes in {sum(o.node_s_m is not None for o in obs)}"
          f"/{len(obs)} samples")
    assert tip > 19.0                                    # the wide branch (ADAMS: 19.46, 19.45 in)
    assert all(o.node_s_m is None and o.node_radius_m is None and o.node_position_m is None for o in obs)


# measured: 8.711: s 0.4975 m (19.59 in), r 4.2-4.4 mm; 10.066: s 0.5350 m (21.06 in), r 1.4-2.1 mm
@pytest.mark.parametrize("omega,s_m,r_m", [(8.711, 0.4975, 0.0043), (10.066, 0.5350, 0.0018)])
def test_node_past_the_jump(whirl, benchmark_cfg, omega, s_m, r_m):
    obs = whirl[omega]
    assert all(o.node_s_m is not None for o in obs)
    s, r = _summary(obs)
    tip = np.mean([o.tip_radius_m for o in obs])
    print(f"\n{omega} rad/s: node at s = {s.mean():.4f} m ({s.mean() / INCH:.2f} in) of "
          f"{benchmark_cfg.tether.length} m, s {s.min():.4f}..{s.max():.4f} m; radius {r.mean() * 1e3:.2f} mm "
          f"({r.mean() / INCH:.3f} in), {r.min() * 1e3:.2f}..{r.max() * 1e3:.2f} mm; tip radius "
          f"{tip / INCH:.2f} in")
    assert tip / INCH < 5.0                                   # the narrow branch
    assert s == pytest.approx(s_m, abs=0.005)                 # every sample, within 5 mm
    assert r == pytest.approx(r_m, abs=0.0015)
    assert 0.0 < s.min() and s.max() < benchmark_cfg.tether.length   # inside the line
    for o in obs[::50]:
        assert _radius(o.node_position_m) == pytest.approx(o.node_radius_m, abs=1e-12)
        assert o.node_radius_m < min(o.tip_radius_m, benchmark_cfg.tow_radius) / 3


def test_no_node_at_rest(benchmark_cfg):
    o = Twin(benchmark_cfg).observe()
    assert o.node_s_m is None and o.node_radius_m is None and o.node_position_m is None


# ---------------------------------------------------------------- the node in the recordings
LINE = np.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.0, 0.01, -0.3], [-0.15, 0.0, -0.6]])
NODE = find_node(LINE[1:])        # just past the middle vertex, about 1 cm from the axis


def _obs(t, node: bool) -> Observation:
    line = LINE
    found = find_node(line[1:]) if node else None
    assert (found is not None) == node
    s, r, p = found if found else (None, None, None)
    return Observation(time_s=t, arm_angle_rad=0.0, omega_rad_s=9.0, tip_radius_m=0.15, verticality_m=0.6,
                       tip_position_m=line[-1], polyline_m=line, load_torque_Nm=0.0,
                       node_s_m=s, node_radius_m=r, node_position_m=p)


def _read(rrd):
    """entity -> list of (time, row count) for each chunk row on the time timeline."""
    seen = {}
    for chunk in RrdReader(str(rrd)).stream():
        if chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        if "time" not in batch.schema.names:
            continue
        t = batch.column("time").to_numpy().astype("timedelta64[ns]").astype(np.int64) / 1e9
        cols = [n for n in batch.schema.names if n.endswith(":positions") or n.endswith(":scalars")]
        for i, ti in enumerate(t):
            vals = [batch.column(c)[i].as_py() for c in cols]
            seen.setdefault(chunk.entity_path, []).append((float(ti), vals))
    return {k: sorted(v, key=lambda x: x[0]) for k, v in seen.items()}


def test_twin_stream_logs_the_node(tmp_path):
    from rigd.record.twin_stream import TwinStream, file_recording
    rrd = tmp_path / "twin.rrd"
    rec = file_recording(rrd)
    stream = TwinStream(rec, shape_hz=50.0)
    for k in range(10):                                  # 0.02 s apart: a shape each
        stream.add(_obs(0.02 * k, node=k >= 5))
    stream.flush()
    rec.flush()
    rec.disconnect()
    seen = _read(rrd)
    node = seen["/twin/node"]
    assert [t for t, _ in node] == pytest.approx([0.02 * k for k in range(10)])
    assert all(not v[0] for _, v in node[:5])            # empty while there is none
    for _, v in node[5:]:
        assert np.asarray(v[0]) == pytest.approx(NODE[2][None, :], abs=1e-6)
    radius = seen["/twin/node_radius_m"]
    assert [t for t, _ in radius] == pytest.approx([0.02 * k for k in range(5, 10)])
    assert all(v[0] == pytest.approx([NODE[1]]) for _, v in radius)


def test_run_recording_logs_the_node(tmp_path):
    from rigd.record.run_recording import RunRecording
    rrd = tmp_path / "run.rrd"
    rec = RunRecording(rrd, shape_hz=25.0)
    for k in range(10):                                  # 0.05 s apart: a shape each
        rec.twin(0.05 * k, _obs(0.05 * k, node=k % 2 == 1))
    rec.close()
    seen = _read(rrd)
    node = seen["/twin/node"]
    assert len(node) == 10 and [bool(v[0]) for _, v in node] == [k % 2 == 1 for k in range(10)]
    radius = seen["/twin/node_radius_m"]
    assert [t for t, _ in radius] == pytest.approx([0.05 * k for k in range(1, 10, 2)])
