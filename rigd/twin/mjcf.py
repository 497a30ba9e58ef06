"""MJCF for the tether twin, built from a validated TwinConfig.

Layout: a kinematically driven arm (hinge about world z at the origin, tow point at
(R, 0, 0)), then a chain of rigid links hanging from the tow point, each body's frame at
its upper joint with the link along local -z, and an optional drogue welded at the last
link's lower end. No contacts. The drag parameters ride along in the model as the custom
numeric field `rigd_drag` that the compiled callback reads (see _drag.c).
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET

from rigd.config import TwinConfig

DRAG_FIELD = "rigd_drag"
DRAG_VERSION = 2          # the record layout (version 2: law and d/nu); the C side checks it
DRAG_HEADER = 6
DRAG_RECORD = 8
KIND_ADAMS, KIND_CROSSFLOW, KIND_SPHERE = 0, 1, 2
# how a record's coefficient depends on the Reynolds number (see _drag.c)
LAW_CONSTANT, LAW_WHITE_CYLINDER, LAW_SCHILLER_NAUMANN = 0, 1, 2
ARM_BODY = "arm"
ARM_JOINT = "arm"
# export only (for_export=True, `rigd twin export`): what MuJoCo's own viewer needs to drive
# and frame the model. The twin's model has neither: it drives the arm kinematically, and an
# actuator would change its dynamics (a velocity actuator at ctrl 0 applies -kv*qvel, and
# implicitfast folds actuator velocity derivatives into the step).
ARM_ACTUATOR = "arm_speed"
CAMERA = "rig"
ARM_SPEED_RANGE_RAD_S = 30.0
ARM_SPIN_UP_S = 0.3              # the exported velocity servo's time constant (armature / kv)


def link_name(i: int) -> str:
    return f"link{i + 1}"


def _fmt(*values: float) -> str:
    return " ".join(repr(float(v)) for v in values)


def link_inertia(cfg: TwinConfig) -> tuple[float, float]:
    """(transverse, axial) about the link's COM."""
    inertia = cfg.tether.inertia
    if inertia.mode == "explicit":
        return inertia.transverse, inertia.axial
    m, l, r = cfg.link_mass, cfg.link_length, cfg.tether.diameter / 2
    return m * (l * l / 12 + r * r / 4), m * r * r / 2  # solid cylinder


def drogue_inertia(cfg: TwinConfig) -> float:
    d = cfg.drogue
    return d.inertia if d.inertia is not None else 0.4 * d.mass * (d.diameter / 2) ** 2


def drag_records(cfg: TwinConfig, body_ids: dict[str, int]) -> list[float]:
    """The rigd_drag field's contents: the k's include 1/2 rho C A, so the C side is generic."""
    rho = cfg.environment.air_density
    l, dia = cfg.link_length, cfg.tether.diameter
    nu = cfg.environment.kinematic_viscosity
    records: list[list[float]] = []
    law = {"constant": LAW_CONSTANT, "white": LAW_WHITE_CYLINDER}[cfg.drag.law]
    if cfg.drag.model != "none":
        for i in range(cfg.tether.links):
            bid = body_ids[link_name(i)]
            if cfg.drag.model == "adams":
                k = 0.5 * rho * cfg.drag.cd * dia * l
                # the force's point along the link's axis, from the joint: its end or its COM
                at = -l if cfg.drag.applied_at in (None, "lower-end") else -l / 2
                records.append([bid, KIND_ADAMS, k, 0.0, at, 0, 0, 0])
            else:
                kn = 0.5 * rho * (cfg.drag.law_factor if law != LAW_CONSTANT else cfg.drag.cd) * dia * l
                kt = 0.5 * rho * cfg.drag.ct * math.pi * dia * l
                records.append([bid, KIND_CROSSFLOW, kn, kt, 0.0, law, dia / nu, 0])
    drogue = cfg.drogue
    if drogue is not None and (drogue.cd > 0 or drogue.law != "constant"):
        area = math.pi / 4 * drogue.diameter ** 2
        law = {"constant": LAW_CONSTANT, "schiller-naumann": LAW_SCHILLER_NAUMANN}[drogue.law]
        c = drogue.law_factor if law != LAW_CONSTANT else drogue.cd
        records.append([body_ids["drogue"], KIND_SPHERE, 0.5 * rho * c * area, 0, 0, law, drogue.diameter / nu, 0])
    header = [DRAG_VERSION, len(records), cfg.drag.fade_in, *cfg.environment.wind]
    return header + [x for rec in records for x in rec]


def _camera_axes(pos, target, up=(0.0, 0.0, 1.0)) -> tuple[float, ...]:
    """MJCF xyaxes for a camera at `pos` looking at `target` (it looks along its -z)."""
    f = [t - p for t, p in zip(target, pos)]
    n = math.sqrt(sum(c * c for c in f))
    f = [c / n for c in f]
    x = [f[1] * up[2] - f[2] * up[1], f[2] * up[0] - f[0] * up[2], f[0] * up[1] - f[1] * up[0]]
    n = math.sqrt(sum(c * c for c in x))
    x = [c / n for c in x]
    y = [x[1] * f[2] - x[2] * f[1], x[2] * f[0] - x[0] * f[2], x[0] * f[1] - x[1] * f[0]]
    return (*x, *y)


def build_mjcf(cfg: TwinConfig, body_ids: dict[str, int] | None = None, for_export: bool = False) -> str:
    """The MJCF text. Body ids are fixed by the tree order: world 0, arm 1, links 2.., drogue.
    `for_export`: add what MuJoCo's viewer needs to drive and see the model (`rigd twin
    export`): a velocity actuator on the arm joint (its slider is the arm's speed, rad/s), a
    camera framing the axis, arm and line, and the free camera's framing. The twin never
    uses it (see ARM_ACTUATOR); without it the text is exactly the twin's."""
    n = cfg.tether.links
    l, radius = cfg.link_length, cfg.tether.diameter / 2
    if body_ids is None:
        body_ids = {ARM_BODY: 1, **{link_name(i): 2 + i for i in range(n)}}
        if cfg.drogue is not None:
            body_ids["drogue"] = 2 + n
    root = ET.Element("mujoco", model="rigd-tether")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    opt = ET.SubElement(root, "option", timestep=repr(cfg.physics.timestep),
                        gravity=_fmt(0, 0, -cfg.environment.gravity),
                        integrator=cfg.physics.integrator)
    # contacts are never needed; MuJoCo's own fluid model is replaced by rigd's drag
    ET.SubElement(opt, "flag", contact="disable")
    vis = ET.SubElement(root, "visual")
    ET.SubElement(vis, "global", offwidth="1280", offheight="720")
    ET.SubElement(vis, "map", znear="0.001")
    reach = cfg.tow_radius + cfg.tether.length
    target = (0.0, 0.0, -0.45 * cfg.tether.length)
    if for_export:
        # the free camera's default: looking at the middle of the line, far enough for the
        # line whirled out to its full reach
        ET.SubElement(root, "statistic", center=_fmt(*target), extent=repr(float(reach)))
        vis.find("global").set("azimuth", "-50")
        vis.find("global").set("elevation", "-15")
    custom = ET.SubElement(root, "custom")
    ET.SubElement(custom, "numeric", name=DRAG_FIELD,
                  data=_fmt(*drag_records(cfg, body_ids)))
    world = ET.SubElement(root, "worldbody")
    ET.SubElement(world, "light", pos="0 0 2", dir="0 0 -1")
    ET.SubElement(world, "geom", type="plane", size="1 1 0.01", pos=_fmt(0, 0, -1.2 * cfg.tether.length),
                  rgba="0.9 0.9 0.9 1")
    if for_export:
        d = 1.7 * reach
        pos = (target[0] + 0.62 * d, target[1] - 0.72 * d, target[2] + 0.32 * d)
        ET.SubElement(world, "camera", name=CAMERA, mode="fixed", pos=_fmt(*pos),
                      xyaxes=_fmt(*_camera_axes(pos, target)), fovy="45")
    R = cfg.tow_radius
    arm = ET.SubElement(world, "body", name=ARM_BODY)
    ET.SubElement(arm, "joint", name=ARM_JOINT, type="hinge", axis="0 0 1",
                  armature=repr(cfg.physics.arm_inertia))
    # the arm's own mass does not matter (it is driven); keep it small and well formed
    ET.SubElement(arm, "inertial", pos=_fmt(R / 2, 0, 0), mass="0.01", diaginertia="1e-5 1e-5 1e-5")
    if R > 0:
        ET.SubElement(arm, "geom", type="capsule", fromto=_fmt(0, 0, 0, R, 0, 0), size="0.004",
                      mass="0", rgba="0.5 0.5 0.55 1")
    parent, pos = arm, (R, 0.0, 0.0)
    m = cfg.link_mass
    it, ia = link_inertia(cfg)
    stiffness, damping = cfg.joint_totals("stiffness"), cfg.joint_totals("damping")
    for i in range(n):
        body = ET.SubElement(parent, "body", name=link_name(i), pos=_fmt(*pos))
        jargs = dict(stiffness=repr(stiffness[i]), damping=repr(damping[i]))
        if cfg.joint.kind == "ball":
            ET.SubElement(body, "joint", name=f"j{i + 1}", type="ball", **jargs)
        else:
            # radial swing first, then lag: the pair is singular only for a link lying
            # horizontal along the direction of travel, which gravity never allows
            ET.SubElement(body, "joint", name=f"j{i + 1}r", type="hinge", axis="0 1 0", **jargs)
            ET.SubElement(body, "joint", name=f"j{i + 1}t", type="hinge", axis="1 0 0", **jargs)
        ET.SubElement(body, "inertial", pos=_fmt(0, 0, -l / 2), mass=repr(m), diaginertia=_fmt(it, it, ia))
        ET.SubElement(body, "geom", type="capsule", fromto=_fmt(0, 0, 0, 0, 0, -l),
                      size=repr(max(radius, 1e-4)), mass="0", rgba="0.2 0.4 0.9 1")
        parent, pos = body, (0.0, 0.0, -l)
    if cfg.drogue is not None:
        # welded: a spherical joint at the drogue's own centre (the dataset's) carries no
        # dynamics, since gravity and drag both act at that centre
        d = cfg.drogue
        drogue = ET.SubElement(parent, "body", name="drogue", pos=_fmt(*pos))
        di = drogue_inertia(cfg)
        ET.SubElement(drogue, "inertial", pos="0 0 0", mass=repr(d.mass), diaginertia=_fmt(di, di, di))
        ET.SubElement(drogue, "geom", type="sphere", size=repr(d.diameter / 2), mass="0",
                      rgba="0.9 0.3 0.2 1")
    if for_export:
        # a velocity servo: ctrl is the arm's speed; kv sets the spin-up time against the
        # arm's armature. MuJoCo's viewer has no rigd drag (that is the twin's callback).
        act = ET.SubElement(root, "actuator")
        ET.SubElement(act, "velocity", name=ARM_ACTUATOR, joint=ARM_JOINT,
                      kv=repr(cfg.physics.arm_inertia / ARM_SPIN_UP_S),
                      ctrlrange=_fmt(-ARM_SPEED_RANGE_RAD_S, ARM_SPEED_RANGE_RAD_S))
    ET.indent(root)
    return ET.tostring(root, encoding="unicode")
