"""The MobileVLA-R1 network, free of LeRobot: encoders, projectors, LLM fusion, generation, tokenizer.

Typical use::

    from lerobot_mobilevla.model import MobileVLAModel, apply_lora, load_tiny_tokenizer, tiny
    model = MobileVLAModel(tiny())
    tokenizer = load_tiny_tokenizer()

Names are imported lazily (PEP 562), so `python -m lerobot_mobilevla.model.tokenizer` runs cleanly and
importing one sub-module does not import transformers' vision classes.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "LoraSettings": ".config",
    "MobileVLAModelConfig": ".config",
    "PointEncoderConfig": ".config",
    "paper": ".config",
    "tiny": ".config",
    "apply_lora": ".lora",
    "TINY_TOKENIZER_DIR": ".tokenizer",
    "load_tiny_tokenizer": ".tokenizer",
    "MobileVLAModel": ".vla",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
