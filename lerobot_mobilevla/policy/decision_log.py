"""`DecisionLog`: what the policy reasoned at each decision, visible while it drives a robot.

Every decision of `MobileVLAR1Policy` is published three ways:
- one INFO line (DEBUG for a batch of several, as in `lerobot-eval`) of the logger
  `lerobot_mobilevla.policy.decisions`: episode, frame, parsed command, reasoning;
- a rerun `TextLog` at `REASONING_ENTITY` when a rerun recording is active in the process (what
  `lerobot-rollout --display_data=true` starts), beside LeRobot's own camera and action views;
- one JSON line appended to `path` (`--policy.reasoning_log`) when set:
  `{"episode", "frame", "decision", "task", "text", "action", "command", "parsed_ok", "time"}`, where `episode` counts
  the episodes of this process that made a decision (from 0; `policy.reset()` starts the next) and `frame` is
  the control step in it (null where the policy is asked for chunks without control steps, as by LeRobot's
  async server; `decision` counts them) and `time` is when the decision was made (Unix seconds, to the ms: the
  gaps between lines are the decision rate), so that the lines of episode k sit beside the k-th episode a
  `lerobot-rollout --strategy.type=episodic` session records (point the path into the dataset's `meta/`).
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from collections.abc import Sequence

from lerobot_mobilevla import cot

REASONING_ENTITY = "policy/reasoning"
logger = logging.getLogger("lerobot_mobilevla.policy.decisions")


def _active_rerun():
    """The `rerun` module when a recording is active in this process (it was imported and initialised), else None."""
    rr = sys.modules.get("rerun")
    if rr is None or getattr(rr, "get_data_recording", lambda: None)() is None:
        return None
    return rr


class DecisionLog:
    """See the module docstring. `tick()` once a control step, `reset()` at an episode's start."""

    def __init__(self, path: str | None = None):
        self.path = path
        self.episode = 0
        self.frame = -1  # the current control step of the episode (-1 before the first)
        self.decisions = 0  # decisions published in the current episode

    def reset(self) -> None:
        """Start the next episode (an episode without decisions is not counted)."""
        if self.decisions:
            self.episode += 1
        self.frame, self.decisions = -1, 0

    def tick(self) -> None:
        """One control step passed (`select_action` calls it)."""
        self.frame += 1

    def publish(self, texts: Sequence[str], parsed: Sequence[cot.ParsedCommand], tasks: Sequence[str]) -> None:
        """Publish the decisions of one batch (text, parse and instruction of each sample)."""
        frame = self.frame if self.frame >= 0 else None  # None: decisions without control steps (async server)
        now = round(time.time(), 3)
        records = []
        for i, (text, command, task) in enumerate(zip(texts, parsed, tasks, strict=True)):
            vector = [round(float(v), 4) for v in command.as_vector()]
            sample = f" sample {i}" if len(texts) > 1 else ""
            # INFO for one robot; DEBUG for batched evaluation (lerobot-eval's vector envs, GRPO rollouts)
            logger.log(logging.INFO if len(texts) == 1 else logging.DEBUG, "mobilevla_r1 decision: episode %d frame %s%s -> %s %s: %s", self.episode, "-" if frame is None else frame, sample,
                        command.action, vector[:3], " ".join(text.split()))
            records.append({"episode": self.episode, "frame": frame, "decision": self.decisions, "sample": i,
                            "task": task, "text": text, "action": command.action, "command": vector,
                            "parsed_ok": bool(command.ok), "time": now})
        self.decisions += 1
        rr = _active_rerun()
        if rr is not None:
            for record in records:
                rr.log(REASONING_ENTITY, rr.TextLog(f"[ep {record['episode']} frame {record['frame']}] "
                                                    f"{record['action']} {record['command'][:3]}: {record['text']}"))
        if self.path:
            self._append(records)

    def _append(self, records: list[dict]) -> None:
        os.makedirs(os.path.dirname(os.path.abspath(self.path)), exist_ok=True)
        with open(self.path, "a", encoding="utf-8") as f:
            for record in records:
                f.write(json.dumps(record) + "\n")
