"""The tether twin: a MuJoCo model, the compiled drag, a kinematic arm, and observables.

The arm is driven kinematically: at the start of each chunk of physics steps its angle and
speed are set to the motion's, and a generalized force gives it the chunk's acceleration
through its large armature, so the tether feels the imposed motion (the arm is far heavier
than the tether, as on the rig).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import mujoco
import numpy as np

from rigd.config import TwinConfig
from rigd.twin import drag
from rigd.twin.errors import TwinUnstable  # noqa: F401  (raised here, re-exported)
from rigd.twin.mjcf import ARM_BODY, ARM_JOINT, build_mjcf, link_name
from rigd.twin.motion import Motion


def stability_advice(cfg: TwinConfig) -> list[str]:
    """What could make this model integrate stably, for a TwinUnstable message."""
    advice = [f"physics.timestep={cfg.physics.timestep / 2:g} (now {cfg.physics.timestep:g} s)"]
    if cfg.tether.links > 1:
        # the chain's zigzag modes are what diverge first (README, "The rig's line")
        advice.append(f"tether.bending_damping={max(2 * cfg.tether.bending_damping, 5e-8):g} "
                      f"(now {cfg.tether.bending_damping:g} N m^2 s; it leaves steady whirl alone)")
    if cfg.joint.kind == "ball":
        advice.append("joint.kind=hinge2 (a thin link's spin about itself is stiff and undriven)")
    if cfg.physics.integrator in ("Euler", "RK4"):
        advice.append("physics.integrator=implicitfast")
    return advice


@dataclass(frozen=True)
class Observation:
    time_s: float
    arm_angle_rad: float
    omega_rad_s: float
    tip_radius_m: float
    verticality_m: float
    tip_position_m: np.ndarray          # (3,) world frame
    polyline_m: np.ndarray              # (links + 2, 3): axis, tow point, each link's lower end
    load_torque_Nm: float               # torque the tether loads the arm with; + opposes + rotation


@dataclass
class Twin:
    cfg: TwinConfig
    chunk_steps: int = 10               # physics steps per arm update (10 ms at 1 kHz)
    model: mujoco.MjModel = field(init=False)
    data: mujoco.MjData = field(init=False)

    def __post_init__(self):
        drag.install()
        self.xml = build_mjcf(self.cfg)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._links = np.array([m.body(link_name(i)).id for i in range(self.cfg.tether.links)])
        if m.body(ARM_BODY).id != 1 or list(self._links) != list(range(2, 2 + len(self._links))):
            raise RuntimeError("unexpected body order in the tether model")  # drag records rely on it
        arm = m.joint(ARM_JOINT)
        self._arm_qpos = int(arm.qposadr[0])
        self._arm_dof = int(arm.dofadr[0])
        self._link_len = self.cfg.link_length
        mujoco.mj_forward(m, self.data)
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, self.data, full)
        self._arm_inertia = float(full[self._arm_dof, self._arm_dof])
        self._fed: tuple[float, float] = (0.0, 0.0)   # last (angle, speed) fed from outside

    # ------------------------------------------------------------------ stepping
    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def dt(self) -> float:
        return float(self.model.opt.timestep)

    def _chunk(self, theta0: float, omega0: float, omega1: float, nsteps: int) -> None:
        d = self.data
        d.qpos[self._arm_qpos] = theta0
        d.qvel[self._arm_dof] = omega0
        alpha = (omega1 - omega0) / (nsteps * self.dt)
        d.qfrc_applied[self._arm_dof] = self._arm_inertia * alpha
        t0 = d.time
        mujoco.mj_step(self.model, d, nsteps)
        if d.time < t0:  # MuJoCo resets the data when the integration blows up
            raise TwinUnstable(f"the twin's integration diverged near t = {t0:.3f} s; "
                               f"try {' or '.join(stability_advice(self.cfg))}")

    def follow(self, motion: Motion, until_s: float,
               on_chunk: Callable[["Twin"], bool | None] | None = None) -> None:
        """Step along a prescribed motion up to time `until_s`.

        `on_chunk(twin)` runs after every chunk; returning True stops early.
        """
        n, dt = self.chunk_steps, self.dt
        while self.time < until_s - 0.5 * dt:
            steps = min(n, max(1, int(round((until_s - self.time) / dt))))
            t0 = self.time
            th0, w0, _ = motion.state(t0)
            w1 = motion.omega(t0 + steps * dt)
            self._chunk(float(th0), float(w0), float(w1), steps)
            if on_chunk is not None and on_chunk(self):
                return

    def advance_to(self, t_s: float, arm_angle_rad: float, omega_rad_s: float) -> int:
        """Lockstep feed: run physics up to `t_s` towards the measured arm state.

        The arm starts from the previously fed state and its speed moves linearly to
        `omega_rad_s`; the fed angle is imposed at the next call. Returns the steps taken
        (the twin's time stays within one step of `t_s`).
        """
        steps = int(np.floor((t_s - self.time) / self.dt + 1e-9))
        th0, w0 = self._fed
        self._fed = (arm_angle_rad, omega_rad_s)
        if steps <= 0:
            return 0
        self._chunk(th0, w0, omega_rad_s, steps)
        return steps

    def reset_to_rest(self, t_s: float = 0.0, arm_angle_rad: float = 0.0, omega_rad_s: float = 0.0) -> None:
        """Hang the tether at rest again, with the clock at t_s and the arm's fed state given
        (the lockstep twin restarts this way after a divergence)."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.time = t_s
        self._fed = (arm_angle_rad, omega_rad_s)

    # ------------------------------------------------------------------ observables
    def observe(self) -> Observation:
        m, d = self.model, self.data
        mujoco.mj_forward(m, d)           # positions, velocities and forces at this instant
        mujoco.mj_rnePostConstraint(m, d)  # joint reaction forces (cfrc_int)
        links = self._links
        axes = d.xmat[links].reshape(-1, 3, 3)[:, :, 2]
        ends = d.xpos[links] - axes * self._link_len
        tow = d.xpos[links[0]].copy()
        tip = ends[-1].copy()
        polyline = np.vstack([[0.0, 0.0, tow[2]], tow, ends])
        # wrench of the arm on the chain (com-based at the root subtree's COM) -> torque about
        # the vertical axis through the origin; the tether loads the arm with its opposite
        b = links[0]
        c = d.subtree_com[m.body_rootid[b]]
        torque_c, force = d.cfrc_int[b, :3], d.cfrc_int[b, 3:]
        torque_o_z = torque_c[2] + c[0] * force[1] - c[1] * force[0]
        return Observation(
            time_s=float(d.time),
            arm_angle_rad=float(d.qpos[self._arm_qpos]),
            omega_rad_s=float(d.qvel[self._arm_dof]),
            tip_radius_m=float(np.hypot(tip[0], tip[1])),
            verticality_m=float(tow[2] - tip[2]),
            tip_position_m=tip,
            polyline_m=polyline,
            load_torque_Nm=float(torque_o_z),
        )
