"""Per-frame CoT training targets from a LeRobotDataset's language columns, rendered by a recipe.

LeRobot 0.6.1's `lerobot-train` collates batches with `lerobot_collate_fn`, which keeps rendered
`messages` but drops the raw `language_persistent` / `language_events` columns, and its train script
renders no recipe. So the policy looks the rows up itself, by the frame's global `index` (which does
reach the policy), and renders them with LeRobot's own `render_sample` and a recipe YAML shipped in the
package (`lerobot_mobilevla/recipes/`, package data) or given as a path.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

import pyarrow.parquet as pq
from lerobot.configs.recipe import TrainingRecipe
from lerobot.datasets.language import LANGUAGE_EVENTS, LANGUAGE_PERSISTENT
from lerobot.datasets.language_render import render_sample

import lerobot_mobilevla.data.language  # noqa: F401  (registers the cot_* styles)


def recipe_path(name_or_path: str) -> Path:
    """A recipe YAML: a path, or the name of one shipped in `lerobot_mobilevla/recipes/` (without `.yaml`)."""
    candidate = Path(name_or_path)
    if candidate.suffix in (".yaml", ".yml") and candidate.exists():
        return candidate
    shipped = importlib.resources.files("lerobot_mobilevla") / "recipes"
    packaged = shipped / f"{name_or_path}.yaml"
    if packaged.is_file():
        return Path(str(packaged))
    available = sorted(p.name.removesuffix(".yaml") for p in shipped.iterdir() if p.name.endswith(".yaml"))
    raise FileNotFoundError(f"--policy.recipe={name_or_path!r}: no such YAML file and no packaged recipe of that name; packaged: {available}")


def load_recipe(name_or_path: str) -> TrainingRecipe:
    return TrainingRecipe.from_yaml(recipe_path(name_or_path))


class CoTTargets:
    """Looks up and renders the CoT target text of dataset frames.

    Args:
        root: the dataset root (holds `data/chunk-*/file-*.parquet`).
        recipe: the recipe that turns the frame's language rows into chat messages.
    """

    def __init__(self, root: str | Path, recipe: TrainingRecipe):
        self.recipe = recipe
        self._events: dict[int, tuple[int, float, list]] = {}  # index -> (episode, timestamp, event rows)
        self._persistent: dict[int, list] = {}  # episode -> persistent rows
        for path in sorted((Path(root) / "data").rglob("*.parquet")):
            schema = pq.read_schema(path)
            if LANGUAGE_EVENTS not in schema.names:
                continue
            table = pq.read_table(path, columns=["index", "episode_index", "timestamp", LANGUAGE_PERSISTENT, LANGUAGE_EVENTS])
            cols = {name: table.column(name).to_pylist() for name in table.column_names}
            for index, episode, ts, persistent, events in zip(
                cols["index"], cols["episode_index"], cols["timestamp"], cols[LANGUAGE_PERSISTENT], cols[LANGUAGE_EVENTS], strict=True
            ):
                self._events[int(index)] = (int(episode), float(ts), events or [])
                self._persistent.setdefault(int(episode), persistent or [])

    @classmethod
    def from_dataset_meta(cls, meta: object, recipe_name: str) -> CoTTargets | None:
        """From LeRobot's `LeRobotDatasetMetadata`; `None` when the dataset has no language columns."""
        if meta is None or not getattr(meta, "has_language_columns", False):
            return None
        return cls(meta.root, load_recipe(recipe_name))

    def __len__(self) -> int:
        return len(self._events)

    def target_for(self, index: int, task: str | None) -> str | None:
        """The rendered target (assistant) text of frame `index`, or `None` if the recipe yields none."""
        entry = self._events.get(int(index))
        if entry is None:
            return None
        episode, ts, events = entry
        rendered = render_sample(
            recipe=self.recipe,
            persistent=self._persistent.get(episode, []),
            events=events,
            t=ts,
            sample_idx=int(index),
            task=task,
        )
        if rendered is None:
            return None
        content = rendered["messages"][rendered["target_message_indices"][-1]].get("content")
        return content if isinstance(content, str) and content.strip() else None
