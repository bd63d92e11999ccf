"""Chain-of-thought text from the expert's true state, at the three MobileVLA-CoT granularities.

Every text is a full canonical completion (`cot.format_completion`) whose answer is the command the expert
actually sent, so each one passes `cot.verify_completion(text, gt_velocity=..., gt_action=...)`.
- step (`cot_step`, one per frame): why this next command (distance and bearing to the goal, the nearest
  obstacle, the current stage);
- episode (`cot_episode`, timestamp 0): the plan from the instruction and the outcome;
- nav (`cot_nav`, when it becomes true): how the instruction maps onto the path so far, at each milestone
  (a stage finished, a room entered).
Wording varies through a seeded `numpy` generator, so the same seed gives the same text.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

from lerobot_mobilevla.cot import DEFAULT_ACTIONS, format_completion

from .episode import Episode

_STAGE_WORDS = {
    "goto": ("heading for", "walking towards", "making my way to"),
    "face": ("turning to face", "lining up with", "rotating towards"),
    "line": ("going straight through", "keeping a straight line through", "passing through"),
    "reverse": ("backing up towards", "reversing onto", "stepping back over"),
    "unload": ("unloading over", "tipping the ball into", "dropping the ball into"),
    "wait": ("waiting by", "pausing at", "holding still at"),
    "stop": ("stopping at", "ending at", "halting at"),
}
_TASK_PLANS = {
    "go_to": "walk to {target} and stop within a metre of it",
    "go_avoid": "reach {target} while going around the obstacle in the way",
    "go_through": "line up with {target}, pass through it and stop a metre beyond",
    "crawl": "line up with {target}, lower my body to crawl under it and stop beyond it",
    "distinguish": "find {target} among the boxes, walk up to it and face it",
    "unload": "carry the ball to {target}, turn my back to it and unload the ball into it",
    "vln": "follow the route the instruction describes and stop at {target}",
}


def _side(bearing_deg: float) -> str:
    if abs(bearing_deg) < 5:
        return "straight ahead"
    return f"{abs(bearing_deg):.0f} degrees to my {'left' if bearing_deg > 0 else 'right'}"


def _motion(action: np.ndarray) -> str:
    vx, vy, wz = (float(v) for v in action[:3])
    label = DEFAULT_ACTIONS[int(action[3])]
    if label == "stop":
        return "so I stop here"
    if label == "unload":
        return "so I unload the ball now"
    parts = []
    if abs(vx) >= 0.01:
        parts.append(f"{'forward' if vx > 0 else 'backward'} at {abs(vx):.2f} m/s")
    if abs(vy) >= 0.01:
        parts.append(f"sideways {'left' if vy > 0 else 'right'} at {abs(vy):.2f} m/s")
    if abs(wz) >= 0.01:
        parts.append(f"turning {'left' if wz > 0 else 'right'} at {abs(wz):.2f} rad/s")
    verb = "crawl" if label == "crawl" else "move"
    return f"so I {verb} " + (", ".join(parts) if parts else "in place and hold still")


def goal_sentence(phrasing: int, distance_m: float, bearing_deg: float) -> str:
    """The step CoT's sentence of the goal point's geometry in its phrasing 0 or 1 (`_STATED_GOAL` reads each)."""
    if phrasing == 0:
        return f"The goal point is {distance_m:.1f} m away, {_side(bearing_deg)}."
    return f"My goal lies {_side(bearing_deg)}, {distance_m:.1f} m from me."


_SIDE = r"(straight ahead|(\d+(?:\.\d+)?) degrees to my (left|right))"
_STATED_GOAL = (  # goal_sentence's phrasings 0 and 1
    re.compile(r"The goal point is (\d+(?:\.\d+)?) m away, " + _SIDE),
    re.compile(r"My goal lies " + _SIDE + r", (\d+(?:\.\d+)?) m from me"),
)


def stated_goal(text: object) -> tuple[float, float] | None:
    """The goal geometry a step-level reasoning states (the sentence `step_completion` writes) ->
    (distance m, bearing deg, left positive; 0 for "straight ahead"), or None where the text has no such
    sentence. Reads untrusted model output: never raises, and gives only finite values."""
    if not isinstance(text, str):
        return None
    for k, pattern in enumerate(_STATED_GOAL):
        m = pattern.search(text)
        if m is None:
            continue
        groups = m.groups()
        distance, side = (groups[0], groups[1:]) if k == 0 else (groups[3], groups[:3])
        bearing = 0.0 if side[0] == "straight ahead" else float(side[1]) * (1 if side[2] == "left" else -1)
        distance_m = float(distance)
        if math.isfinite(distance_m) and math.isfinite(bearing):
            return distance_m, bearing
    return None


def restated_goal_prefix(text: object, distance_m: float, bearing_deg: float) -> str | None:
    """`text` (a completion) up to the end of its first goal sentence, that sentence restated with `distance_m`
    and `bearing_deg` (left positive) in its own phrasing; None where the text has no goal sentence. Reads
    untrusted model output: never raises."""
    if not isinstance(text, str):
        return None
    found = [(m.start(), k, m) for k, pattern in enumerate(_STATED_GOAL) if (m := pattern.search(text)) is not None]
    if not found:
        return None
    start, phrasing, match = min(found, key=lambda f: f[0])
    return text[:start] + goal_sentence(phrasing, distance_m, bearing_deg)


def step_completion(episode: Episode, facts: dict, action: np.ndarray, rng: np.random.Generator) -> str:
    """The step-level CoT for one frame: the stage sentence, then the goal sentence (the other order, measured
    worse: docs/EXPERIMENTS.md question 8)."""
    target = episode.target_phrase or "the goal"
    stage = str(rng.choice(_STAGE_WORDS.get(facts["phase"], ("working on",))))
    sentences = [
        f"I am {stage} {target}.",
        str(rng.choice([goal_sentence(k, facts["goal_distance"], facts["goal_bearing_deg"]) for k in (0, 1)])),
    ]
    if facts.get("room"):
        sentences.append(f"I am in the {facts['room']}.")
    if facts["nearest_obstacle"] is not None and facts["nearest_obstacle_distance"] < 2.0:
        what = facts["nearest_obstacle"].split("_")[0]
        sentences.append(f"The nearest {what} is {facts['nearest_obstacle_distance']:.1f} m away.")
    if facts["carrying"]:
        sentences.append("The ball is still on my back.")
    if facts["crawling"]:
        sentences.append("The bar is low, so I keep my body lowered.")
    motion = _motion(action)
    sentences.append(motion[0].upper() + motion[1:] + ".")  # "So I move ...", not str.capitalize's "So i move ..."
    vx, vy, wz = (float(v) for v in action[:3])
    return format_completion(" ".join(sentences), vx, vy, wz, DEFAULT_ACTIONS[int(action[3])])


def episode_completion(episode: Episode, first_action: np.ndarray, success: bool, duration_s: float, rng) -> str:
    """The episode-level CoT: plan and outcome; the answer is the first command."""
    target = episode.target_phrase or "the goal"
    plan = _TASK_PLANS.get(episode.task, "complete the instruction").format(target=target)
    opener = str(rng.choice(["The instruction is", "I am told", "My instruction says"]))
    outcome = (
        f"Outcome: done in {duration_s:.1f} s." if success else f"Outcome: not completed after {duration_s:.1f} s."
    )
    think = f'{opener} "{episode.instruction}". Plan: {plan}. {outcome}'
    vx, vy, wz = (float(v) for v in first_action[:3])
    return format_completion(think, vx, vy, wz, DEFAULT_ACTIONS[int(first_action[3])])


def nav_completion(episode: Episode, milestone: str, action: np.ndarray, rng) -> str:
    """The navigation-level CoT at a milestone; the answer is the command sent at that frame."""
    lead = str(rng.choice(["So far", "Up to now", "At this point"]))
    think = f'{lead}: {milestone}. This matches the instruction "{episode.instruction}".'
    vx, vy, wz = (float(v) for v in action[:3])
    return format_completion(think, vx, vy, wz, DEFAULT_ACTIONS[int(action[3])])


_MILESTONES = {
    "goto": "I reached the point where the next part of the task starts",
    "face": "I am now facing the right way",
    "line": "I went through and came out on the far side",
    "reverse": "my back is over the tray",
    "unload": "the ball has left my back",
    "wait": "the ball has landed",
}


@dataclass
class CoTRecorder:
    """Collects the three kinds of rows during one expert episode, for `write_cot_rows`."""

    episode: Episode
    fps: int
    rng: np.random.Generator
    rows: list[dict] = field(default_factory=list)
    _first_action: np.ndarray | None = None
    _last_stage: int = 0
    _last_room: str | None = None

    def add_step(self, frame_index: int, facts: dict, action: np.ndarray) -> None:
        """Record frame `frame_index`'s step row, plus a nav row when a stage ended or a room changed."""
        room = facts.get("room")
        ts = frame_index / self.fps
        if self._first_action is None:
            self._first_action = action.copy()
        self.rows.append({"style": "cot_step", "timestamp": ts, "content": step_completion(self.episode, facts, action, self.rng)})
        if facts["stage_index"] != self._last_stage:
            milestone = _MILESTONES.get(facts.get("previous_phase") or "", "I finished a part of the task")
            self.rows.append({"style": "cot_nav", "timestamp": ts, "content": nav_completion(self.episode, milestone, action, self.rng)})
            self._last_stage = facts["stage_index"]
        if room is not None and room != self._last_room:
            if self._last_room is not None:
                text = f"I left the {self._last_room} and entered the {room}"
                self.rows.append({"style": "cot_nav", "timestamp": ts, "content": nav_completion(self.episode, text, action, self.rng)})
            self._last_room = room

    def finish(self, success: bool, num_frames: int) -> list[dict]:
        """All rows, with the episode-level row first."""
        assert self._first_action is not None, "no step recorded"
        text = episode_completion(self.episode, self._first_action, success, num_frames / self.fps, self.rng)
        return [{"style": "cot_episode", "timestamp": 0.0, "content": text}, *self.rows]
