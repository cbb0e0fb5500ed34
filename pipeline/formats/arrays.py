"""Named numpy arrays in a ``.npz`` file, written with reproducible bytes.

``numpy.savez_compressed`` stamps each zip entry with the current time, so the same arrays
written twice differ. Here every entry has a fixed date and the entries are sorted by name:
the same arrays always give the same bytes (posable's determinism contract). Files are read
back with plain ``numpy.load``.
"""

from __future__ import annotations

import io
import os
import zipfile
import zlib
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from pipeline.asset import atomic_path
from pipeline.errors import InputError

_EPOCH = (1980, 1, 1, 0, 0, 0)


def write_npz(path: str | os.PathLike[str], arrays: Mapping[str, np.ndarray]) -> None:
    """Write ``arrays`` (name -> array, no object arrays) compressed to ``path``, atomically."""
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name in sorted(arrays):
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.asarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_EPOCH)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            archive.writestr(info, buffer.getvalue(), compresslevel=6)


def read_npz(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """All arrays of a ``.npz`` file; a missing or corrupt file is an InputError naming it."""
    try:
        # Opened here, not by numpy.load, which leaves its handle open when the zip directory is damaged.
        with open(Path(path), "rb") as handle:
            data = np.load(handle, allow_pickle=False)
            if not isinstance(data, np.lib.npyio.NpzFile):
                raise InputError(path, "not a .npz file (a single .npy array)")
            with data:
                return {name: data[name] for name in data.files}
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error, NotImplementedError, MemoryError) as exc:
        # zipfile and numpy.lib.format report damaged members, headers and data through all of these.
        raise InputError(path, f"not a readable .npz file: {exc or type(exc).__name__}") from None
