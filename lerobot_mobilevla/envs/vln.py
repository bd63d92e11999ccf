"""Procedural apartments for vision-and-language navigation, with R2R-style instructions.

A layout is a grid of rooms (2-3 x 3-4 rooms of 3.5-4.5 m, so 10-18 m across) with walls, doors on a
random spanning tree of the rooms (plus one extra), a type per room and furniture along the walls. The
goal stands in front of a piece of furniture two or more rooms away; the instruction is written from the
A*-planned path: the rooms it leaves and enters, the turns at the doors, furniture passed on the way and the
stop condition ("... and stop next to the fridge").
"""

from __future__ import annotations

import math

import numpy as np

from .body import BodyConfig
from .episode import Episode
from .planning import simplify_path
from .scene import Layout, Prop, occupancy_grid

WALL_T, WALL_H, DOOR_W = 0.1, 1.2, 1.0
ROOM_FURNITURE = {
    "kitchen": [("fridge", (0.35, 0.35, 0.9), (0.92, 0.92, 0.95, 1)), ("counter", (0.6, 0.3, 0.45), (0.6, 0.45, 0.3, 1))],
    "bedroom": [("bed", (1.0, 0.7, 0.25), (0.3, 0.4, 0.75, 1)), ("wardrobe", (0.5, 0.3, 1.0), (0.5, 0.35, 0.2, 1))],
    "living room": [("sofa", (0.9, 0.4, 0.4), (0.75, 0.15, 0.15, 1)), ("tv stand", (0.6, 0.2, 0.3), (0.15, 0.15, 0.15, 1))],
    "bathroom": [("bathtub", (0.8, 0.4, 0.3), (0.95, 0.95, 0.98, 1)), ("sink", (0.3, 0.25, 0.45), (0.8, 0.85, 0.9, 1))],
    "office": [("desk", (0.6, 0.35, 0.38), (0.55, 0.4, 0.25, 1)), ("bookshelf", (0.5, 0.15, 0.9), (0.35, 0.25, 0.15, 1))],
    "dining room": [("dining table", (0.7, 0.45, 0.38), (0.6, 0.4, 0.25, 1)), ("cabinet", (0.4, 0.25, 0.6), (0.4, 0.5, 0.4, 1))],
}
WALL_RGBA = (0.85, 0.82, 0.75, 1)


def _room_walls(nx: int, ny: int, xs: np.ndarray, ys: np.ndarray, doors: dict) -> list[Prop]:
    """Wall segments on the room grid lines, split around door openings (`doors[(a, b)] = offset`)."""
    props: list[Prop] = []

    def segment(name, x0, y0, x1, y1, door_at=None):
        spans = [(0.0, 1.0)]
        length = math.hypot(x1 - x0, y1 - y0)
        if door_at is not None:
            a, b = (door_at - DOOR_W / 2) / length, (door_at + DOOR_W / 2) / length
            spans = [(0.0, a), (b, 1.0)]
        for k, (u0, u1) in enumerate(spans):
            if u1 - u0 <= 1e-6:
                continue
            cx, cy = x0 + (x1 - x0) * (u0 + u1) / 2, y0 + (y1 - y0) * (u0 + u1) / 2
            half = length * (u1 - u0) / 2 + (WALL_T / 2 if door_at is None else 0.0)
            hx, hy = (half, WALL_T / 2) if abs(y1 - y0) < 1e-9 else (WALL_T / 2, half)
            props.append(Prop(f"{name}_{k}", "box", (cx, cy, WALL_H / 2), (hx, hy, WALL_H / 2), WALL_RGBA))

    for i in range(nx + 1):  # walls along y at x = xs[i]
        for j in range(ny):
            door = doors.get(((i - 1, j), (i, j))) if 0 < i < nx else None
            segment(f"wall_x{i}_{j}", xs[i], ys[j], xs[i], ys[j + 1], door)
    for j in range(ny + 1):
        for i in range(nx):
            door = doors.get(((i, j - 1), (i, j))) if 0 < j < ny else None
            segment(f"wall_y{j}_{i}", xs[i], ys[j], xs[i + 1], ys[j], door)
    return props


def _spanning_doors(nx: int, ny: int, rng: np.random.Generator, xs, ys) -> dict:
    """Doors on a random spanning tree of the room grid plus one extra; value = offset along the wall."""
    rooms = [(i, j) for i in range(nx) for j in range(ny)]
    edges = [((i, j), (i + 1, j)) for i in range(nx - 1) for j in range(ny)] + [
        ((i, j), (i, j + 1)) for i in range(nx) for j in range(ny - 1)
    ]
    order = rng.permutation(len(edges))
    parent = {r: r for r in rooms}

    def find(r):
        while parent[r] != r:
            r = parent[r]
        return r

    chosen, spare = [], []
    for k in order:
        a, b = edges[k]
        if find(a) != find(b):
            parent[find(a)] = find(b)
            chosen.append(edges[k])
        else:
            spare.append(edges[k])
    if spare:
        chosen.append(spare[0])
    doors = {}
    for a, b in chosen:
        length = (ys[a[1] + 1] - ys[a[1]]) if a[0] != b[0] else (xs[a[0] + 1] - xs[a[0]])
        doors[(a, b)] = float(rng.uniform(0.9, length - 0.9))
    return doors


def _door_points(doors: dict, xs, ys) -> list[np.ndarray]:
    pts = []
    for (a, b), off in doors.items():
        if a[0] != b[0]:
            pts.append(np.array([xs[b[0]], ys[a[1]] + off]))
        else:
            pts.append(np.array([xs[a[0]] + off, ys[b[1]]]))
    return pts


def _furniture(room: tuple[int, int], kind: str, xs, ys, door_pts, rng) -> list[tuple[Prop, np.ndarray]]:
    """Furniture against the room's walls, away from doors; returns (prop, the free point in front of it)."""
    x0, x1, y0, y1 = xs[room[0]], xs[room[0] + 1], ys[room[1]], ys[room[1] + 1]
    out = []
    sides = list(rng.permutation(4))
    for (noun, half, rgba), side in zip(ROOM_FURNITURE[kind], sides, strict=False):
        hx, hy, hz = half
        yaw = 0.0 if side in (0, 1) else math.pi / 2  # sides 0/1: along the y walls? (see below)
        for _ in range(20):
            if side == 0:  # against the wall at y = y0
                c = np.array([rng.uniform(x0 + hx + 0.3, x1 - hx - 0.3), y0 + WALL_T / 2 + hy + 0.02])
                front = c + [0, hy + 0.8]
            elif side == 1:  # at y = y1
                c = np.array([rng.uniform(x0 + hx + 0.3, x1 - hx - 0.3), y1 - WALL_T / 2 - hy - 0.02])
                front = c - [0, hy + 0.8]
            elif side == 2:  # at x = x0 (rotated: the long side along y)
                c = np.array([x0 + WALL_T / 2 + hy + 0.02, rng.uniform(y0 + hx + 0.3, y1 - hx - 0.3)])
                front = c + [hy + 0.8, 0]
            else:  # at x = x1
                c = np.array([x1 - WALL_T / 2 - hy - 0.02, rng.uniform(y0 + hx + 0.3, y1 - hx - 0.3)])
                front = c - [hy + 0.8, 0]
            if all(np.linalg.norm(c - d) > max(hx, hy) + 1.0 for d in door_pts):
                name = f"{noun.replace(' ', '_')}_{room[0]}{room[1]}"
                out.append((Prop(name, "box", (float(c[0]), float(c[1]), hz), (hx, hy, hz), rgba, yaw=yaw), front))
                break
    return out


def _room_of(xy, xs, ys) -> tuple[int, int]:
    i = int(np.clip(np.searchsorted(xs, xy[0]) - 1, 0, len(xs) - 2))
    j = int(np.clip(np.searchsorted(ys, xy[1]) - 1, 0, len(ys) - 2))
    return i, j


def room_name(episode: Episode, xy) -> str | None:
    """The type of the room holding `xy` in a VLN episode ("kitchen", ...); None for other episodes."""
    if "room_types" not in episode.extras:
        return None
    i, j = _room_of(xy, np.array(episode.extras["xs"]), np.array(episode.extras["ys"]))
    return episode.extras["room_types"][f"{i},{j}"]


def _turn_word(delta: float) -> str:
    if abs(delta) < math.radians(35):
        return "straight"
    if abs(delta) > math.radians(140):
        return "around"
    return "left" if delta > 0 else "right"


def _heading(v: np.ndarray) -> float:
    return math.atan2(v[1], v[0])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def write_instruction(path: np.ndarray, start_yaw: float, room_types: dict, xs, ys, furniture, goal_noun, rng) -> str:
    """R2R-style instruction for a planned path (K, 2): start turn, rooms left/entered, turns, landmarks, stop."""
    rooms = [_room_of(p, xs, ys) for p in path]
    sentences = []
    first = _heading(path[min(6, len(path) - 1)] - path[0])
    turn = _turn_word(_wrap(first - start_yaw))
    start_room = room_types[rooms[0]]
    if turn == "straight":
        sentences.append(str(rng.choice([f"Walk forward in the {start_room}", f"Head straight through the {start_room}"])))
    elif turn == "around":
        sentences.append(f"Turn around in the {start_room}")
    else:
        sentences.append(str(rng.choice([f"Turn {turn} in the {start_room}", f"Face {turn} and start walking in the {start_room}"])))
    used = set()
    for k in range(1, len(path)):
        if rooms[k] == rooms[k - 1]:
            continue
        before = _heading(path[k] - path[max(0, k - 8)])
        after = _heading(path[min(len(path) - 1, k + 8)] - path[k])
        new_room = room_types[rooms[k]]
        word = _turn_word(_wrap(after - before))
        exit_phrase = str(rng.choice(["go through the doorway", "walk through the door", "pass the doorway"]))
        turn_phrase = "" if word in ("straight", "around") else f" and turn {word}"
        passed = [n for n, p in furniture if n not in used and np.min(np.linalg.norm(path[k:k + 25] - p, axis=1)) < 1.6]
        land = ""
        if passed:
            used.add(passed[0])
            land = f", past the {passed[0]}"
        sentences.append(f"{exit_phrase.capitalize()} into the {new_room}{turn_phrase}{land}")
    stop = str(rng.choice([f"stop next to the {goal_noun}", f"wait by the {goal_noun}", f"stop in front of the {goal_noun}"]))
    sentences.append(f"Then {stop}")
    return ". ".join(sentences) + "."


def make_vln_episode(seed: int, body: BodyConfig | None = None) -> Episode:
    """A deterministic apartment episode for `seed` (retries internal variants until the goal is reachable)."""
    body = body or BodyConfig()
    for attempt in range(20):
        rng = np.random.default_rng([seed, 1000 + attempt])
        ep = _try_vln_episode(seed, rng, body)
        if ep is not None:
            return ep
    raise RuntimeError(f"could not build a connected apartment for seed {seed}")


def _try_vln_episode(seed: int, rng: np.random.Generator, body: BodyConfig) -> Episode | None:
    nx, ny = int(rng.integers(3, 5)), int(rng.integers(2, 4))
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(3.5, 4.5, nx))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(3.5, 4.5, ny))])
    doors = _spanning_doors(nx, ny, rng, xs, ys)
    door_pts = _door_points(doors, xs, ys)
    kinds = list(ROOM_FURNITURE)
    room_types = {}
    for r in [(i, j) for i in range(nx) for j in range(ny)]:
        room_types[r] = kinds[int(rng.integers(0, len(kinds)))]
    props = _room_walls(nx, ny, xs, ys, doors)
    furniture = []  # (noun, xy, front point, room)
    for room, kind in room_types.items():
        for prop, front in _furniture(room, kind, xs, ys, door_pts, rng):
            props.append(prop)
            furniture.append((prop.name.rsplit("_", 1)[0].replace("_", " "), np.array(prop.pos[:2]), front, room))
    bounds = (float(xs[0] - 0.5), float(xs[-1] + 0.5), float(ys[0] - 0.5), float(ys[-1] + 0.5))
    start_room = (int(rng.integers(0, nx)), int(rng.integers(0, ny)))
    far = [f for f in furniture if abs(f[3][0] - start_room[0]) + abs(f[3][1] - start_room[1]) >= 2]
    if not far:
        return None
    goal_noun, goal_obj, goal_xy, goal_room = far[int(rng.integers(0, len(far)))]
    # the goal's furniture name must be unique in the apartment for the stop condition to be unambiguous
    if sum(1 for f in furniture if f[0] == goal_noun) > 1:
        goal_noun = f"{goal_noun} in the {room_types[goal_room]}"
    sx = rng.uniform(xs[start_room[0]] + 1.0, xs[start_room[0] + 1] - 1.0)
    sy = rng.uniform(ys[start_room[1]] + 1.0, ys[start_room[1] + 1] - 1.0)
    start = (float(sx), float(sy), float(rng.uniform(-math.pi, math.pi)))
    layout = Layout(bounds, props, start)
    grid = occupancy_grid(layout, body)
    plan = grid.inflated(0.3)
    if plan.occupied[plan.to_cell(start[:2])] or plan.occupied[plan.to_cell(goal_xy)]:
        return None
    path = plan.astar(np.array(start[:2]), goal_xy)
    if path is None:
        return None
    path = np.vstack([np.array(start[:2]), path[1:-1], goal_xy])
    path = simplify_path(path, 0.25)
    nouns = [(f[0], f[1]) for f in furniture if f[0] != goal_noun.split(" in the ")[0]]
    instruction = write_instruction(path, start[2], room_types, xs, ys, nouns, goal_noun, rng)
    landmarks = {f"the {f[0]}": f[1] for f in furniture}
    return Episode(
        "vln", seed, layout, instruction, 60.0, goal_xy, 0.55, target=None, target_phrase=f"the {goal_noun}",
        landmarks=landmarks, reference_path=path,
        extras={"room_types": {f"{k[0]},{k[1]}": v for k, v in room_types.items()}, "xs": xs.tolist(), "ys": ys.tolist()},
    )
