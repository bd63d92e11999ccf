"""The Distinguish letters read the right way round in the robot's camera (not mirrored)."""

import dataclasses
import math

import numpy as np

from lerobot_mobilevla.envs.camera import CameraSpec
from lerobot_mobilevla.envs.quard import LETTERS, make_distinguish
from lerobot_mobilevla.envs.world import MobileVLAWorld, WorldConfig


def _ink_grid(rgb: np.ndarray) -> np.ndarray:
    """The dark pixels inside the bright box face in the middle of the image, resampled to the 7 x 5 bitmap."""
    bright = rgb[..., 0] > 150  # the white / yellow / orange box face
    w = bright.shape[1]
    bright[:, : w // 3] = bright[:, 2 * w // 3 :] = False  # the middle box only
    rows, cols = np.nonzero(bright)
    face = rgb[rows.min() : rows.max() + 1, cols.min() : cols.max() + 1]
    dark = face.max(axis=2) < 60
    rows, cols = np.nonzero(dark)
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    grid = np.zeros((7, 5))
    for r in range(7):
        for c in range(5):
            cell = dark[r0 + (r1 - r0) * r // 7 : r0 + (r1 - r0) * (r + 1) // 7,
                        c0 + (c1 - c0) * c // 5 : c0 + (c1 - c0) * (c + 1) // 5]
            grid[r, c] = cell.mean()
    return grid > 0.5


def test_the_middle_box_letter_reads_as_its_bitmap_in_the_ego_camera():
    world = MobileVLAWorld(WorldConfig(camera=CameraSpec(width=256, height=256, fovy_deg=60.0)))
    checked = 0
    for seed in range(40):
        episode = make_distinguish(seed, np.random.default_rng(seed))
        letter = episode.extras["letters"][1]
        bitmap = np.array([[b == "1" for b in row] for row in LETTERS[letter]])
        if (bitmap == bitmap[:, ::-1]).all():
            continue  # a symmetric letter ("a", "h") reads the same mirrored
        box = episode.layout.prop("target" if episode.extras["target_index"] == 1 else f"box_{letter}")
        x, y = np.array(box.pos[:2]) - 1.6 * np.array([math.cos(box.yaw), math.sin(box.yaw)])  # 1.6 m in front
        rgb = world.load(dataclasses.replace(episode.layout, start=(float(x), float(y), box.yaw)))["rgb"]
        grid = _ink_grid(rgb)
        assert (grid == bitmap).mean() > (grid == bitmap[:, ::-1]).mean(), f"letter {letter!r} renders mirrored"
        assert (grid == bitmap).mean() > 0.85, (letter, grid.astype(int), bitmap.astype(int))
        checked += 1
        if checked == 3:
            break
    world.close()
    assert checked == 3
