"""Reading source image files into frames, with errors that name the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import PIL.Image

from .errors import SourceError


def read_image(path: str | Path, mode: str, size: tuple[int, int] | None = None, resize: bool = False) -> np.ndarray:
    """Read ``path`` as an array in PIL ``mode`` ("RGB" -> (H, W, 3) uint8; "I;16"/"I"/"L" -> (H, W)).

    ``size`` is the expected ``(width, height)``; a different size is an error unless ``resize`` is
    set, then the image is resized to it (bilinear for RGB, nearest for depth-like modes).
    """
    path = Path(path)
    if not path.is_file():
        raise SourceError(path, "missing frame (file not found)")
    try:
        with PIL.Image.open(path) as img:
            img.load()
            if mode == "RGB" and img.mode != "RGB":
                img = img.convert("RGB")
            if size is not None and img.size != tuple(size):
                if not resize:
                    raise SourceError(
                        path, f"image is {img.size[0]}x{img.size[1]}, expected {size[0]}x{size[1]} (WxH) like the "
                        "episode's other frames (pass --image-size to resize everything)"
                    )
                resample = PIL.Image.BILINEAR if mode == "RGB" else PIL.Image.NEAREST
                img = img.resize(tuple(size), resample)
            return np.asarray(img)
    except SourceError:
        raise
    except (OSError, ValueError, SyntaxError) as exc:
        raise SourceError(path, f"unreadable image ({exc})") from None


def image_size(path: str | Path) -> tuple[int, int]:
    """``(width, height)`` of an image file without decoding it."""
    path = Path(path)
    if not path.is_file():
        raise SourceError(path, "missing frame (file not found)")
    try:
        with PIL.Image.open(path) as img:
            return img.size
    except (OSError, ValueError, SyntaxError) as exc:
        raise SourceError(path, f"unreadable image ({exc})") from None


def parse_size(text: str) -> tuple[int, int]:
    """``"640x480"`` -> ``(640, 480)`` (width, height)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--image-size must look like 640x480 (WxH), got {text!r}") from None
    if w <= 0 or h <= 0:
        raise ValueError(f"--image-size must be positive, got {text!r}")
    return w, h
