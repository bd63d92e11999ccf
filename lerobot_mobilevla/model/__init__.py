"""The MobileVLA-R1 network, free of LeRobot: encoders, projectors, LLM fusion, generation, tokenizer.

Typical use::

    from lerobot_mobilevla.model import MobileVLAModel, apply_lora, load_tiny_tokenizer, tiny
    model = apply_lora(MobileVLAModel(tiny()))
    tokenizer = load_tiny_tokenizer()
"""

from .config import LoraSettings, MobileVLAModelConfig, PointEncoderConfig, paper, tiny
from .lora import apply_lora
from .tokenizer import TINY_TOKENIZER_DIR, load_tiny_tokenizer
from .vla import MobileVLAModel

__all__ = [
    "TINY_TOKENIZER_DIR",
    "LoraSettings",
    "MobileVLAModel",
    "MobileVLAModelConfig",
    "PointEncoderConfig",
    "apply_lora",
    "load_tiny_tokenizer",
    "paper",
    "tiny",
]
