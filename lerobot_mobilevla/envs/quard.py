"""The six QUARD tasks, procedurally randomised, with QUARD's instruction templates and adapted success.

Templates (REFERENCE section 3): "go to the red cube", "go to the sofa and avoid the obstacle", "go through
the green rectangle tunnel", "crawl under the bar", "distinguish letter a", "unload the ball into the green
traybox", optionally followed by a speed word (slowly / normally / quickly). Success, with d = body_xy -
target_xy at the end of the episode (the policy says `stop`, or the time limit):
go_to ||d|| < 1.0; go_avoid ||d|| < 1.0 and the obstacle never touched; distinguish: the target box is the
nearest box, within 2.0 m, and straight ahead (|d_y| < 0.2 m in the robot frame or within 5 degrees);
go_through / crawl: crossed the tunnel / bar opening and within 1.0 m of the point beyond it;
unload: the ball has landed within 0.10 m of the tray. Time limits 20 s (15 s for go_through and unload).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from .episode import SPEED_WORDS, Episode
from .scene import Layout, Prop

QUARD_TASKS = ("distinguish", "go_to", "go_avoid", "go_through", "crawl", "unload")
TIME_LIMIT_S = {"distinguish": 20.0, "go_to": 20.0, "go_avoid": 20.0, "go_through": 15.0, "crawl": 20.0, "unload": 15.0}
ARENA = (-8.0, 8.0, -8.0, 8.0)

COLOURS = {
    "red": (0.85, 0.12, 0.1, 1),
    "green": (0.1, 0.7, 0.2, 1),
    "blue": (0.12, 0.25, 0.85, 1),
    "yellow": (0.92, 0.85, 0.1, 1),
    "purple": (0.55, 0.2, 0.7, 1),
    "orange": (0.95, 0.5, 0.05, 1),
    "white": (0.95, 0.95, 0.95, 1),
}
# shape word -> (prop shape, half-size)
OBJECTS = {"cube": ("box", (0.25, 0.25, 0.25)), "ball": ("sphere", (0.25,)), "cylinder": ("cylinder", (0.2, 0.3))}

# 5x7 bitmap letters (rows top to bottom) for the distinguish boxes
LETTERS = {
    "a": ("01110", "10001", "10001", "11111", "10001", "10001", "10001"),
    "b": ("11110", "10001", "10001", "11110", "10001", "10001", "11110"),
    "c": ("01111", "10000", "10000", "10000", "10000", "10000", "01111"),
    "d": ("11110", "10001", "10001", "10001", "10001", "10001", "11110"),
    "e": ("11111", "10000", "10000", "11110", "10000", "10000", "11111"),
    "f": ("11111", "10000", "10000", "11110", "10000", "10000", "10000"),
    "h": ("10001", "10001", "10001", "11111", "10001", "10001", "10001"),
    "k": ("10001", "10010", "10100", "11000", "10100", "10010", "10001"),
}


def _unit(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


def _speed(rng: np.random.Generator) -> tuple[str, float]:
    """A speed word (or none, 1 in 4) and the expert's speed for it."""
    word = rng.choice(["", "slowly", "normally", "quickly"])
    return (f" {word}" if word else ""), SPEED_WORDS.get(str(word), SPEED_WORDS["normally"])


def _object_prop(name: str, colour: str, shape_word: str, xy: np.ndarray) -> Prop:
    shape, size = OBJECTS[shape_word]
    hz = size[0] if shape == "sphere" else size[-1]
    return Prop(name, shape, (float(xy[0]), float(xy[1]), hz), size, COLOURS[colour])


def _start(rng: np.random.Generator) -> tuple[float, float, float]:
    return (0.0, 0.0, float(rng.uniform(-0.4, 0.4)))


def _clear_of(xy: np.ndarray, others: list[np.ndarray], min_dist: float) -> bool:
    return all(np.linalg.norm(xy - o) >= min_dist for o in others)


def _distractors(rng: np.random.Generator, taken: list[tuple[str, str]], keep_clear: list[np.ndarray], n: int) -> list[Prop]:
    props = []
    for k in range(n):
        for _ in range(50):
            colour, shape = str(rng.choice(list(COLOURS))), str(rng.choice(list(OBJECTS)))
            xy = _unit(rng.uniform(-1.4, 1.4)) * rng.uniform(2.0, 6.5)
            if (colour, shape) not in taken and _clear_of(xy, keep_clear, 1.6):
                taken.append((colour, shape))
                keep_clear.append(xy)
                props.append(_object_prop(f"distractor_{k}", colour, shape, xy))
                break
    return props


def make_go_to(seed: int, rng: np.random.Generator) -> Episode:
    colour, shape = str(rng.choice(list(COLOURS))), str(rng.choice(list(OBJECTS)))
    target_xy = _unit(rng.uniform(-0.9, 0.9)) * rng.uniform(2.5, 5.5)
    word, speed = _speed(rng)
    props = [_object_prop("target", colour, shape, target_xy)]
    props += _distractors(rng, [(colour, shape)], [target_xy, np.zeros(2)], int(rng.integers(1, 4)))
    phrase = f"the {colour} {shape}"
    return Episode(
        "go_to", seed, Layout(ARENA, props, _start(rng)), f"go to {phrase}{word}", TIME_LIMIT_S["go_to"],
        target_xy, speed, "target", phrase, landmarks={phrase: target_xy},
    )


def make_go_avoid(seed: int, rng: np.random.Generator) -> Episode:
    colour, shape = str(rng.choice(list(COLOURS))), str(rng.choice(list(OBJECTS)))
    bearing = rng.uniform(-0.35, 0.35)
    dist = rng.uniform(4.0, 6.0)
    target_xy = _unit(bearing) * dist
    obstacle_xy = _unit(bearing) * dist * rng.uniform(0.45, 0.6)
    word, speed = _speed(rng)
    obstacle = Prop(
        "obstacle", "box", (float(obstacle_xy[0]), float(obstacle_xy[1]), 0.4),
        (0.3, float(rng.uniform(0.5, 0.8)), 0.4), (0.45, 0.3, 0.2, 1), yaw=float(bearing),
    )
    props = [_object_prop("target", colour, shape, target_xy), obstacle]
    props += _distractors(rng, [(colour, shape)], [target_xy, obstacle_xy, np.zeros(2)], int(rng.integers(0, 3)))
    phrase = f"the {colour} {shape}"
    return Episode(
        "go_avoid", seed, Layout(ARENA, props, _start(rng)), f"go to {phrase} and avoid the obstacle{word}",
        TIME_LIMIT_S["go_avoid"], target_xy, speed, "target", phrase,
        landmarks={phrase: target_xy, "the obstacle": obstacle_xy},
    )


def _gate_frame(rng: np.random.Generator, dist_range: tuple[float, float]) -> tuple[np.ndarray, float]:
    bearing = rng.uniform(-0.25, 0.25)
    centre = _unit(bearing) * rng.uniform(*dist_range)
    return centre, float(bearing + rng.uniform(-0.25, 0.25))


def _wall(name: str, centre: np.ndarray, yaw: float, along: float, across: float, half: tuple, z: float, rgba) -> Prop:
    """A box at `centre + along * forward + across * left` of a frame with heading `yaw`."""
    fwd, left = _unit(yaw), _unit(yaw + math.pi / 2)
    xy = centre + along * fwd + across * left
    return Prop(name, "box", (float(xy[0]), float(xy[1]), z), half, rgba, yaw=yaw)


def make_go_through(seed: int, rng: np.random.Generator) -> Episode:
    colour = str(rng.choice(list(COLOURS)))
    centre, yaw = _gate_frame(rng, (1.8, 2.8))
    rgba = COLOURS[colour]
    half_len, inner = 0.5, 0.45
    props = [
        _wall("tunnel_left", centre, yaw, 0.0, inner + 0.05, (half_len, 0.05, 0.35), 0.35, rgba),
        _wall("tunnel_right", centre, yaw, 0.0, -inner - 0.05, (half_len, 0.05, 0.35), 0.35, rgba),
        _wall("tunnel_roof", centre, yaw, 0.0, 0.0, (half_len, inner + 0.1, 0.05), 0.75, rgba),
    ]
    fwd, left = _unit(yaw), _unit(yaw + math.pi / 2)
    word, speed = _speed(rng)
    phrase = f"the {colour} rectangle tunnel"
    return Episode(
        "go_through", seed, Layout(ARENA, props, _start(rng)), f"go through {phrase}{word}", TIME_LIMIT_S["go_through"],
        centre + (half_len + 1.0) * fwd, speed, "tunnel_roof", phrase,
        gate=(centre + inner * left, centre - inner * left), approach=centre - (half_len + 0.8) * fwd,
        landmarks={phrase: centre},
    )


def make_crawl(seed: int, rng: np.random.Generator) -> Episode:
    centre, yaw = _gate_frame(rng, (2.0, 3.0))
    grey, bar_rgba = (0.5, 0.5, 0.55, 1), COLOURS[str(rng.choice(["red", "yellow", "blue", "orange"]))]
    gap = 0.65
    props = [
        _wall("bar", centre, yaw, 0.0, 0.0, (0.04, gap, 0.04), 0.36, bar_rgba),
        _wall("post_left", centre, yaw, 0.0, gap + 0.05, (0.05, 0.05, 0.3), 0.3, grey),
        _wall("post_right", centre, yaw, 0.0, -gap - 0.05, (0.05, 0.05, 0.3), 0.3, grey),
        _wall("fence_left", centre, yaw, 0.0, gap + 0.85, (0.04, 0.75, 0.3), 0.3, grey),
        _wall("fence_right", centre, yaw, 0.0, -gap - 0.85, (0.04, 0.75, 0.3), 0.3, grey),
    ]
    props[0].crawlable = True
    fwd, left = _unit(yaw), _unit(yaw + math.pi / 2)
    word, speed = _speed(rng)
    return Episode(
        "crawl", seed, Layout(ARENA, props, _start(rng)), f"crawl under the bar{word}", TIME_LIMIT_S["crawl"],
        centre + 1.5 * fwd, speed, "bar", "the bar",
        gate=(centre + gap * left, centre - gap * left), approach=centre - 0.9 * fwd, landmarks={"the bar": centre},
    )


def _letter_props(name: str, letter: str, box_centre: np.ndarray, face_yaw: float, half: float) -> list[Prop]:
    """Pixel-art letter on the box face whose outward normal has heading `face_yaw` (visual only); its columns run
    to the right of a viewer facing the face (heading face_yaw + pi), so it reads the right way round."""
    pix = 0.05
    normal, right = _unit(face_yaw), _unit(face_yaw + math.pi / 2)
    props = []
    for r, row in enumerate(LETTERS[letter]):
        for c, bit in enumerate(row):
            if bit == "1":
                xy = box_centre + (half + 0.005) * normal + (c - 2) * pix * right
                z = half + (3 - r) * pix
                props.append(Prop(f"{name}_px{r}{c}", "box", (float(xy[0]), float(xy[1]), z), (0.006, pix / 2, pix / 2),
                                  (0.05, 0.05, 0.05, 1), yaw=face_yaw, collide=False))
    return props


def make_distinguish(seed: int, rng: np.random.Generator) -> Episode:
    letters = [str(x) for x in rng.choice(sorted(LETTERS), size=3, replace=False)]
    k = int(rng.integers(0, 3))
    row_dist, row_yaw = rng.uniform(2.5, 3.5), rng.uniform(-0.2, 0.2)
    centre = _unit(row_yaw) * row_dist
    left = _unit(row_yaw + math.pi / 2)
    box_rgba = COLOURS[str(rng.choice(["white", "yellow", "orange"]))]
    props, landmarks = [], {}
    for i, letter in enumerate(letters):
        xy = centre + (i - 1) * 1.3 * left
        name = "target" if i == k else f"box_{letter}"
        props.append(Prop(name, "box", (float(xy[0]), float(xy[1]), 0.25), (0.25, 0.25, 0.25), box_rgba, yaw=float(row_yaw)))
        props += _letter_props(name, letter, xy, float(row_yaw + math.pi), 0.25)
        landmarks[f"the box with letter {letter}"] = xy
    word, speed = _speed(rng)
    target_xy = landmarks[f"the box with letter {letters[k]}"]
    return Episode(
        "distinguish", seed, Layout(ARENA, props, _start(rng)), f"distinguish letter {letters[k]}{word}",
        TIME_LIMIT_S["distinguish"], target_xy - 1.0 * _unit(row_yaw), speed, "target",
        f"the box with letter {letters[k]}", landmarks=landmarks, extras={"letters": letters, "target_index": k},
    )


def make_unload(seed: int, rng: np.random.Generator) -> Episode:
    colour = str(rng.choice(list(COLOURS)))
    tray_xy = _unit(rng.uniform(-0.7, 0.7)) * rng.uniform(2.0, 3.5)
    away = -tray_xy / np.linalg.norm(tray_xy)  # from the tray back towards the start
    yaw = math.atan2(away[1], away[0])  # the tray faces the approach, so the body backs up square to it
    rgba = COLOURS[colour]
    half, rim = 0.25, 0.02
    props = [_wall("tray", tray_xy, yaw, 0.0, 0.0, (half, half, 0.01), 0.01, rgba)]
    for name, (along, across, hx, hy) in {
        "tray_rim_f": (half, 0, rim, half), "tray_rim_b": (-half, 0, rim, half),
        "tray_rim_l": (0, half, half, rim), "tray_rim_r": (0, -half, half, rim),
    }.items():
        props.append(_wall(name, tray_xy, yaw, along, across, (hx, hy, 0.05), 0.05, rgba))
    word, speed = _speed(rng)
    phrase = f"the {colour} traybox"
    return Episode(
        "unload", seed, Layout(ARENA, props, _start(rng), with_ball=True), f"unload the ball into {phrase}{word}",
        TIME_LIMIT_S["unload"], tray_xy + 0.65 * away, speed, "tray", phrase,
        approach=tray_xy + 1.3 * away, landmarks={phrase: tray_xy}, extras={"tray_half": half, "tray_yaw": yaw},
    )


GENERATORS: dict[str, Callable[[int, np.random.Generator], Episode]] = {
    "distinguish": make_distinguish, "go_to": make_go_to, "go_avoid": make_go_avoid,
    "go_through": make_go_through, "crawl": make_crawl, "unload": make_unload,
}


def check_task(task: str) -> str:
    """The task name, or a ValueError listing the valid ones."""
    if task not in GENERATORS:
        raise ValueError(f"unknown QUARD task {task!r}; valid tasks: {', '.join(QUARD_TASKS)}")
    return task


def make_quard_episode(task: str, seed: int) -> Episode:
    """A deterministic episode of `task` for `seed`."""
    return GENERATORS[check_task(task)](seed, np.random.default_rng([seed, QUARD_TASKS.index(task)]))


def quard_success(episode: Episode, pose: np.ndarray, crossed_gate: bool, touched: set[str], ball_xyz) -> bool:
    """The adapted QUARD success at the end of an episode (see the module docstring)."""
    xy, yaw = np.asarray(pose[:2]), float(pose[2])
    task = episode.task
    if task in ("go_to", "go_avoid"):
        ok = np.linalg.norm(xy - episode.landmarks[episode.target_phrase]) < 1.0
        return bool(ok and (task == "go_to" or "obstacle" not in touched))
    if task in ("go_through", "crawl"):
        return bool(crossed_gate and np.linalg.norm(xy - episode.goal_xy) < 1.0)
    if task == "distinguish":
        target = episode.landmarks[episode.target_phrase]
        nearest = min(episode.landmarks.values(), key=lambda p: np.linalg.norm(p - xy))
        d = target - xy
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = c * d[0] + s * d[1], -s * d[0] + c * d[1]
        ahead = dx > 0 and (abs(dy) < 0.2 or abs(math.atan2(dy, dx)) < math.radians(5))
        return bool(nearest is target and np.linalg.norm(d) < 2.0 and ahead)
    if task == "unload":
        if ball_xyz is None or ball_xyz[2] > 0.2:
            return False
        tray = episode.landmarks[episode.target_phrase]
        half = episode.extras["tray_half"]
        d = np.asarray(ball_xyz[:2]) - tray
        c, s = math.cos(episode.extras["tray_yaw"]), math.sin(episode.extras["tray_yaw"])
        local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        outside = np.maximum(np.abs(local) - half, 0.0)
        return bool(np.linalg.norm(outside) <= 0.10)
    raise ValueError(f"unknown QUARD task {task!r}; valid tasks: {', '.join(QUARD_TASKS)}")
