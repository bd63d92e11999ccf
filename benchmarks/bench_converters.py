"""Converter figures: throughput vs raw LeRobotDataset writing, and size on disk per 1000 frames.

1. A QUARD tree (real layout: PNGs + pickled npy dicts + info.csv) is generated, then converted with
   ``python -m dataset_converters quard`` machinery (``ConversionWriter``, commits and all).
2. In the same run, the same frames (pre-decoded into memory) are written with bare
   ``LeRobotDataset.create`` + ``add_frame`` + ``save_episode`` (the raw rate).
3. Both with and without the depth camera; size on disk of each dataset per 1000 frames.

Usage: ``OMP_NUM_THREADS=1 python benchmarks/bench_converters.py [--episodes 4 --steps 100 --size 160x120]``
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "converters"))

from converter_helpers import make_quard_tree  # noqa: E402

from dataset_converters import quard  # noqa: E402
from dataset_converters.writer import ConversionWriter  # noqa: E402
from lerobot_mobilevla.cli import docstring_parser


def dir_size(path: Path, only: tuple[str, ...] = ("data", "videos", "meta")) -> int:
    return sum(p.stat().st_size for sub in only for p in (path / sub).rglob("*")
               if p.is_file() and "conversion" not in p.parts)


def raw_write(root: Path, conversion, frames_by_episode) -> float:
    """Seconds for bare LeRobotDataset add_frame + save_episode of already-decoded frames."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    t0 = time.perf_counter()
    ds = LeRobotDataset.create(repo_id="bench/raw", fps=conversion.fps, features=conversion.features, root=root,
                               use_videos=True)
    for task, frames in frames_by_episode:
        for frame in frames:
            ds.add_frame({**frame, "task": task})
        ds.save_episode()
    ds.finalize()
    return time.perf_counter() - t0


def main() -> None:
    ap = docstring_parser(__doc__)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--fps", type=int, default=50)
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    work = Path(tempfile.mkdtemp(prefix="bench_conv_"))
    try:
        src = make_quard_tree(work / "src", [("go_to_red_cube", f"go to the red cube {k}", args.steps)
                                             for k in range(args.episodes)], size=(w, h))
        print(f"source: {args.episodes} episodes x {args.steps} steps, {w}x{h}, fps {args.fps}")
        # Warm-up (codec libraries, first-call costs) so neither timed run pays for it.
        warm = quard.build(src, fps=args.fps)
        raw_write(work / "warmup", warm, [(ep.task, list(ep.frames)) for ep in [next(iter(warm.items)).load()]])
        for use_depth in (True, False):
            conversion = quard.build(src, fps=args.fps, use_depth=use_depth)
            t0 = time.perf_counter()
            writer = ConversionWriter(work / f"conv_{use_depth}", "bench/conv", conversion.fps, conversion.features,
                                      conversion.source_info, commit_every=50)
            summary = writer.run(conversion.items, progress_bar=False)
            t_conv = time.perf_counter() - t0
            n = summary.frames_total
            # The same frames, decoded up front (decoding not timed), written the raw way.
            frames = [(ep.task, list(ep.frames)) for ep in (item.load() for item in quard.build(
                src, fps=args.fps, use_depth=use_depth).items)]
            t_raw = raw_write(work / f"raw_{use_depth}", conversion, frames)
            size = dir_size(work / f"conv_{use_depth}")
            label = "with depth" if use_depth else "rgb only  "
            print(f"{label}: convert {n / t_conv:7.1f} frames/s | raw add_frame+save_episode {n / t_raw:7.1f} "
                  f"frames/s | ratio {t_raw / t_conv:5.1%} | {size / n * 1000 / 2**20:6.2f} MiB per 1000 frames")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
