"""The tether twin: a MuJoCo model, the compiled drag, a kinematic arm, and observables.

The arm is driven kinematically: at the start of each chunk of physics steps its angle and
speed are set to the motion's, and a generalized force gives it the chunk's acceleration
through its large armature, so the tether feels the imposed motion (the arm is far heavier
than the tether, as on the rig).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable

import mujoco
import numpy as np

from rigd.config import TwinConfig
from rigd.twin import drag
from rigd.twin.errors import TwinUnstable  # noqa: F401  (raised here, re-exported)
from rigd.twin.mjcf import ARM_BODY, ARM_JOINT, build_mjcf, link_name
from rigd.twin.motion import Motion

log = logging.getLogger(__name__)


def stability_advice(cfg: TwinConfig) -> list[str]:
    """What could make this model integrate stably, most likely cure first, for a
    TwinUnstable message (README, "The rig's line": a chain's zigzag modes diverge first,
    and a smaller step alone did not cure them)."""
    advice = []
    if cfg.tether.links > 1:
        advice.append(f"tether.bending_damping={max(2 * cfg.tether.bending_damping, 1e-7):g} "
                      f"(now {cfg.tether.bending_damping:g} N m^2 s; it leaves steady whirl alone)")
    if cfg.joint.kind == "ball":
        advice.append("joint.kind=hinge2 (a thin link's spin about itself is stiff and undriven)")
    if cfg.physics.integrator != "implicit":
        advice.append(f"physics.integrator=implicit (now {cfg.physics.integrator}; it costs more per step)")
    advice.append(f"physics.timestep={cfg.physics.timestep / 2:g} (now {cfg.physics.timestep:g} s)")
    return advice


_BAD_STATE = [int(w) for w in (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                                mujoco.mjtWarning.mjWARN_BADQACC)]


def _bad_state_warnings(d) -> int:
    """How many times MuJoCo has found a non-finite or huge state and reset the data."""
    return int(d.warning.number[_BAD_STATE].sum())     # one array read: this runs twice a chunk


def _mujoco_warning(text: str) -> None:
    # MuJoCo prints its own warning when a step blows up; TwinUnstable says it in one line
    log.debug("MuJoCo: %s", text)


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
    # the node (see find_node); all three None when the line has none
    node_s_m: float | None = None       # arc length along the line from the tow point to the node
    node_radius_m: float | None = None  # the node's distance from the rotation axis (world z)
    node_position_m: np.ndarray | None = None   # (3,) world frame

    # A node lies below both end radii by at least the larger of these margins (find_node):
    NODE_DEPTH = 2 / 3                  # ... a fraction of the nearer end's radius
    NODE_FLOOR = 0.01                   # ... a fraction of the line's length

    @staticmethod
    def find_node(line, depth: float = NODE_DEPTH, floor: float = NODE_FLOOR):
        """The node of a line given as points from the tow point to the tip, (n, 3), world
        frame (`polyline_m[1:]`): (arc length from the tow point, radius, (3,) position),
        or None when it has none.

        Radius is the distance from the rotation axis (world z). Along each straight link
        r^2 is quadratic in arc length, so r(s) is minimised exactly on each link, not only
        at its ends. The node is the deepest interior local minimum of r(s), and it must be
        pronounced: r_node < r_end - max(depth * r_end, floor * length), r_end the smaller
        of the tow and tip radii. Such a minimum is below both ends, hence interior; one at
        the tow point or the tip, or a radius that only rises or only falls, is no node.

        The margin, by default 2/3 of the nearer end's radius (the line passes at least three
        times closer to the axis than where it is held and where it ends), is scale-free, so
        it holds at any tow radius and speed. On the benchmark the wide branch is not
        monotonic: its upper links swing in below the tow point before the line flares out,
        a waist that deepens towards the jump, 3 % of the tow radius deep at 4.646 rad/s,
        13 % at 5.808, 33 % at 7.0 and up to 48 % while the line lingers near the fold at
        7.163; the narrow branch's waist is 88 % deep at 7.0 (approached from above), 90 %
        at 7.163 and more at higher speeds (the line passes within 0.2 in of the axis at
        8.711). 2/3 lies mid-gap. The floor (1 % of the length, 6.5 mm on the benchmark)
        keeps a line lying near the axis everywhere (a tow radius near zero) from showing
        a node made of jitter.
        """
        pts = np.asarray(line, dtype=float).reshape(-1, 3).tolist()   # floats: faster than
        if len(pts) < 3:                                              # numpy for a few links
            return None
        best_r2, best_k, best_u = float("inf"), 0, 0.0
        for k, ((x0, y0, _), (x1, y1, _)) in enumerate(zip(pts, pts[1:])):
            dx, dy = x1 - x0, y1 - y0
            dd = dx * dx + dy * dy
            # closest approach to the axis on this link (a vertical link: its top)
            u = min(max(-(x0 * dx + y0 * dy) / dd, 0.0), 1.0) if dd > 0.0 else 0.0
            cx, cy = x0 + u * dx, y0 + u * dy
            if cx * cx + cy * cy < best_r2:
                best_r2, best_k, best_u = cx * cx + cy * cy, k, u
        r = best_r2 ** 0.5
        r_end = min(pts[0][0] ** 2 + pts[0][1] ** 2, pts[-1][0] ** 2 + pts[-1][1] ** 2) ** 0.5
        if not r < (1.0 - depth) * r_end:
            return None
        seg = np.linalg.norm(np.diff(np.asarray(pts), axis=0), axis=1)
        if not r < r_end - floor * float(seg.sum()):
            return None
        a, b = np.asarray(pts[best_k]), np.asarray(pts[best_k + 1])
        return float(seg[:best_k].sum() + best_u * seg[best_k]), r, a + best_u * (b - a)


@dataclass
class Twin:
    cfg: TwinConfig
    chunk_steps: int = 10               # physics steps per arm update (10 ms at 1 kHz)
    model: mujoco.MjModel = field(init=False)
    data: mujoco.MjData = field(init=False)

    def __post_init__(self):
        drag.install()
        mujoco.set_mju_user_warning(_mujoco_warning)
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
        bad_before = _bad_state_warnings(d)
        mujoco.mj_step(self.model, d, nsteps)
        # MuJoCo resets the data (its clock to 0) when the integration blows up and goes on
        # stepping from there, counting a warning: a reset in the first step from t = 0 leaves
        # no trace in the clock, so the counters decide
        if _bad_state_warnings(d) > bad_before or d.time < t0 + (nsteps - 0.5) * self.dt:
            raise TwinUnstable(f"the twin's integration diverged between t = {t0:.3f} and "
                               f"{t0 + nsteps * self.dt:.3f} s; "
                               f"try {' or '.join(stability_advice(self.cfg))}")

    def follow(self, motion: Motion, until_s: float,
               on_chunk: Callable[["Twin"], bool | None] | None = None) -> None:
        """Step along a prescribed motion up to time `until_s`.

        `on_chunk(twin)` runs after every chunk; returning True stops early.
        """
        dt = self.dt
        plan, k = None, 0
        while self.time < until_s - 0.5 * dt:
            t0 = self.time
            if plan is None or k == len(plan[0]) or plan[0][k] != t0:
                plan, k = self._plan(motion, t0, until_s), 0
            _, steps, theta0, omega0, omega1 = plan
            self._chunk(float(theta0[k]), float(omega0[k]), float(omega1[k]), steps[k])
            k += 1
            if on_chunk is not None and on_chunk(self):
                return

    PLAN_CHUNKS = 64

    def _plan(self, motion: Motion, t0: float, until_s: float) -> tuple:
        """The next chunks' start times, steps and arm states, the motion evaluated once for
        all of them (as numpy arrays: per chunk it cost as much as 10 steps of a 5-link line).
        The times are those MuJoCo's clock will read (it adds the timestep once a step);
        follow() plans again wherever the clock says otherwise."""
        n, dt = self.chunk_steps, self.dt
        starts, steps, t = [], [], t0
        while t < until_s - 0.5 * dt and len(starts) < self.PLAN_CHUNKS:
            k = min(n, max(1, int(round((until_s - t) / dt))))
            starts.append(t)
            steps.append(k)
            for _ in range(k):
                t += dt
        at = np.asarray(starts)
        theta0, omega0, _ = motion.state(at)
        omega1 = motion.omega(at + np.asarray(steps) * dt)
        return starts, steps, np.atleast_1d(theta0), np.atleast_1d(omega0), np.atleast_1d(omega1)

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

    def close(self) -> None:
        """Nothing to release in process (rigd.twin.twin_process's twin ends its child)."""

    # ------------------------------------------------------------------ observables
    def observe(self) -> Observation:
        m, d = self.model, self.data
        mujoco.mj_forward(m, d)           # positions, velocities and forces at this instant
        # joint reaction forces (cfrc_int), with the drag as the body forces it is (the step
        # adds it to qfrc_passive, which cfrc_int does not see)
        drag.write_xfrc(m, d)
        mujoco.mj_rnePostConstraint(m, d)
        d.xfrc_applied[:] = 0.0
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
        node = Observation.find_node(polyline[1:])
        node_s, node_r, node_p = node if node is not None else (None, None, None)
        return Observation(
            time_s=float(d.time),
            arm_angle_rad=float(d.qpos[self._arm_qpos]),
            omega_rad_s=float(d.qvel[self._arm_dof]),
            tip_radius_m=float(np.hypot(tip[0], tip[1])),
            verticality_m=float(tow[2] - tip[2]),
            tip_position_m=tip,
            polyline_m=polyline,
            load_torque_Nm=float(torque_o_z),
            node_s_m=node_s,
            node_radius_m=node_r,
            node_position_m=node_p,
        )
