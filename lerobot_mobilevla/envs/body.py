"""The quadruped's body: a Go2-sized base that tracks `[vx, vy, wz]` with a first-order lag.

The base is one MuJoCo body on four joints (slide x, slide y, hinge yaw, slide z), so it really collides
with the scene: velocity actuators push it (force-limited), walls push back. With actuator gain
`kv = mass / lag_s` the velocity follows the command as a first-order lag of time constant `lag_s`.
The z slide is position-controlled: the body lowers while `crawl` is active. A ball can ride on the back
(a weld that `unload` switches off, tipping the ball backwards). Legs are visual only.

Frames: world z up; the robot frame has x forward, y left, z up from the ground under the base centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

# Collision bit masks: the body hits props but not the floor; the ball hits everything.
FLOOR_BITS = 1
BODY_BITS = 2
PROP_BITS = FLOOR_BITS | BODY_BITS


@dataclass(frozen=True)
class BodyConfig:
    """Go2-like dimensions (metres, kilograms, seconds)."""

    length: float = 0.70
    width: float = 0.31
    height: float = 0.40  # top of the body above the ground when standing
    clearance: float = 0.05  # bottom of the collision box above the ground
    crawl_drop: float = 0.14  # how much lower the body is while crawling
    mass: float = 15.0
    lag_s: float = 0.2  # first-order lag of the velocity tracking
    max_force: float = 200.0  # N, per translational actuator
    camera_forward: float = 0.33  # camera optical centre, robot frame
    camera_up: float = 0.33
    ball_radius: float = 0.06
    ball_mass: float = 0.2
    unload_push: tuple[float, float] = (1.4, 0.3)  # m/s backward and upward given to the ball by `unload`


def add_robot(spec: mujoco.MjSpec, body: BodyConfig, camera_fovy_deg: float, with_ball: bool) -> None:
    """Add the robot (body "base", camera "ego", actuators "ax", "ay", "awz", "az") and optionally the ball."""
    half_h = (body.height - body.clearance) / 2.0
    centre_z = body.clearance + half_h
    base = spec.worldbody.add_body(name="base", pos=[0, 0, 0], gravcomp=1.0)
    base.add_joint(name="x", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0], damping=0.0)
    base.add_joint(name="y", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 1, 0], damping=0.0)
    base.add_joint(name="yaw", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1], damping=0.0)
    base.add_joint(
        name="z", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1], range=[-body.crawl_drop - 0.02, 0.02], limited=1
    )
    # inertia of a solid box of the body's size
    lx, ly, lz = body.length, body.width, body.height - body.clearance
    inertia = body.mass / 12.0 * np.array([ly**2 + lz**2, lx**2 + lz**2, lx**2 + ly**2])
    base.mass = body.mass
    base.inertia = inertia
    base.ipos = [0, 0, centre_z]
    base.explicitinertial = True
    base.add_geom(
        name="body_collision",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[body.length / 2, body.width / 2, half_h],
        pos=[0, 0, centre_z],
        contype=BODY_BITS,
        conaffinity=BODY_BITS,
        group=3,
        rgba=[0, 0, 0, 0],
        friction=[0.3, 0.005, 0.0001],
    )
    grey = [0.25, 0.25, 0.28, 1]
    trunk_z = body.height - 0.07
    visual = {"contype": 0, "conaffinity": 0, "group": 1}
    base.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.19, 0.095, 0.055], pos=[0, 0, trunk_z], rgba=grey, **visual)
    base.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.05, 0.07, 0.045], pos=[0.24, 0, trunk_z + 0.01], rgba=grey, **visual
    )
    for sx in (1, -1):
        for sy in (1, -1):
            hip = [0.19 * sx, 0.12 * sy, trunk_z - 0.02]
            knee = [0.19 * sx - 0.06 * sx, 0.13 * sy, (trunk_z - 0.02) / 2]
            foot = [0.19 * sx, 0.13 * sy, 0.02]
            base.add_geom(
                type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.022, 0, 0], fromto=[*hip, *knee], rgba=grey, **visual
            )
            base.add_geom(
                type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.018, 0, 0], fromto=[*knee, *foot], rgba=grey, **visual
            )
    base.add_camera(
        name="ego",
        pos=[body.camera_forward, 0, body.camera_up],
        xyaxes=[0, -1, 0, 0, 0, 1],
        fovy=camera_fovy_deg,
    )
    kv_lin = body.mass / body.lag_s
    kv_yaw = float(inertia[2]) / body.lag_s
    for name, joint, kv, force in (
        ("ax", "x", kv_lin, body.max_force),
        ("ay", "y", kv_lin, body.max_force),
        ("awz", "yaw", kv_yaw, body.max_force * 0.3),
    ):
        act = spec.add_actuator(name=name, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_velocity(kv=kv)
        act.forcerange = [-force, force]
        act.forcelimited = 1
    z_act = spec.add_actuator(name="az", target="z", trntype=mujoco.mjtTrn.mjTRN_JOINT)
    z_act.set_to_position(kp=4000.0, kv=400.0)
    if with_ball:
        add_ball(spec, body, "base", (-0.2, 0.0, body.height + body.ball_radius + 0.005))


def add_ball(spec: mujoco.MjSpec, body: BodyConfig, carrier: str, centre: tuple[float, float, float]) -> None:
    """Add the ball (free body "ball") at `centre` (m, the model's rest pose) welded to body `carrier`
    (equality "carry", on while carried)."""
    ball = spec.worldbody.add_body(name="ball", pos=list(centre))
    ball.add_freejoint(name="ball_free")
    ball.add_geom(
        name="ball_geom",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[body.ball_radius, 0, 0],
        mass=body.ball_mass,
        rgba=[0.95, 0.55, 0.1, 1],
        contype=PROP_BITS,
        conaffinity=PROP_BITS,
        condim=3,
        friction=[0.8, 0.01, 0.001],
        solref=[0.01, 1.0],
    )
    spec.add_equality(name="carry", type=mujoco.mjtEq.mjEQ_WELD, name1="ball", name2=carrier, objtype=mujoco.mjtObj.mjOBJ_BODY)
