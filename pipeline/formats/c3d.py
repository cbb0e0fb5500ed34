"""C3D marker trajectories (the biomechanics binary format) through the ``c3d`` package (py-c3d 0.6).

Why ``c3d`` and not ``ezc3d``: both install as wheels here, but ``ezc3d``'s C++ reader crashes the
process (segmentation fault) or hangs on damaged files, which no ``except`` can turn into an error a
person can act on; ``c3d`` is pure Python on numpy and only raises (docs/design.md, "Motion formats").

:func:`read_c3d` returns the same :class:`~pipeline.formats.trc.MarkerTrajectories` as the TRC
reader: ``POINT:LABELS`` (stripped), positions in metres from ``POINT:UNITS`` (``mm`` when absent),
NaN where a sample is invalid (a negative residual word), ``POINT:RATE`` (the header's rate when
absent), frame numbers from the first frame on. Analog channels are not read. Every problem
(not a C3D file, damaged parameters, a truncated data section, no points) is an
:class:`~pipeline.errors.InputError` naming the file, never another exception type.
"""

from __future__ import annotations

import io
import math
import os
import warnings
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.formats.files import read_input_bytes
from pipeline.formats.trc import UNITS, MarkerTrajectories

_UNIT_NAMES = {"mm": "mm", "millimeters": "mm", "millimetres": "mm", "cm": "cm", "m": "m", "meters": "m",
               "metres": "m"}


def _parse(data: bytes, where: str) -> MarkerTrajectories:
    import c3d

    # The header alone is 512 bytes and the parameter section starts at block 2.
    if len(data) < 1024:
        raise InputError(where, f"not a C3D file: {len(data)} bytes, shorter than a header and a parameter block")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reader = c3d.Reader(io.BytesIO(data))
        used, first, last = int(reader.point_used), int(reader.first_frame), int(reader.last_frame)
        if used <= 0:
            raise InputError(where, "no marker trajectories (POINT:USED is 0)")
        frame_count = last - first + 1
        if frame_count < 0:
            raise InputError(where, f"last frame {last} is before the first frame {first}")
        word = 4 if reader.point_scale < 0 else 2
        per_frame = 4 * used * word + int(reader.analog_used) * int(reader.analog_per_frame) * word
        if per_frame * frame_count > len(data):  # before reading (or allocating) anything of that size
            raise InputError(where, f"truncated file: {frame_count} frames of {used} points need "
                                    f"{per_frame * frame_count} bytes of data, the file has {len(data)}")
        labels = [str(label).strip() for label in reader.point_labels][:used]
        if len(labels) < used:
            labels += [f"M{m + 1:03d}" for m in range(len(labels), used)]
        param = reader.get("POINT:UNITS")
        raw_units = param.string_value.strip().lower() if param is not None else "mm"
        rate = float(reader.point_rate)
        positions = np.full((frame_count, used, 3), np.nan)
        frames = np.arange(first, first + frame_count, dtype=np.int64)
        count = 0
        for f, (_, points, _) in enumerate(reader.read_frames(copy=False)):
            valid = points[:, 3] >= 0
            positions[f, valid] = points[valid, :3]
            count = f + 1
        for warning in caught:
            if "end of file" in str(warning.message).lower():
                count = min(count, frame_count - 1)
    if count < frame_count:
        raise InputError(where, f"truncated file: {frame_count} frames declared, {count} read")
    units = _UNIT_NAMES.get(raw_units)
    if units is None:
        raise InputError(where, f"POINT:UNITS must be mm, cm or m, got {raw_units[:20]!r}")
    if not (math.isfinite(rate) and rate > 0):
        raise InputError(where, f"POINT:RATE must be a positive number, got {rate}")
    if len(set(labels)) != len(labels):
        twice = next(lab for lab in labels if labels.count(lab) > 1)
        raise InputError(where, f"marker '{twice[:40]}' is labelled twice in POINT:LABELS")
    positions[~np.all(np.isfinite(positions), axis=-1)] = np.nan
    return MarkerTrajectories(tuple(labels), positions * UNITS[units], rate, frames, (frames - first) / rate,
                              units, where)


def read_c3d(path: str | os.PathLike[str]) -> MarkerTrajectories:
    """Read the marker trajectories of a C3D file (any processor format the ``c3d`` package reads)."""
    path = Path(path)
    data = read_input_bytes(path)
    try:
        return _parse(data, str(path))
    except InputError:
        raise
    except Exception as exc:  # the c3d package raises whatever it meets (struct, Assertion, Index, Value errors)
        raise InputError(path, f"not a readable C3D file: {type(exc).__name__}: {exc}"[:300]) from None


def write_c3d(path: str | os.PathLike[str], traj: MarkerTrajectories, units: str = "mm") -> None:
    """Write ``traj`` as a float C3D file (Intel, no analog channels) in ``units``, atomically.

    Coordinates are stored as float32 (C3D has no double precision): about 1e-7 relative.
    """
    import c3d

    from pipeline.asset import write_bytes_atomically

    if units not in UNITS:
        raise ValueError(f"units must be one of {', '.join(UNITS)}, got {units!r}")
    f_count, m_count = traj.positions.shape[:2]
    if f_count == 0 or m_count == 0:
        raise ValueError("a C3D file needs at least one frame and one marker")
    writer = c3d.Writer(point_rate=float(traj.frame_rate), point_scale=-1.0, point_units=f"{units:<4}")
    seen = traj.seen()
    scaled = np.where(seen[..., None], traj.positions / UNITS[units], 0.0)
    for f in range(f_count):
        points = np.zeros((m_count, 5), dtype=np.float32)
        points[:, :3] = scaled[f]
        points[~seen[f], 3] = -1.0
        writer.add_frames([(points, np.zeros((0, 0), dtype=np.float32))])
    writer.set_point_labels(list(traj.labels))
    writer.set_start_frame(int(traj.frames[0]))
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # c3d warns about the analog parameters a marker-only file lacks
        writer.write(buffer)
    write_bytes_atomically(path, buffer.getvalue())
