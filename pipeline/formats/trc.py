"""TRC marker trajectories (Motion Analysis' text format, as OpenSim and most mocap software write it).

A file is tab-separated::

    PathFileType  4  (X/Y/Z)  take.trc
    DataRate  CameraRate  NumFrames  NumMarkers  Units  OrigDataRate  OrigDataStartFrame  OrigNumFrames
    30  30  120  2  mm  30  1  120
    Frame#  Time  LSHO        LELB
                  X1  Y1  Z1  X2  Y2  Z2
    <blank line>
    1  0  120.5  1400.2  30.1  410.0  1390.7  28.2
    2  0.0333333  120.6  1400.1  30.0      (a missing marker: empty fields, or NaN)

Reading: the header keys ``DataRate``, ``NumFrames``, ``NumMarkers`` and ``Units`` (``mm``, ``cm``
or ``m``) are required, the others informative; the marker names are the non-empty fields of
the ``Frame#`` line after ``Time``, one per three columns, and must be ``NumMarkers`` distinct
names; the coordinate line must name ``3 NumMarkers`` columns; every data row must have
``2 + 3 NumMarkers`` fields (trailing empty fields beyond them are ignored), an integer frame
number, a time, and per marker three numbers or three missing values (empty or ``NaN``; a
marker with only some coordinates is missing as a whole); there must be ``NumFrames`` rows.
Every problem is an :class:`~pipeline.errors.InputError` whose ``where`` is ``"<file>:<line>"``,
never another exception type.

:class:`MarkerTrajectories` is also what :mod:`pipeline.formats.c3d` returns.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import InputError
from pipeline.formats.files import read_input_text

Array = NDArray[np.float64]
UNITS = {"mm": 0.001, "cm": 0.01, "m": 1.0}
"""Metres per unit of each length unit a marker file may use."""
REQUIRED_KEYS = ("DataRate", "NumFrames", "NumMarkers", "Units")
HEADER_KEYS = ("DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units", "OrigDataRate", "OrigDataStartFrame",
               "OrigNumFrames")


@dataclass(frozen=True, eq=False)
class MarkerTrajectories:
    """Marker positions over time: ``labels (M)``, ``positions (F, M, 3)`` float64 metres (NaN where
    a marker was not seen), ``frame_rate`` Hz, ``frames (F,)`` int64 frame numbers, ``times (F,)``
    seconds, ``units`` the length unit of the file it came from, ``source`` the file."""

    labels: tuple[str, ...]
    positions: Array
    frame_rate: float
    frames: NDArray[np.int64]
    times: Array
    units: str = "m"
    source: str = ""

    @property
    def frame_count(self) -> int:
        return int(self.positions.shape[0])

    def seen(self) -> NDArray[np.bool_]:
        """``(F, M)``: where each marker was seen."""
        return np.all(np.isfinite(self.positions), axis=-1)


def trajectories(labels: tuple[str, ...] | list[str], positions: Array, frame_rate: float,
                 first_frame: int = 1, units: str = "m", source: str = "") -> MarkerTrajectories:
    """Trajectories with frame numbers ``first_frame, first_frame + 1, ...`` and times ``(frame - first) / rate``."""
    positions = np.asarray(positions, dtype=np.float64)
    frames = np.arange(first_frame, first_frame + positions.shape[0], dtype=np.int64)
    return MarkerTrajectories(tuple(labels), positions, float(frame_rate), frames,
                              (frames - first_frame) / float(frame_rate), units, source)


def _split(line: str) -> list[str]:
    return [f.strip() for f in line.rstrip("\r\n").split("\t")] if "\t" in line else line.split()


def parse_trc(text: str, source: str = "<trc>") -> MarkerTrajectories:
    """Parse TRC ``text``; ``source`` names it in errors (``"<source>:<line>"``)."""
    lines = re.split(r"\r\n|\r|\n", text)  # as editors count lines
    if lines and not lines[-1]:
        lines.pop()  # the end of the last line

    def where(i: int) -> str:
        return f"{source}:{i + 1}"

    def need(i: int, what: str) -> list[str]:
        if i >= len(lines):
            raise InputError(where(max(len(lines) - 1, 0)), f"truncated file: expected {what} on line {i + 1}")
        return _split(lines[i])

    first = need(0, "'PathFileType'")
    if not first or first[0] != "PathFileType":
        raise InputError(where(0), f"not a TRC file: expected 'PathFileType', got {lines[0].strip()[:40]!r}")
    keys, values = need(1, "the header keys"), need(2, "the header values")
    keys = [k for k in keys if k]
    if len(values) < len(keys):
        raise InputError(where(2), f"{len(keys)} header keys on line 2 but {len(values)} values")
    header = dict(zip(keys, values, strict=False))
    for key in REQUIRED_KEYS:
        if key not in header:
            raise InputError(where(1), f"header key '{key}' is missing (needs {', '.join(REQUIRED_KEYS)})")
    try:
        rate = float(header["DataRate"])
    except ValueError:
        rate = math.nan
    if not (math.isfinite(rate) and rate > 0):
        raise InputError(where(2), f"DataRate must be a positive number, got {header['DataRate'][:40]!r}")
    counts = {}
    for key in ("NumFrames", "NumMarkers"):
        try:
            counts[key] = int(header[key])
        except ValueError:
            raise InputError(where(2), f"{key} must be an integer, got {header[key][:40]!r}") from None
        if counts[key] < 0:
            raise InputError(where(2), f"{key} must not be negative, got {counts[key]}")
    frame_count, marker_count = counts["NumFrames"], counts["NumMarkers"]
    units = header["Units"].strip().lower()
    if units not in UNITS:
        raise InputError(where(2), f"Units must be one of {', '.join(UNITS)}, got {header['Units'][:40]!r}")

    names_line = need(3, "the 'Frame#' line")
    if len(names_line) < 2 or names_line[0] != "Frame#" or names_line[1] != "Time":
        raise InputError(where(3), "expected 'Frame#', 'Time' and the marker names")
    labels = [f for f in names_line[2:] if f]
    if len(labels) != marker_count:
        raise InputError(where(3), f"NumMarkers is {marker_count} but the line names {len(labels)} markers")
    if len(set(labels)) != len(labels):
        twice = next(lab for lab in labels if labels.count(lab) > 1)
        raise InputError(where(3), f"marker '{twice[:40]}' is named twice")
    axes = [f for f in need(4, "the X1 Y1 Z1 line") if f]
    if len(axes) != 3 * marker_count:
        raise InputError(where(4), f"{len(axes)} coordinate columns for {marker_count} markers (needs "
                                   f"{3 * marker_count}: missing columns)")

    width = 2 + 3 * marker_count
    rows_left = sum(1 for line in lines[5:] if line.strip())
    if rows_left < frame_count:
        raise InputError(where(len(lines) - 1), f"truncated file: NumFrames is {frame_count} but there are "
                                                f"{rows_left} data rows")
    # Rows are kept as they are read (memory in proportion to the text, whatever the header claims).
    frame_numbers: list[int] = []
    time_values: list[float] = []
    rows: list[list[float]] = []
    last = 4
    for i in range(5, len(lines)):
        if not lines[i].strip():
            continue
        fields = _split(lines[i])
        while len(fields) > width and not fields[-1]:
            fields.pop()
        if len(rows) == frame_count:
            raise InputError(where(i), f"more data rows than NumFrames ({frame_count})")
        if len(fields) != width:
            raise InputError(where(i), f"{len(fields)} columns, the header needs {width} (Frame#, Time and X/Y/Z for "
                                       f"{marker_count} markers): missing columns")
        try:
            frame_numbers.append(int(fields[0]))
        except ValueError:
            raise InputError(where(i), f"column 1: frame number {fields[0][:40]!r} is not an integer") from None
        time = _value(fields[1], where(i), 2)
        if time is None:
            raise InputError(where(i), "column 2: the time is missing")
        time_values.append(time)
        row = [math.nan] * (3 * marker_count)
        for m in range(marker_count):
            xyz = [_value(fields[2 + 3 * m + k], where(i), 3 + 3 * m + k) for k in range(3)]
            if all(v is not None for v in xyz):
                row[3 * m:3 * m + 3] = xyz  # type: ignore[assignment]
        rows.append(row)
        last = i
    if len(rows) != frame_count:
        raise InputError(where(last), f"truncated file: NumFrames is {frame_count} but there are {len(rows)} data rows")
    positions = np.array(rows, dtype=np.float64).reshape(frame_count, marker_count, 3)
    frames = np.array(frame_numbers, dtype=np.int64)
    times = np.array(time_values, dtype=np.float64)
    return MarkerTrajectories(tuple(labels), positions * UNITS[units], rate, frames, times, units, source)


def _value(field: str, where: str, column: int) -> float | None:
    """A coordinate: a finite float, or None when missing (empty or NaN)."""
    if not field or field.lower() == "nan":
        return None
    try:
        value = float(field)
    except ValueError:
        raise InputError(where, f"column {column}: {field[:40]!r} is not a number") from None
    if math.isnan(value):
        return None
    if not math.isfinite(value):
        raise InputError(where, f"column {column}: {field[:40]!r} is not a finite number")
    return value


def read_trc(path: str | os.PathLike[str]) -> MarkerTrajectories:
    """Read a TRC file. Every problem is an InputError naming the file and line."""
    path = Path(path)
    text = read_input_text(path)
    return parse_trc(text, str(path))


def _fmt(value: float, decimals: int | None = None) -> str:
    if decimals is not None:
        text = f"{value:.{decimals}f}"
        return text.lstrip("-") if float(text) == 0.0 else text
    return np.format_float_positional(float(value), unique=True, trim="-")


def format_trc(traj: MarkerTrajectories, units: str = "mm", name: str = "markers.trc",
               decimals: int | None = None) -> str:
    """The text of ``traj`` in ``units`` (``mm``, ``cm`` or ``m``); missing markers as empty fields.

    Coordinates are written with ``decimals`` decimals (None: the shortest digits that read back to
    the same float in ``units``).
    """
    if units not in UNITS:
        raise ValueError(f"units must be one of {', '.join(UNITS)}, got {units!r}")
    for label in traj.labels:
        if not label or label != label.strip() or any(c in label for c in "\t\r\n"):
            raise ValueError(f"marker label {label!r} cannot be written to a TRC file")
    f_count, m_count = traj.positions.shape[:2]
    rate = _fmt(traj.frame_rate)
    first = int(traj.frames[0]) if f_count else 1
    out = [
        f"PathFileType\t4\t(X/Y/Z)\t{name}",
        "\t".join(HEADER_KEYS),
        "\t".join([rate, rate, str(f_count), str(m_count), units, rate, str(first), str(f_count)]),
        "\t".join(["Frame#", "Time", *(f"{label}\t\t" for label in traj.labels)]).rstrip("\t"),
        "\t".join(["", "", *(f"{a}{m + 1}" for m in range(m_count) for a in "XYZ")]),
        "",
    ]
    scaled = traj.positions / UNITS[units]
    seen = traj.seen()
    for f in range(f_count):
        fields = [str(int(traj.frames[f])), _fmt(traj.times[f])]
        for m in range(m_count):
            fields += [_fmt(v, decimals) for v in scaled[f, m]] if seen[f, m] else ["", "", ""]
        out.append("\t".join(fields))
    return "\n".join(out) + "\n"


def write_trc(path: str | os.PathLike[str], traj: MarkerTrajectories, units: str = "mm",
              decimals: int | None = None) -> None:
    """Write ``traj`` to ``path`` atomically (:func:`format_trc`)."""
    from pipeline.asset import write_text_atomically

    write_text_atomically(path, format_trc(traj, units, Path(path).name, decimals))
