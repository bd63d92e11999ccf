"""Merge LeRobotDatasets of the same features into one (DAgger's aggregation: the expert's episodes and the
policy-visited ones in one training set), through LeRobot's own `merge_datasets`.

    python -m lerobot_mobilevla.data.merge --root outputs/expert/data --root outputs/dagger/data \\
        --out-root outputs/aggregated --repo-id local/expert_and_dagger

LeRobot 0.6.1's merge writes each data file from a pandas frame without a schema, which fails on a feature of
two or more dimensions such as our point cloud `observation.points` [N, 3] (huggingface/lerobot#2445:
"Conversion failed for column observation.points"). While it runs, this module has that one writer go through
`datasets` with the dataset's feature types, as LeRobot's recorder does; everything else (episode and task re-indexing,
statistics) is LeRobot's. Each source data file becomes one output file (re-indexed) and each source video file
is copied as it is, not packed into larger files. The sources are left as they are; `meta/mobilevla_merge.json`
in the output records which source each episode range came from.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from lerobot_mobilevla.cli import docstring_parser
from lerobot_mobilevla.data.migrate_action_names import is_legacy, legacy_message

MERGE_META = "meta/mobilevla_merge.json"


@contextmanager
def typed_data_writer(features: dict) -> Iterator[None]:
    """While open, LeRobot's aggregation writes data parquet files through `datasets` with the dataset's own
    feature types, as LeRobot writes them when it records (lerobot#2445: its pandas-only writer fails on a
    column of `datasets`' Array2D pandas type)."""
    import datasets
    from lerobot.datasets import aggregate, io_utils
    from lerobot.datasets.feature_utils import get_hf_features_from_features

    hf_features = get_hf_features_from_features(features)
    original = aggregate.to_parquet_one_row_group_per_episode

    def write(df, path: Path) -> None:
        table = datasets.Dataset.from_dict(df.to_dict(orient="list"), features=hf_features).with_format("arrow")[:]
        io_utils.write_table_one_row_group_per_episode(table, path)

    aggregate.to_parquet_one_row_group_per_episode = write
    try:
        yield
    finally:
        aggregate.to_parquet_one_row_group_per_episode = original


def merge(roots: list[Path], out_root: Path, repo_id: str) -> dict:
    """Merge the datasets at `roots` (in order) into a new one at `out_root` -> {"episodes", "frames",
    "sources": [{"root", "episodes", "first_episode"}]}."""
    out_root = Path(out_root)
    if out_root.exists() and any(out_root.iterdir()):
        raise SystemExit(f"--out-root {out_root}: exists and is not empty; give a new folder (nothing was written)")
    if len(roots) < 2:
        raise SystemExit(f"--root given {len(roots)} time(s): expected at least two datasets to merge")
    for root in roots:
        if not (Path(root) / "meta" / "info.json").is_file():
            raise SystemExit(f"--root {root}: no meta/info.json there; expected a LeRobotDataset root")
    legacy = [root for root in roots if is_legacy(root)]
    if legacy and len(legacy) < len(roots):  # old and new action names together: say how to migrate
        raise SystemExit("; ".join(legacy_message(root) for root in legacy))
    from lerobot.datasets.dataset_tools import merge_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    sources, first = [], 0
    datasets = []
    for root in roots:
        ds = LeRobotDataset(f"local/{Path(root).name}", root=root)
        datasets.append(ds)
        sources.append({"root": str(Path(root).resolve()), "episodes": ds.meta.total_episodes, "first_episode": first})
        first += ds.meta.total_episodes
    for root, ds in zip(roots[1:], datasets[1:], strict=True):
        if ds.meta.features != datasets[0].meta.features:
            raise SystemExit(f"--root {root}: its features differ from {roots[0]}'s; only datasets of the same "
                             f"features merge: {sorted(ds.meta.features)} against {sorted(datasets[0].meta.features)}")
    with typed_data_writer(datasets[0].meta.features):
        # one data file per source file: pandas cannot concatenate `datasets`' Array2D columns either; and one
        # video file per source file, copied: concatenating re-muxes the growing output once per source file
        # (818 episodes, 1,636 video files: 20 min beside an SFT run)
        merged = merge_datasets(datasets, output_repo_id=repo_id, output_dir=out_root, concatenate_data=False,
                                concatenate_videos=False)
    out = {"episodes": merged.meta.total_episodes, "frames": merged.meta.total_frames, "sources": sources}
    (out_root / MERGE_META).write_text(json.dumps(out, indent=1))
    return out


def main(argv: list[str] | None = None) -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--root", type=Path, action="append", required=True,
                        help="a source dataset's folder; give it once per dataset, in the order wanted")
    parser.add_argument("--out-root", type=Path, required=True, help="the merged dataset's folder (new or empty)")
    parser.add_argument("--repo-id", required=True, help="the merged dataset's repo id (local/<name> to keep it local)")
    parser.add_argument("--push-to-hub", action="store_true", help="push the merged dataset to --repo-id")
    args = parser.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "0" if args.push_to_hub else "1")
    logging.basicConfig(level=logging.WARNING)
    out = merge(args.root, args.out_root, args.repo_id)
    if args.push_to_hub:
        from lerobot_mobilevla.hub import push_dataset

        push_dataset(args.out_root, args.repo_id)
    print(f"dataset {args.out_root}: {out['episodes']} episodes, {out['frames']} frames from "
          + ", ".join(f"{s['root']} ({s['episodes']})" for s in out["sources"]))


if __name__ == "__main__":
    main()
