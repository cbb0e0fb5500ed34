"""Templates shipped with posable (``assets_templates/``) and the skeleton template's joint graph.

``assets_templates/upper_body/skeleton.toml`` declares the paper's upper-body joints (§3.1).
This module reads the joint graph (names, parents, kinds) and checks it: an unknown parent, a
cycle, a duplicate name or a second root is an :class:`~pipeline.errors.InputError` naming the joint.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import InputError

TEMPLATES_DIR = Path(__file__).resolve().parents[2] / "assets_templates"
UPPER_BODY_DIR = TEMPLATES_DIR / "upper_body"
SKELETON_TEMPLATE = UPPER_BODY_DIR / "skeleton.toml"
JOINT_KINDS = ("free", "quaternion", "axis", "end")


@dataclass(frozen=True)
class JointSpec:
    """One joint of the skeleton template: its name, its parent's name (None at the root), its kind."""

    name: str
    parent: str | None
    kind: str


def read_toml(path: Path) -> dict:
    """Parse a TOML file; a missing file or a syntax error is an InputError naming it (and the line)."""
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(path, f"not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:  # tomllib decodes the whole file first
        line = exc.object[: exc.start].count(b"\n") + 1
        raise InputError(f"{path}:{line}", f"not UTF-8 text (byte {exc.start}), so not valid TOML") from None
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror}") from None


def load_joint_graph(path: Path = SKELETON_TEMPLATE) -> tuple[JointSpec, ...]:
    """The joints of a skeleton template, parents before children, validated.

    Returns them in file order, which must list each parent before its children (the order
    UsdSkel needs for its joint paths).
    """
    doc = read_toml(path)
    entries = doc.get("joints")
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{path}: joints", "expected a non-empty [[joints]] array")
    joints: list[JointSpec] = []
    seen: set[str] = set()
    for i, entry in enumerate(entries):
        where = f"{path}: joints[{i}]"
        if not isinstance(entry, dict):
            raise InputError(where, "expected a table")
        name, parent, kind = entry.get("name"), entry.get("parent"), entry.get("kind")
        if not isinstance(name, str) or not name.isidentifier():
            raise InputError(where, f"joint name must be an identifier, got {name!r}")
        if name in seen:
            raise InputError(where, f"joint '{name}' is declared twice")
        if parent is not None and not isinstance(parent, str):
            raise InputError(where, f"joint '{name}': parent must be a joint name, got {parent!r}")
        if kind not in JOINT_KINDS:
            raise InputError(where, f"joint '{name}': kind must be one of {', '.join(JOINT_KINDS)}, got {kind!r}")
        if parent is None:
            if joints:
                raise InputError(where, f"joint '{name}' has no parent, but '{joints[0].name}' is already the root")
        elif parent == name:
            raise InputError(where, f"joint '{name}' is its own parent (a cycle)")
        elif parent not in seen:
            known = {e.get("name") for e in entries if isinstance(e, dict) and isinstance(e.get("name"), str)}
            reason = "is declared after it (or the joints form a cycle)" if parent in known else "is unknown"
            raise InputError(where, f"joint '{name}': parent '{parent}' {reason}")
        seen.add(name)
        joints.append(JointSpec(name, parent, kind))
    return tuple(joints)


def joint_path(joints: tuple[JointSpec, ...], name: str) -> str:
    """UsdSkel's path-like joint token for ``name`` (``"base/waist/abdomen"``)."""
    by_name = {j.name: j for j in joints}
    parts = []
    current: str | None = name
    while current is not None:
        parts.append(current)
        current = by_name[current].parent
    return "/".join(reversed(parts))
