"""The compiled drag: same forces as an independent numpy version, only on rigd's models."""
import mujoco
import numpy as np
import pytest

from rigd.twin import drag
from rigd.twin.engine import Twin
from rigd.twin.motion import ConstantSpeed
from rigd.twin.presets import load_twin_config


def _forces_after(cfg, seconds=3.0, omega=6.0):
    twin = Twin(cfg)
    twin.follow(ConstantSpeed(omega, 1.0), seconds)
    m, d = twin.model, twin.data
    mujoco.mj_forward(m, d)          # positions and velocities at this state
    return twin, compiled_wrench(m, d), drag.drag_wrench_numpy(m, d)


def compiled_wrench(m, d) -> np.ndarray:
    """The compiled drag's body wrenches (rigd_drag_xfrc, the records the callback sums)."""
    drag.write_xfrc(m, d)
    out = d.xfrc_applied.copy()
    d.xfrc_applied[:] = 0.0
    return out


@pytest.mark.parametrize("overrides", [
    [],                                                            # adams, drogue, fade done
    ["drag.model=crossflow", "drag.ct=0.05", "environment.wind=[1.5, -0.5, 0.2]"],
    ["drag.model=adams", "environment.wind=[0.0, 2.0, 0.0]", "drag.fade_in=10.0"],
    # the Reynolds-number laws, on the line (normal coefficient) and on the drogue
    ["drag.model=crossflow", "drag.law=white", "drag.law_factor=0.9", "drag.ct=0.02",
     "drogue.law=schiller-naumann"],
    # the drogue past Re 1000, where Schiller-Naumann hands over to 0.44
    ["drag.model=crossflow", "drogue.law=schiller-naumann", "environment.kinematic_viscosity=1e-6"],
])
def test_compiled_drag_matches_numpy(overrides):
    cfg = load_twin_config("russell-anderson-1977", overrides=overrides)
    _, c_forces, np_forces = _forces_after(cfg)
    assert np.abs(np_forces).max() > 1e-6
    np.testing.assert_allclose(c_forces, np_forces, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("preset, overrides", [
    ("russell-anderson-1977", []),                                   # ball joints, a drogue
    ("russell-anderson-1977", ["drag.model=crossflow", "drag.ct=0.05", "environment.wind=[1.5, -0.5, 0.2]"]),
    ("spiderwire-58in", []),                                         # two hinges per joint, 36 links
    ("spiderwire-58in", ["drag.applied_at=lower-end", "environment.wind=[0.0, 2.0, 0.0]"]),
])
def test_the_callbacks_joint_forces_are_the_body_wrenches_through_the_jacobians(preset, overrides):
    """The callback adds the drag to qfrc_passive itself, in O(bodies + dofs) (subtree sums
    through cdof); MuJoCo's own mapping of the same body wrenches (mj_applyFT: the full
    Jacobian of each body's COM) must give the same generalized forces."""
    cfg = load_twin_config(preset, overrides=overrides)
    twin = Twin(cfg)
    twin.follow(ConstantSpeed(8.0, 1.0), 2.5)
    m, d = twin.model, twin.data
    d.qvel[1:] += np.random.default_rng(1).normal(0.0, 0.5, m.nv - 1)   # links moving relative to each other
    mujoco.mj_forward(m, d)
    with_drag = d.qfrc_passive.copy()
    drag.uninstall()
    try:
        mujoco.mj_forward(m, d)
        without = d.qfrc_passive.copy()
    finally:
        drag.install()
    wrench = drag.drag_wrench_numpy(m, d)
    expected = np.zeros(m.nv)
    for b in range(1, m.nbody):
        mujoco.mj_applyFT(m, d, wrench[b, :3].copy(), wrench[b, 3:].copy(), d.xipos[b].copy(), b, expected)
    assert np.abs(expected).max() > 1e-7
    np.testing.assert_allclose(with_drag - without, expected, rtol=1e-9, atol=1e-12 * np.abs(expected).max())


def test_fade_in_scales_drag_smoothly():
    cfg = load_twin_config("russell-anderson-1977", overrides=["drag.fade_in=4.0"])
    twin = Twin(cfg)
    twin.follow(ConstantSpeed(5.0, 0.0), 2.0)  # half-way through the fade: STEP = 0.5
    m, d = twin.model, twin.data
    mujoco.mj_forward(m, d)
    faded = compiled_wrench(m, d)
    cfg_full = load_twin_config("russell-anderson-1977", overrides=["drag.fade_in=0.0"])
    full = Twin(cfg_full)
    full.data.qpos[:] = d.qpos
    full.data.qvel[:] = d.qvel
    full.data.time = d.time
    mujoco.mj_forward(full.model, full.data)
    np.testing.assert_allclose(faded, 0.5 * compiled_wrench(full.model, full.data), rtol=1e-9, atol=1e-15)


def test_crosswind_pushes_the_hanging_tether_downwind():
    cfg = load_twin_config("spiderwire-58in", overrides=["drag.model=crossflow", "drag.cd=1.2",
                                                         "environment.wind=[0.0, 3.0, 0.0]",
                                                         "joint.damping=1e-6"])
    twin = Twin(cfg)
    twin.follow(ConstantSpeed(0.0, 0.0), 10.0)
    tip = twin.observe().tip_position_m
    assert tip[1] > 0.05 * cfg.tether.length   # blown along +y
    assert abs(tip[0] - cfg.tow_radius) < 0.2 * tip[1]


def test_model_without_drag_field_is_untouched():
    xml = """<mujoco><worldbody><body><joint type="ball"/>
             <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.01"/></body></worldbody></mujoco>"""
    runs = []
    for installed in (True, False):
        drag.install() if installed else drag.uninstall()
        m = mujoco.MjModel.from_xml_string(xml)
        d = mujoco.MjData(m)
        d.qvel[:] = [1.0, 0.5, 0.0]
        mujoco.mj_step(m, d, 500)
        runs.append(d.qpos.copy())
    drag.install()
    np.testing.assert_array_equal(runs[0], runs[1])


def test_steady_load_torque_balances_drag_torque(benchmark_cfg):
    """At steady whirl the tether's angular momentum is constant: the torque it takes from
    the arm equals the moment of the drag about the axis."""
    twin = Twin(benchmark_cfg)
    twin.follow(ConstantSpeed(4.0, 5.0), 40.0)
    obs = twin.observe()
    f = drag.drag_wrench_numpy(twin.model, twin.data)
    xi = twin.data.xipos
    drag_moment_z = sum(np.cross(xi[b], f[b, :3])[2] + f[b, 5] for b in range(twin.model.nbody))
    assert obs.load_torque_Nm > 0
    assert obs.load_torque_Nm == pytest.approx(-drag_moment_z, rel=2e-3)


def test_the_reynolds_laws_are_the_published_correlations():
    # White (Viscous Fluid Flow) for a cylinder, Schiller & Naumann for a sphere, at Re 10, 100
    white, sphere = drag.LAW_WHITE_CYLINDER, drag.LAW_SCHILLER_NAUMANN
    assert drag.drag_coefficient(10.0, white) == pytest.approx(1 + 10 / 10 ** (2 / 3), rel=1e-12)
    assert drag.drag_coefficient(100.0, white) == pytest.approx(1.4642, abs=1e-4)
    assert drag.drag_coefficient(100.0, sphere) == pytest.approx(1.0917, abs=1e-4)
    assert drag.drag_coefficient(1000.0, sphere) == 0.44
    # the published fit steps by 0.35 % where it hands over to the constant 0.44
    assert drag.drag_coefficient(999.0, sphere) == pytest.approx(0.44, rel=4e-3)


def test_a_reynolds_law_scales_one_links_force_by_its_coefficient():
    """One link moving sideways at a known speed: the compiled force is the constant law's
    times C(Re)/cd, with Re from the normal speed and the line's diameter."""
    forces = {}
    for law in ("constant", "white"):
        cfg = load_twin_config("russell-anderson-1977-physical", overrides=[
            "tether.links=1", "drogue=none", f"drag.law={law}", "drag.cd=1.0", "drag.fade_in=0"])   # cd 1: C(Re) alone
        twin = Twin(cfg)
        m, d = twin.model, twin.data
        mujoco.mj_forward(m, d)
        d.qvel[:] = 0.0
        d.qvel[0] = 2.0                         # the arm turns: the hanging link moves sideways
        mujoco.mj_forward(m, d)
        b = m.nbody - 1
        forces[law] = np.linalg.norm(compiled_wrench(m, d)[b, :3])
        speed = 2.0 * np.linalg.norm(d.xipos[b, :2])
    re = speed * cfg.tether.diameter / cfg.environment.kinematic_viscosity
    assert 5 < re < 100                          # the regime where C(Re) departs most from 1
    assert forces["white"] / forces["constant"] == pytest.approx(
        drag.drag_coefficient(re, drag.LAW_WHITE_CYLINDER), rel=1e-9)


def test_a_law_at_rest_gives_no_force_and_no_nan():
    cfg = load_twin_config("russell-anderson-1977-physical", overrides=[
        "drag.law=white", "drogue.law=schiller-naumann", "drag.fade_in=0"])
    twin = Twin(cfg)
    mujoco.mj_forward(twin.model, twin.data)
    f = compiled_wrench(twin.model, twin.data)
    assert np.all(np.isfinite(f)) and np.abs(f).max() == 0.0
    assert np.all(np.isfinite(twin.data.qfrc_passive))


def test_a_cylinder_law_on_the_isotropic_form_is_refused_in_one_line():
    from rigd.config import ConfigError
    with pytest.raises(ConfigError) as err:
        load_twin_config("russell-anderson-1977", overrides=["drag.law=white"])
    msg = str(err.value)
    assert "--set drag.law=white" in msg and "crossflow" in msg and "\n" not in msg


def test_a_law_factor_without_a_law_is_refused():
    from rigd.config import ConfigError
    with pytest.raises(ConfigError, match="law_factor scales a Reynolds law"):
        load_twin_config("russell-anderson-1977-physical", overrides=["drag.law_factor=0.8"])


def test_a_build_from_older_sources_is_refused(monkeypatch):
    """A compiled callback without the record layout this rigd writes would read the
    records another way: installing it must fail, naming the fix."""
    class OldBuild:                                     # the ABI check passes, no layout symbol
        rigd_abi_version = staticmethod(mujoco.mj_version)
    monkeypatch.setattr(drag, "_lib", OldBuild())
    with pytest.raises(RuntimeError, match="older sources.*reinstall rigd"):
        drag.check_abi()


def test_a_build_that_puts_the_drag_in_xfrc_applied_is_refused(monkeypatch):
    """A callback from before the drag contract had a number wrote body wrenches to
    xfrc_applied, which this rigd's observation adds again for the arm's load: refused,
    saying which contract each side has."""
    class XfrcBuild:                                    # the right ABI and record layout, no contract
        rigd_abi_version = staticmethod(mujoco.mj_version)
        rigd_drag_layout = staticmethod(lambda: drag.DRAG_VERSION)
    monkeypatch.setattr(drag, "_lib", XfrcBuild())
    with pytest.raises(RuntimeError, match=r"drag contract 1; .*needs contract 2\).*reinstall rigd"):
        drag.check_abi()
