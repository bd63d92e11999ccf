"""``python -m dataset_converters <format> --src ... --root ... --repo-id ...``: convert a source dataset.

Formats: quard, r2r-ce, rxr-ce, mobilevla-cot, navila. ``annotate`` runs the CoT data engine on a
converted dataset. See ``python -m dataset_converters <format> --help``.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from lerobot_mobilevla.cli import docstring_parser

from .errors import SourceError

# format name -> (help, module, variant passed to from_args or None)
FORMATS: dict[str, tuple[str, str, str | None]] = {
    "quard": ("QUARD (QUART-Online raw layout)", "quard", None),
    "r2r-ce": ("R2R-CE (VLN-CE episodes + ground truth)", "vlnce", "r2r"),
    "rxr-ce": ("RxR-CE (guide / follower files, languages)", "vlnce", "rxr"),
    "mobilevla-cot": ("MobileVLA-CoT Episode / Step / Nav JSONL", "mobilevla_cot", None),
    "navila": ("NaVILA-format video data (annotations.json + frame folders)", "navila", None),
    "annotate": ("CoT data engine: ask a teacher VLM for CoT, verify, store in the language columns",
                 "cot_engine", None),
}


def _module(name: str):
    return importlib.import_module(f"dataset_converters.{FORMATS[name][1]}")


def _common_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--src", required=True, help="source dataset folder (or file, per format)")
    parser.add_argument("--root", required=True, help="output LeRobotDataset folder (an unfinished one is resumed)")
    parser.add_argument("--repo-id", required=True, help="dataset repo id, e.g. user/quard_lerobot")
    parser.add_argument("--max-episodes", type=int, help="stop after this many episodes in the dataset")
    parser.add_argument("--fps", type=int, help="frames per second of the output (format default otherwise)")
    parser.add_argument("--skip-bad", action="store_true", help="skip and report bad items instead of stopping")
    parser.add_argument("--commit-every", type=int, default=50,
                        help="episodes between restart points (the most an interruption loses; default 50)")
    parser.add_argument("--push-to-hub", action="store_true", help="upload the finished dataset to the Hub")
    parser.add_argument("--private", action="store_true", help="with --push-to-hub: create a private repo")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The CLI; only the ``selected`` format's module is imported (its options are added)."""
    parser = docstring_parser(__doc__, prog="python -m dataset_converters")
    sub = parser.add_subparsers(dest="format", required=True, metavar="<format>")
    for name, (help_text, _, _) in FORMATS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name != selected:
            continue
        if name != "annotate":
            _common_arguments(p)
        _module(name).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    argv = sys.argv[1:] if argv is None else argv
    selected = next((a for a in argv if a in FORMATS), None)
    args = build_parser(selected).parse_args(argv)
    module = _module(args.format)
    if args.format == "annotate":
        return module.main(args)
    from .writer import ConversionWriter, push_to_hub

    try:
        variant = FORMATS[args.format][2]
        conversion = module.from_args(args, variant) if variant else module.from_args(args)
        writer = ConversionWriter(
            root=args.root, repo_id=args.repo_id, fps=conversion.fps, features=conversion.features,
            source_info=conversion.source_info, commit_every=args.commit_every, robot_type=conversion.robot_type,
        )
        summary = writer.run(conversion.items, skip_bad=args.skip_bad, max_episodes=args.max_episodes,
                             progress_bar=not args.no_progress, summarize=conversion.summarize)
    except (SourceError, FileExistsError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(summary.render())
    if args.push_to_hub:
        push_to_hub(args.root, args.repo_id, private=args.private or None)
        print(f"pushed to https://huggingface.co/datasets/{args.repo_id}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
