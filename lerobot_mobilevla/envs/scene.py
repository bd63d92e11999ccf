"""Scene description (props on a floor) -> a compiled MuJoCo model with the robot, and its occupancy grid.

A `Layout` is plain data (deterministic from a task's seed): the floor bounds, static `Prop`s, the robot's
start pose and whether a ball rides on its back. `build_model` turns it into an `MjModel` through MjSpec;
`occupancy_grid` rasterises the props that block a standing body into an `OccupancyGrid`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from .body import FLOOR_BITS, PROP_BITS, BodyConfig, add_ball, add_robot
from .planning import OccupancyGrid

_SHAPES = {"box": mujoco.mjtGeom.mjGEOM_BOX, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER, "sphere": mujoco.mjtGeom.mjGEOM_SPHERE}


@dataclass
class Prop:
    """A static scene object. `pos` is its centre (m); `size` MuJoCo half-sizes (box: hx, hy, hz;
    cylinder: r, hz; sphere: r); `yaw` radians. `crawlable` marks a bar the body passes only crouched."""

    name: str
    shape: str
    pos: tuple[float, float, float]
    size: tuple[float, ...]
    rgba: tuple[float, float, float, float]
    yaw: float = 0.0
    collide: bool = True
    crawlable: bool = False

    def footprint_halfsize(self) -> tuple[float, float]:
        """Half extents in the prop's own x/y (m)."""
        if self.shape == "box":
            return self.size[0], self.size[1]
        return self.size[0], self.size[0]

    def z_range(self) -> tuple[float, float]:
        """Bottom and top heights (m)."""
        hz = {"sphere": self.size[0], "cylinder": self.size[1] if len(self.size) > 1 else 0.0}.get(self.shape)
        hz = self.size[2] if hz is None else hz
        return self.pos[2] - hz, self.pos[2] + hz


@dataclass
class Layout:
    """Everything a world needs to build one episode's scene (metres, radians)."""

    bounds: tuple[float, float, float, float]  # xmin, xmax, ymin, ymax of the floor
    props: list[Prop] = field(default_factory=list)
    start: tuple[float, float, float] = (0.0, 0.0, 0.0)  # x, y, yaw
    with_ball: bool = False

    def prop(self, name: str) -> Prop:
        for p in self.props:
            if p.name == name:
                return p
        raise KeyError(f"no prop named {name!r}; props: {[p.name for p in self.props]}")


def build_model(layout: Layout, body: BodyConfig, camera_fovy_deg: float, timestep: float,
                backend: str = "kinematic") -> mujoco.MjModel:
    """Compile the layout plus the robot (`backend`: "kinematic" `body.add_robot`, or "go2" the legged Go2 of
    `go2_legged`) into an `MjModel` (no shadows, no reflections)."""
    spec = mujoco.MjSpec()
    spec.option.timestep = timestep
    spec.option.gravity = [0, 0, -9.81]
    spec.visual.quality.shadowsize = 0
    spec.visual.headlight.ambient = [0.45, 0.45, 0.45]
    spec.visual.headlight.diffuse = [0.4, 0.4, 0.4]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]
    xmin, xmax, ymin, ymax = layout.bounds
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    tex = spec.add_texture(
        name="floor_tex",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.55, 0.55, 0.52],
        rgb2=[0.45, 0.45, 0.43],
        width=64,
        height=64,
    )
    mat = spec.add_material(name="floor_mat", texrepeat=[(xmax - xmin) / 1.0, (ymax - ymin) / 1.0], reflectance=0.0)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
    spec.worldbody.add_light(pos=[cx, cy, 6.0], dir=[0.2, 0.1, -1.0], castshadow=False, diffuse=[0.5, 0.5, 0.5])
    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[(xmax - xmin) / 2 + 1.0, (ymax - ymin) / 2 + 1.0, 0.1],
        pos=[cx, cy, 0],
        material="floor_mat",
        contype=FLOOR_BITS,
        conaffinity=FLOOR_BITS,
    )
    for p in layout.props:
        if p.shape not in _SHAPES:
            raise ValueError(f"prop {p.name!r}: shape {p.shape!r} is not one of {sorted(_SHAPES)}")
        bits = PROP_BITS if p.collide else 0
        spec.worldbody.add_geom(
            name=p.name,
            type=_SHAPES[p.shape],
            size=list(p.size) + [0.0] * (3 - len(p.size)),
            pos=list(p.pos),
            quat=[math.cos(p.yaw / 2), 0, 0, math.sin(p.yaw / 2)],
            rgba=list(p.rgba),
            contype=bits,
            conaffinity=bits,
            group=0 if p.collide else 1,
        )
    if backend == "go2":
        from .go2_legged import BALL_ABOVE_TRUNK, TRUNK, add_go2, go2_camera_pos

        add_go2(spec, go2_camera_pos(body), camera_fovy_deg)
        if layout.with_ball:  # the Go2's trunk rests at (0, 0, 0.445) in its MJCF
            add_ball(spec, body, TRUNK, (-0.05, 0.0, 0.445 + BALL_ABOVE_TRUNK + body.ball_radius))
    else:
        add_robot(spec, body, camera_fovy_deg, layout.with_ball)
    model = spec.compile()
    model.vis.map.znear = 0.02 / model.stat.extent
    model.vis.map.zfar = 50.0 / model.stat.extent
    return model


def occupancy_grid(layout: Layout, body: BodyConfig, resolution: float = 0.1, crawl_passable: bool = True) -> OccupancyGrid:
    """Cells covered by props that block a standing body (z range overlapping [clearance, height]).

    Props marked `crawlable` stay free when `crawl_passable` (the body passes under them crouched).
    The floor's edge is not a wall; scenes that need walls add them as props.
    """
    xmin, xmax, ymin, ymax = layout.bounds
    nx = int(math.ceil((xmax - xmin) / resolution))
    ny = int(math.ceil((ymax - ymin) / resolution))
    occ = np.zeros((nx, ny), dtype=bool)
    xs = xmin + (np.arange(nx) + 0.5) * resolution
    ys = ymin + (np.arange(ny) + 0.5) * resolution
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    for p in layout.props:
        if not p.collide or (p.crawlable and crawl_passable):
            continue
        z0, z1 = p.z_range()
        if z1 < body.clearance or z0 > body.height:
            continue
        dx, dy = gx - p.pos[0], gy - p.pos[1]
        c, s = math.cos(p.yaw), math.sin(p.yaw)
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        hx, hy = p.footprint_halfsize()
        if p.shape == "box":
            occ |= (np.abs(lx) <= hx + resolution / 2) & (np.abs(ly) <= hy + resolution / 2)
        else:
            occ |= lx * lx + ly * ly <= (hx + resolution / 2) ** 2
    return OccupancyGrid(occ, (xmin, ymin), resolution)
