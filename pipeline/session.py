"""A scanning session as a studio hands it over: ``session.toml``, ``markerset.toml``, labels.

Everything here is validated at the boundary: an unknown key, a wrong type, a missing file, a
path that leaves the session folder, a duplicate name or an unknown reference is an
:class:`~pipeline.errors.InputError` whose one line names the file and the key (or line).
The formats are documented in ``docs/file-formats.md``.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, model_validator

from pipeline.asset import name_problem
from pipeline.errors import InputError
from pipeline.formats.files import read_input_text
from pipeline.specs.poses import DATASETS, validated_pose
from pipeline.specs.templates import SKELETON_TEMPLATE, load_joint_graph, read_toml

SESSION_FILE = "session.toml"
SESSION_FORMAT = 1
SCAN_DATASETS = ("reference", *DATASETS)
UNITS_TO_METRES = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001, "in": 0.0254}


def _identifier(value: str) -> str:
    problem = name_problem(value, identifier=True)
    if problem:
        raise ValueError(problem)
    return value


Name = Annotated[str, AfterValidator(_identifier)]
"""A scan, pose or marker name: it becomes a file name and a USD prim name (:func:`pipeline.asset.name_problem`)."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


def _relative_path(value: str, key: str) -> str:
    """A path inside the session folder: relative, POSIX, no '..' (``key`` names it in the error)."""
    path = PurePosixPath(value)
    if not value or path.is_absolute() or ".." in path.parts or "\\" in value:
        raise ValueError(f"key '{key}' must be a relative path inside the session folder, got {value!r} (a session "
                         "whose files live elsewhere says allow_outside = true)")
    return value


class ScannerModel(_Strict):
    model: str
    heads: int = Field(ge=1, le=16)
    pitch_horizontal_mm: float = Field(gt=0)
    pitch_vertical_mm: float = Field(gt=0)
    noise_mm: float | None = Field(default=None, ge=0)


class ScanModel(_Strict):
    name: Name
    file: str
    dataset: Literal["reference", "arm", "shoulder", "torso"]
    labels: str | None = None
    date: str | None = None



class SessionModel(_Strict):
    format: Literal[1]
    name: str
    subject: str
    units: Literal["m", "dm", "cm", "mm", "in"]
    up: Literal["+x", "-x", "+y", "-y", "+z", "-z"] | None = None
    front: Literal["+x", "-x", "+y", "-y", "+z", "-z"] | None = None
    reference_scan: Name
    markerset: str = "markerset.toml"
    scanner: ScannerModel
    scans: list[ScanModel] = Field(min_length=1)
    poses: dict[Name, dict[str, float]] = Field(default_factory=dict)
    synth: dict[str, Any] = Field(default_factory=dict)  # how a virtual session was made (informative)
    # A session handed over by someone else must not read the machine's other files into an asset: its files stay
    # inside its folder unless its author says otherwise.
    allow_outside: bool = False

    @model_validator(mode="after")
    def _up_across_front(self) -> SessionModel:
        if self.up is not None and self.front is not None and self.up[1] == self.front[1]:
            raise ValueError(f"key 'front': the scanner's front ({self.front!r}) must be across its up ({self.up!r})")
        return self

    @model_validator(mode="after")
    def _paths_inside(self) -> SessionModel:
        if not self.allow_outside:
            _relative_path(self.markerset, "markerset")
            for i, scan in enumerate(self.scans):
                _relative_path(scan.file, f"scans[{i}].file")
                if scan.labels is not None:
                    _relative_path(scan.labels, f"scans[{i}].labels")
        return self


class MarkerModel(_Strict):
    label: Name
    colour: str
    joint: str
    sets: list[Literal["arm", "shoulder", "torso"]] = Field(min_length=1)
    mirror: Name | None = None


class MarkerSetModel(_Strict):
    format: Literal[1]
    dot_radius_mm: float = Field(default=5.0, gt=0, le=50)
    colours: dict[str, Annotated[list[Annotated[int, Field(ge=0, le=255)]], Field(min_length=3, max_length=3)]]
    markers: list[MarkerModel] = Field(min_length=1)


def _validated(model: type[_Strict], doc: dict, path: Path) -> Any:
    """Validate a parsed TOML document; the first problem becomes a one-line InputError."""
    try:
        return model.model_validate(doc)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in err["loc"]).lstrip(".")
        if err["type"] == "extra_forbidden":
            raise InputError(path, f"key '{loc}': unknown key") from None
        if err["type"] == "missing":
            raise InputError(path, f"key '{loc}': required key is missing") from None
        got = err.get("input")
        if err["type"] == "value_error":  # our own validators' messages already show the value (and a model's key)
            raise InputError(path, f"key '{loc}': {err['ctx']['error']}" if loc else str(err["ctx"]["error"])) from None
        shown = "" if isinstance(got, dict | list) else f" (got {got!r})"
        raise InputError(path, f"key '{loc}': {err['msg']}{shown}") from None


# --------------------------------------------------------------------------------------------
# the validated, immutable session objects that stages use


@dataclass(frozen=True)
class ScanSpec:
    """One scan of the session: its name, data set, PLY/OBJ file and optional hand labels."""

    name: str
    dataset: str
    file: Path
    labels: Path | None
    date: str | None


@dataclass(frozen=True)
class MarkerSpec:
    """One skin marker: label, colour name, the skeleton joint it rides on, the data sets it is painted for, and
    the label of the marker painted at its mirror image across the midline (None: none)."""

    label: str
    colour: str
    joint: str
    sets: tuple[str, ...]
    mirror: str | None = None


@dataclass(frozen=True)
class MarkerSet:
    """The session's markers, the RGB each colour name is recorded as (0-255), the dot radius (m)."""

    path: Path
    colours: dict[str, tuple[int, int, int]]
    markers: tuple[MarkerSpec, ...]
    dot_radius: float

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(m.label for m in self.markers)

    @property
    def mirror_pairs(self) -> tuple[tuple[str, str], ...]:
        """``(label, its mirror's label)`` for each pair of markers painted as mirror images, once per pair."""
        return tuple((m.label, m.mirror) for m in self.markers if m.mirror is not None and m.label < m.mirror)

    def for_dataset(self, dataset: str) -> tuple[MarkerSpec, ...]:
        """Markers painted in scans of ``dataset``; the reference scan carries all of them."""
        if dataset == "reference":
            return self.markers
        return tuple(m for m in self.markers if dataset in m.sets)


@dataclass(frozen=True)
class ScannerSpec:
    model: str
    heads: int
    pitch_horizontal_mm: float
    pitch_vertical_mm: float
    noise_mm: float | None


@dataclass(frozen=True)
class Session:
    """A validated session folder. Paths are absolute; the folder is never written to by stages."""

    root: Path
    name: str
    subject: str
    units: str
    reference_scan: str
    scanner: ScannerSpec
    scans: tuple[ScanSpec, ...]
    markerset: MarkerSet
    poses: dict[str, dict[str, float]]
    synth: dict[str, Any]
    up: str | None = None
    """The scanner axis that points up ("+z"), when the session says; None: found from the reference labels."""
    front: str | None = None
    """The scanner axis the subject faces in the reference scan, when the session says."""

    @property
    def metres_per_unit(self) -> float:
        """Scale from the scanner's declared units to metres."""
        return UNITS_TO_METRES[self.units]

    def scan(self, name: str) -> ScanSpec:
        for s in self.scans:
            if s.name == name:
                return s
        raise InputError(self.root / SESSION_FILE, f"no scan named '{name}'")

    @property
    def truth_dir(self) -> Path:
        """Ground truth of a virtual session; only ``posable evaluate`` may read it."""
        return self.root / "truth"


def _mirror_labels(model: MarkerSetModel, path: Path) -> dict[str, str]:
    """Each paired marker's mirror label, both ways round (a pair may be declared on one marker or on both)."""
    by_label = {m.label: (i, m) for i, m in enumerate(model.markers)}
    mirror: dict[str, str] = {}
    for i, m in enumerate(model.markers):
        if m.mirror is None:
            continue
        where = f"key 'markers[{i}].mirror'"
        if m.mirror not in by_label:
            raise InputError(path, f"{where}: marker '{m.label}' names unknown mirror marker '{m.mirror}'")
        twin = by_label[m.mirror][1]
        if twin.label == m.label or twin.joint != m.joint:
            raise InputError(path, f"{where}: marker '{m.label}' and its mirror '{twin.label}' must be two "
                                   f"markers on one joint (got '{m.joint}' and '{twin.joint}')")
        for a, b in ((m.label, twin.label), (twin.label, m.label)):
            if mirror.setdefault(a, b) != b:
                raise InputError(path, f"{where}: marker '{a}' is paired with both '{mirror[a]}' and '{b}'")
    return mirror


def load_markerset(path: Path, known_joints: tuple[str, ...] | None = None) -> MarkerSet:
    """Read and validate ``markerset.toml``: unique labels, known colours and joints."""
    model: MarkerSetModel = _validated(MarkerSetModel, read_toml(path), path)
    if known_joints is None:
        known_joints = tuple(j.name for j in load_joint_graph(SKELETON_TEMPLATE))
    seen: set[str] = set()
    for i, m in enumerate(model.markers):
        if m.label in seen:
            raise InputError(path, f"key 'markers[{i}].label': marker '{m.label}' is declared twice")
        seen.add(m.label)
        if m.colour not in model.colours:
            raise InputError(path, f"key 'markers[{i}].colour': colour '{m.colour}' of marker '{m.label}' "
                                   f"is not in [colours] ({', '.join(model.colours)})")
        if m.joint not in known_joints:
            raise InputError(path, f"key 'markers[{i}].joint': marker '{m.label}' names unknown joint "
                                   f"'{m.joint}' (skeleton joints: {', '.join(known_joints)})")
    mirror = _mirror_labels(model, path)
    return MarkerSet(
        path=path,
        colours={k: (v[0], v[1], v[2]) for k, v in model.colours.items()},
        markers=tuple(MarkerSpec(m.label, m.colour, m.joint, tuple(m.sets), mirror.get(m.label))
                      for m in model.markers),
        dot_radius=model.dot_radius_mm / 1000.0,
    )


def load_session(folder: str | Path) -> Session:
    """Read and validate a session folder (``session.toml``, its markerset and the listed files)."""
    root = Path(folder).resolve()
    if not root.is_dir():
        raise InputError(root, "session folder not found")
    path = root / SESSION_FILE
    model: SessionModel = _validated(SessionModel, read_toml(path), path)

    scans: list[ScanSpec] = []
    names: set[str] = set()
    for i, s in enumerate(model.scans):
        if s.name in names:
            raise InputError(path, f"key 'scans[{i}].name': scan '{s.name}' is listed twice")
        names.add(s.name)
        file = _existing(root, s.file, path, f"scans[{i}].file", model.allow_outside)
        labels = _existing(root, s.labels, path, f"scans[{i}].labels", model.allow_outside) if s.labels else None
        scans.append(ScanSpec(s.name, s.dataset, file, labels, s.date))
    if model.reference_scan not in names:
        raise InputError(path, f"key 'reference_scan': no scan named '{model.reference_scan}' in [[scans]]")
    reference = next(s for s in scans if s.name == model.reference_scan)
    if reference.dataset != "reference":
        raise InputError(path, f"key 'scans': the reference scan '{reference.name}' must have dataset = \"reference\"")

    markerset = load_markerset(_existing(root, model.markerset, path, "markerset", model.allow_outside))
    poses = {name: validated_pose(p, f"{path}: poses.{name}") for name, p in model.poses.items()}
    sc = model.scanner
    return Session(
        root=root, name=model.name, subject=model.subject, units=model.units,
        reference_scan=model.reference_scan,
        scanner=ScannerSpec(sc.model, sc.heads, sc.pitch_horizontal_mm, sc.pitch_vertical_mm, sc.noise_mm),
        scans=tuple(scans), markerset=markerset, poses=poses, synth=dict(model.synth), up=model.up, front=model.front,
    )


def _existing(root: Path, relative: str, session_file: Path, key: str, allow_outside: bool = False) -> Path:
    """``root / relative`` if it is a file that stays inside ``root`` (symlinks resolved), or anywhere with
    ``allow_outside``."""
    full = (root / relative).resolve()
    if not allow_outside and root not in full.parents:
        raise InputError(session_file, f"key '{key}': path '{relative}' leaves the session folder "
                                       "(allow_outside = true lets a session read files elsewhere)")
    if not full.is_file():
        raise InputError(session_file, f"key '{key}': file '{relative}' not found")
    return full


def read_labels(path: Path, markerset: MarkerSet) -> dict[str, np.ndarray]:
    """Hand labels of one scan: ``label -> (3,) float64`` position, in the scan's units.

    The CSV has a header ``label,x,y,z``; one row per dot a person clicked. An unknown or
    duplicate label, a bad number or a missing column is an InputError naming the line.
    """
    known = set(markerset.labels)
    out: dict[str, np.ndarray] = {}
    reader = csv.reader(io.StringIO(read_input_text(path), newline=""))
    try:
        rows = list(reader)
    except csv.Error as exc:  # a NUL byte, an unclosed quote at the end, a field over csv's size limit
        raise InputError(f"{path}:{reader.line_num}", f"not a readable CSV row: {exc}") from None
    if not rows or [c.strip() for c in rows[0]] != ["label", "x", "y", "z"]:
        raise InputError(f"{path}:1", "expected the header 'label,x,y,z'")
    for line, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 4:
            raise InputError(f"{path}:{line}", f"expected 4 columns, got {len(row)}")
        label = row[0].strip()
        if label not in known:
            raise InputError(f"{path}:{line}", f"unknown marker '{label}' (not in {markerset.path.name})")
        if label in out:
            raise InputError(f"{path}:{line}", f"marker '{label}' is labelled twice")
        try:
            xyz = np.array([float(c) for c in row[1:]])
        except ValueError:
            raise InputError(f"{path}:{line}", f"coordinates must be numbers, got {row[1:]}") from None
        if not all(math.isfinite(v) for v in xyz):
            raise InputError(f"{path}:{line}", "coordinates must be finite")
        out[label] = xyz
    return out
