"""The shared plant: the motor fit to the thesis's data, the tach's imperfections, the
tether load, and the plant faults, through the virtual rig."""
import math

import numpy as np
import pytest

from sim.faults import Faults
from sim.plant import MotorParams, MotorPlant, TachParams, steady_speed
from sim.tether_load import SPIDERWIRE_TABLE, SteadyTetherLoad, TwinTetherLoad, steady_table
from sim.virtual_rig import VirtualRig

RPM = 2 * math.pi / 60
OZ_IN = 0.0070615518


def run(plant, seconds, duty, **kw):
    edges = []
    for _ in range(int(round(seconds / 1e-3))):
        edges += plant.step(1e-3, duty, **kw)
    return edges


def test_motor_reproduces_the_points_it_was_fit_to():
    p = MotorPlant()
    run(p, 5.0, 1.0)
    assert p.omega_rad_s == pytest.approx(470 * RPM, rel=0.01)       # no load
    assert p.current_a == pytest.approx(0.140, rel=0.02)
    m = MotorParams()
    # 25 oz in at 300 rpm lies on the fitted speed-torque line
    k, r = m.k_nm_per_a, m.resistance_ohm
    w = (k * 12 / r - m.coulomb_nm - 25 * OZ_IN) / (k * k / r + m.viscous_nms)
    assert w == pytest.approx(300 * RPM, rel=0.02)


def test_open_loop_speed_matches_the_closed_form():
    p = MotorPlant()
    run(p, 5.0, 0.55)
    assert p.omega_rad_s == pytest.approx(steady_speed(p.motor, 0.55), rel=1e-6)


def test_one_marker_gives_one_edge_per_revolution():
    p = MotorPlant()
    run(p, 4.0, 0.8)
    edges = run(p, 2.0, 0.8)
    period = np.diff(edges).mean()
    assert period == pytest.approx(2 * math.pi / p.omega_rad_s, rel=1e-4)


def test_tach_imperfections():
    clean = MotorPlant(tach=TachParams(markers_per_rev=4, jitter_s=0.0))
    noisy = MotorPlant(tach=TachParams(markers_per_rev=4, marker_error_rad=0.02, jitter_s=20e-6,
                                       miss_prob=0.05, spurious_hz=5.0, seed=3))
    run(clean, 4.0, 0.8), run(noisy, 4.0, 0.8)
    e_clean, e_noisy = run(clean, 10.0, 0.8), run(noisy, 10.0, 0.8)
    assert len(e_noisy) == pytest.approx(len(e_clean) * 0.95 + 50, rel=0.05)
    d = np.diff(e_clean)
    assert np.ptp(d) < 1e-6 * d.mean()                               # ideal tape: equal pitches
    placed = MotorPlant(tach=TachParams(markers_per_rev=4, marker_error_rad=0.02, jitter_s=0.0, seed=3))
    run(placed, 4.0, 0.8)
    d = np.diff(run(placed, 2.0, 0.8))
    w = placed.omega_rad_s
    # a fixed pattern of pitches that repeats every revolution, about 0.02 rad off
    assert np.allclose(d[4:], d[:-4], rtol=1e-6)
    assert 0.005 / w < np.ptp(d) < 0.2 / w


def test_steady_tether_table_matches_the_twin():
    fresh = dict(steady_table("spiderwire-58in", [12.0, 25.0]))
    table = dict(SPIDERWIRE_TABLE)
    for w in (12.0, 25.0):
        assert fresh[w] == pytest.approx(table[w], rel=0.02)
    load = SteadyTetherLoad()
    assert load.torque(0, 0, 18.0) == pytest.approx(table[18.0])
    assert load.torque(0, 0, -12.0) == pytest.approx(-table[12.0])


def test_live_twin_load_follows_the_motor_spin_up():
    p = MotorPlant(load=TwinTetherLoad("russell-anderson-1977"))
    run(p, 4.0, 0.6)
    tau = p.load.torque(p.time_s, p.angle_rad, p.omega_rad_s)
    assert tau > 0
    unloaded = MotorPlant()
    run(unloaded, 4.0, 0.6)
    assert p.omega_rad_s < unloaded.omega_rad_s


@pytest.mark.parametrize("fault,check", [
    ("stall=1.0:1.0", lambda e: not any(1.0 <= t < 2.0 for t in e)),
    ("tach-dropout=1.0:1.0", lambda e: not any(1.0 <= t < 2.0 for t in e) and any(t >= 2.0 for t in e)),
])
def test_plant_faults_through_the_virtual_rig(fault, check):
    from rigd.link import rigd_mavlink as mav
    rig = VirtualRig(MotorPlant(), faults=Faults.parse([fault]))
    pc = mav.MAVLink(None, srcSystem=255)
    got = mav.MAVLink(None)
    got.robust_parsing = True
    seen = []
    rig.write(pc.rig_command_encode(0, 1, mav.RIG_CMD_ARM, 0).pack(pc))
    rig.write(pc.rig_command_encode(50000, 2, mav.RIG_CMD_SET_DUTY, 0).pack(pc))
    rig.ticks = 0
    for k in range(30):
        rig.step(0.1)
        rig.write(pc.rig_command_encode(0, 3 + k, mav.RIG_CMD_KEEPALIVE, 0).pack(pc))
        for m in got.parse_buffer(rig.read()) or []:
            if m.get_type() == "RIG_TELEMETRY":
                seen.append(m)
    edge_times = sorted({m.last_edge_ticks / 2e6 for m in seen if m.edge_count})
    assert check(edge_times)


def test_supply_sag_slows_the_motor():
    p, q = MotorPlant(), MotorPlant()
    run(p, 4.0, 0.8)
    run(q, 4.0, 0.8, supply_v=9.0)
    assert q.omega_rad_s == pytest.approx(steady_speed(q.motor, 0.8 * 9 / 12), rel=1e-3)
    assert Faults.parse(["sag=1:2:9"]).supply(2.0, 12.0) == 9.0


def test_fault_specs_are_validated():
    with pytest.raises(ValueError, match="--fault unplug=3: expected AT_S:FOR_S"):
        Faults.parse(["unplug=3"])
    with pytest.raises(ValueError, match="--fault garbage=2: RATE must be within 0..1"):
        Faults.parse(["garbage=2"])
    with pytest.raises(ValueError, match="unknown fault"):
        Faults.parse(["lightning=1"])
