"""The shared plant: the motor fit to the thesis's data, the tach's imperfections, the
tether load, and the plant faults, through the virtual rig."""
import math

import numpy as np
import pytest

from rigd.link import rigd_mavlink as mav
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
        assert fresh[w] == pytest.approx(table[w], rel=2e-4)    # the table's 5 digits
    load = SteadyTetherLoad()
    assert load.torque(0, 0, 18.0) == pytest.approx(table[18.0])
    assert load.torque(0, 0, -12.0) == pytest.approx(-table[12.0])


@pytest.mark.parametrize("preset", ["russell-anderson-1977", "spiderwire-58in"])
def test_live_twin_load_follows_the_motor_spin_up(preset):
    p = MotorPlant(load=TwinTetherLoad(preset))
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


def test_new_fault_specs_are_validated_with_one_line_messages():
    cases = {"estop=3": "--fault estop=3: expected AT_S:FOR_S",
             "estop=a:1": "--fault estop=a:1: expected AT_S:FOR_S (numbers)",
             "estop=1:0": "--fault estop=1:0: AT_S must be >= 0 and FOR_S > 0",
             "reset=soon": "--fault reset=soon: expected AT_S (seconds, a number)",
             "reset=-1": "--fault reset=-1: AT_S must be a finite number >= 0",
             "misreport=overspeed": "--fault misreport=overspeed: unknown parameter 'overspeed' (one of "
                                    "watchdog_ms, telemetry_hz, min_edge_us, max_duty, pwm_hz, "
                                    "markers_per_rev, overspeed_us)"}
    for spec, message in cases.items():
        with pytest.raises(ValueError) as exc:
            Faults.parse([spec])
        assert str(exc.value) == message and "\n" not in str(exc.value)
    f = Faults.parse(["estop=1:0.5", "reset=2", "reset=0.5", "misreport=max_duty"])
    assert f.reset == [0.5, 2.0] and f.misreport == {mav.RIG_PARAM_MAX_DUTY}
    assert not f.estop_open(0.99) and f.estop_open(1.0) and not f.estop_open(1.5)


def test_device_faults_are_applied_once_each_on_the_simulated_clock():
    class Device:
        def __init__(self):
            self.calls = []

        def set_estop_input(self, open_):
            self.calls.append(("estop", open_))

        def reset(self):
            self.calls.append(("reset",))
    f, d = Faults.parse(["estop=0.010:0.005", "reset=0.012"]), Device()
    for k in range(30):                           # what sim.pty_server does before each slice
        f.apply_to_device(d, k * 1e-3)
    assert d.calls == [("estop", True), ("reset",), ("estop", False)]
    Faults().apply_to_device(object(), 1.0)       # no device faults: nothing is asked of it


def _exchange(rig, *msgs, seconds=0.005):
    pc = mav_pc()
    for m in msgs:
        rig.write(m(pc).pack(pc))
    rig.step(seconds)
    got = mav_rx().parse_buffer(rig.read()) or []
    return [m for m in got if m.get_type() != "BAD_DATA"]


def mav_pc():
    return mav.MAVLink(None, srcSystem=255)


def mav_rx():
    m = mav.MAVLink(None)
    m.robust_parsing = True
    return m


def test_misreport_fault_adds_one_to_the_read_back_of_that_param_only():
    rig = VirtualRig(MotorPlant(), faults=Faults.parse(["misreport=overspeed_us"]))
    got = _exchange(rig, lambda pc: pc.rig_param_get_encode(mav.RIG_PARAM_OVERSPEED_US),
                    lambda pc: pc.rig_param_set_encode(5000, mav.RIG_PARAM_OVERSPEED_US),
                    lambda pc: pc.rig_param_set_encode(3, mav.RIG_PARAM_MARKERS_PER_REV))
    values = [(m.param, m.value, m.result) for m in got if m.get_type() == "RIG_PARAM_VALUE"]
    assert values == [(mav.RIG_PARAM_OVERSPEED_US, 10001, mav.RIG_RESULT_OK),
                      (mav.RIG_PARAM_OVERSPEED_US, 5001, mav.RIG_RESULT_OK),
                      (mav.RIG_PARAM_MARKERS_PER_REV, 3, mav.RIG_RESULT_OK)]
    assert rig.p.overspeed_us == 5000                 # it holds the value; only the report lies


def test_misreport_is_refused_for_the_firmware_in_the_loop():
    from rigd.config import ConfigError
    from rigd.sim_command import make_device
    with pytest.raises(ConfigError, match=r"^--fault misreport: only the virtual rig can misreport"):
        make_device(True, ["misreport=max_duty"])


def test_estop_input_and_reset_of_the_virtual_rig():
    rig = VirtualRig(MotorPlant())
    _exchange(rig, lambda pc: pc.rig_command_encode(0, 1, mav.RIG_CMD_ARM, 0),
              lambda pc: pc.rig_command_encode(50000, 2, mav.RIG_CMD_SET_DUTY, 0))
    for k in range(10):                               # spin up, watchdog fed
        _exchange(rig, lambda pc: pc.rig_command_encode(0, 3 + k, mav.RIG_CMD_KEEPALIVE, 0), seconds=0.1)
    assert rig.state == mav.RIG_STATE_ARMED and rig.plant.omega_rad_s > 10
    rig.set_estop_input(True)
    current = rig.plant.current_a
    rig.slice()                                       # the next slice: stopped, latched, flagged
    assert rig.state == mav.RIG_STATE_ESTOP and rig.duty == 0 and rig.plant.current_a < current
    assert rig.faults_bits & mav.RIG_FAULT_ESTOP_INPUT and rig.faults_bits & mav.RIG_FAULT_ESTOP
    rig.set_estop_input(False)
    rig.slice()
    assert rig.state == mav.RIG_STATE_ESTOP and not rig.faults_bits & mav.RIG_FAULT_ESTOP_INPUT
    t_plant, omega, t_mcu = rig.plant.time_s, rig.plant.omega_rad_s, rig.time_s
    rig.reset()
    tel = [m for m in _exchange(rig, seconds=0.002) if m.get_type() == "RIG_TELEMETRY"]
    assert tel and tel[0].time_us < 2000 < t_mcu * 1e6 and tel[0].reset_cause == 2
    assert tel[0].state == mav.RIG_STATE_DISARMED and tel[0].faults == 0 and tel[0].edge_count == 0
    assert rig.plant.time_s > t_plant and 0 < rig.plant.omega_rad_s < omega   # coasting on


def test_estop_and_reset_faults_apply_when_rigd_steps_the_device_itself():
    from rigd.sim_command import make_device
    rig, _ = make_device(False, ["estop=0.1:0.1", "reset=0.5"])
    states = []
    for _ in range(70):
        rig.step(0.01)                              # as rigd's lockstep session does
        states.append((rig.time_s, rig.state, rig.faults_bits & mav.RIG_FAULT_ESTOP_INPUT, rig.reset_cause))
    assert states[5][1:] == (mav.RIG_STATE_DISARMED, 0, 1)
    assert states[12][1:] == (mav.RIG_STATE_ESTOP, mav.RIG_FAULT_ESTOP_INPUT, 1)
    assert states[30][1:] == (mav.RIG_STATE_ESTOP, 0, 1)               # latched after it closed
    assert states[-1][1:] == (mav.RIG_STATE_DISARMED, 0, 2)            # the reset cleared it
    assert states[-1][0] == pytest.approx(0.2) and rig.plant.time_s == pytest.approx(0.7)
