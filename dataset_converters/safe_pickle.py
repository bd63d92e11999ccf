"""Load pickles from downloaded datasets without running their code.

QUARD stores its per-step ``command`` and ``action`` dicts as pickles (``np.save`` of a dict). A pickle
can call any importable function while loading, so these files are read with an unpickler that admits
only what numpy arrays and plain containers need; anything else is refused with a :class:`SourceError`
naming the file and the global it asked for.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from .errors import SourceError

# (module, name) pairs a pickle of numpy arrays / scalars inside dicts, lists and tuples needs.
_ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    {
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
        ("builtins", "dict"),
        ("builtins", "list"),
        ("builtins", "tuple"),
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("builtins", "bytearray"),
        ("collections", "OrderedDict"),
        ("_codecs", "encode"),  # how protocol-2 pickles carry byte strings
    }
)


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED_GLOBALS:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(
            f"refused global '{module}.{name}' (only numpy arrays and plain containers are allowed)"
        )


def safe_loads(data: bytes, origin: str | Path = "<bytes>") -> Any:
    """Unpickle ``data`` admitting numpy arrays and plain containers only; errors name ``origin``."""
    try:
        return _RestrictedUnpickler(io.BytesIO(data)).load()
    except pickle.UnpicklingError as exc:
        raise SourceError(origin, f"unsafe or invalid pickle: {exc}") from None
    except (EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError) as exc:
        raise SourceError(origin, f"corrupt pickle ({type(exc).__name__}: {exc})") from None


def load_pickled_npy(path: str | Path) -> Any:
    """Read a ``.npy`` file that may hold a pickled object (QUARD's dicts) or a plain array.

    Plain arrays are read by ``np.load(allow_pickle=False)``; object arrays (how ``np.save`` stores a
    dict) are read through the restricted unpickler. Returns the dict / array stored in the file.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SourceError(path, f"cannot read file ({exc.strerror})") from None
    if raw.startswith(b"\x93NUMPY"):
        buf = io.BytesIO(raw)
        try:
            version = np.lib.format.read_magic(buf)
            header = np.lib.format._read_array_header(buf, version)  # (shape, fortran, dtype)
        except ValueError as exc:
            raise SourceError(path, f"corrupt .npy header ({exc})") from None
        shape, _, dtype = header
        if dtype.hasobject:
            obj = safe_loads(raw[buf.tell() :], origin=path)
            if shape == () and isinstance(obj, np.ndarray) and obj.dtype.hasobject:
                obj = obj.item()
            return obj
        try:
            return np.load(io.BytesIO(raw), allow_pickle=False)
        except ValueError as exc:
            raise SourceError(path, f"corrupt .npy data ({exc})") from None
    # A bare pickle written with pickle.dump under an .npy name.
    return safe_loads(raw, origin=path)
