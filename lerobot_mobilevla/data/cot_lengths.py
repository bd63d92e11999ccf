"""Token lengths of a LeRobotDataset's CoT rows per style, to size `--policy.max_target_tokens` and GRPO's
`max_completion_length` from the data (an over-long target is cut inside `<think>`, keeping the answer).

    python -m lerobot_mobilevla.data.cot_lengths --root data/mobilevla_cot_lerobot \\
        --tokenizer a8cheng/navila-llama3-8b-8f --subfolder llm

Prints, per style (cot_step, cot_nav, cot_episode), the number of rows and the min / median / p90 / p99 / max
of their tokens (+1 for the EOS a target ends with), as JSON. Offline with a local tokenizer directory.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
from lerobot.datasets.language import LANGUAGE_EVENTS, LANGUAGE_PERSISTENT

from lerobot_mobilevla.cli import docstring_parser

from .language import COT_STYLES


def cot_texts(root: str | Path) -> dict[str, list[str]]:
    """style -> the contents of every CoT row of the dataset at `root` (a persistent row once per episode)."""
    texts: dict[str, list[str]] = defaultdict(list)
    seen: set[tuple[int, str, float, str]] = set()
    files = sorted((Path(root) / "data").rglob("*.parquet"))
    if not files:
        raise FileNotFoundError(f"{root}: no data/*.parquet (not a LeRobotDataset root)")
    for path in files:
        if LANGUAGE_EVENTS not in pq.read_schema(path).names:
            continue
        table = pq.read_table(path, columns=["episode_index", LANGUAGE_PERSISTENT, LANGUAGE_EVENTS]).to_pydict()
        for episode, persistent, events in zip(table["episode_index"], table[LANGUAGE_PERSISTENT], table[LANGUAGE_EVENTS], strict=True):
            for row in events or []:
                if row.get("style") in COT_STYLES:
                    texts[row["style"]].append(row["content"])
            for row in persistent or []:
                key = (int(episode), row.get("style"), float(row.get("timestamp") or 0.0), row.get("content"))
                if row.get("style") in COT_STYLES and key not in seen:
                    seen.add(key)
                    texts[row["style"]].append(row["content"])
    return dict(texts)


def length_summary(tokenizer: Any, texts: dict[str, list[str]]) -> dict[str, dict[str, float]]:
    """style -> {"rows", "min", "median", "p90", "p99", "max"} of the rows' token counts + 1 (EOS)."""
    summary = {}
    for style, rows in sorted(texts.items()):
        lengths = np.array([len(ids) + 1 for ids in tokenizer(rows, add_special_tokens=False)["input_ids"]])
        summary[style] = {"rows": int(lengths.size), "min": int(lengths.min()), "median": float(np.median(lengths)),
                          "p90": float(np.percentile(lengths, 90)), "p99": float(np.percentile(lengths, 99)),
                          "max": int(lengths.max())}
    return summary


def main(argv: list[str] | None = None) -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--root", type=Path, required=True, help="LeRobotDataset root with CoT language rows")
    parser.add_argument("--tokenizer", default=None, help="tokenizer hub id or directory (default: the tiny preset's)")
    parser.add_argument("--subfolder", default=None, help="tokenizer subfolder (NaVILA: llm)")
    args = parser.parse_args(argv)
    from transformers import AutoTokenizer

    from lerobot_mobilevla.model.tokenizer import load_tiny_tokenizer

    tokenizer = (load_tiny_tokenizer() if args.tokenizer is None else
                 AutoTokenizer.from_pretrained(args.tokenizer, subfolder=args.subfolder or "", trust_remote_code=False))
    texts = cot_texts(args.root)
    if not texts:
        raise SystemExit(f"{args.root}: no CoT rows ({', '.join(COT_STYLES)}) in its language columns")
    print(json.dumps(length_summary(tokenizer, texts), indent=2))


if __name__ == "__main__":
    main()
