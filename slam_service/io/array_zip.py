"""What the project's array files share (the vocabulary file, ``frontend/vocabulary_file.py``; the map
file, ``io/map_file.py``): a zip of ``.npy`` members and a JSON header, written with fixed timestamps so
that the same content gives the same bytes, read without pickle, every way a damaged zip fails named."""

from __future__ import annotations

import io
import struct
import zipfile
import zlib
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

EPOCH: Final = (1980, 1, 1, 0, 0, 0)  # zip's earliest date: no time of writing in the file

# what zipfile, zlib and numpy raise on a truncated, damaged or foreign archive
DAMAGED: Final = (
    zipfile.BadZipFile,
    zlib.error,
    EOFError,
    NotImplementedError,
    struct.error,
    OverflowError,
    UnicodeDecodeError,
    RuntimeError,
    OSError,
    ValueError,
)


def npy_bytes(a: NDArray[Any]) -> bytes:
    """One array as ``.npy`` bytes (C order, never pickled)."""
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def zip_bytes(payload: dict[str, bytes], names: tuple[str, ...], compresslevel: int) -> bytes:
    """The members ``names`` of ``payload`` deflated into a zip, in that order, dated ``EPOCH``."""
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as zf:
        for name in names:
            info = zipfile.ZipInfo(name, date_time=EPOCH)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, payload[name], compresslevel=compresslevel)
    return out.getvalue()


def read_npy(zf: zipfile.ZipFile, name: str, where: str, error: type[Exception]) -> NDArray[Any]:
    """Member ``name`` as an array; ``error`` naming ``where`` and the member when it is missing or not
    an ``.npy`` array (a pickled one included)."""
    try:
        data = zf.read(name)
    except KeyError:
        raise error(f"{where}: member {name} is missing") from None
    try:
        return np.lib.format.read_array(io.BytesIO(data), allow_pickle=False)
    except (ValueError, EOFError, OSError) as e:
        raise error(f"{where}: member {name} is not a valid .npy array ({e})") from None
