"""The rigid floor of a virtual session's kinematic solve, and what makes it (docs/solve-accuracy.md).

    .venv/bin/python tools/solve_floor.py SESSION [--variants synth,no-correctives,...]

For each variant of the subject's true marker positions (seen where the scans saw them, from
``SESSION/truth``), two fits of eq. 3 with the solve stage's options:

* ``floor``: the arm's bone translations fixed at the true joint centres (clavicle, shoulder,
  elbow, forearm, wrist; the torso, whose two joints have no true centre, solved): the residual a
  solve that recovers the true skeleton is left with, per data set;
* ``solve``: everything solved (what the solve stage would find on exact marker positions), with
  its bone-length errors against the true centres.

Variants (each takes the previous one's simplification away):

* ``synth``: the truth, ``posing.posed_points`` (DQS skinning plus pose correctives);
* ``no-correctives``: DQS skinning only;
* ``one-twist``: DQS skinning with each limb's twist on one bone (``upperarm01`` moves with
  ``upperarm02``, ``lowerarm01`` with ``lowerarm02``), no correctives;
* ``rigid``: each marker moved rigidly by the bone its joint drives (``upperarm02`` for the shoulder,
  ``lowerarm02`` for the forearm, ``wrist`` for the hand, ``clavicle``, ``spine01`` for the abdomen,
  ``spine04`` for the waist, ``spine05`` for the base): the floor must vanish for the arm.

Reads only the session (the pipeline never reads ``truth/``; this is a measuring tool like
``posable evaluate``). A quick session takes about a minute.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tomllib
from pathlib import Path

import numpy as np

from pipeline.core.posesolve import MarkerObservations, SolveOptions, solve
from pipeline.core.rotations import matrix_to_quat
from pipeline.core.skinning import dual_quaternion
from pipeline.metrics.solve import BONES, TRUE_CENTRES
from pipeline.specs.skeleton import load_skeleton
from pipeline.synth import posing
from pipeline.synth.subject import load_subject

VARIANTS = ("synth", "no-correctives", "one-twist", "rigid")
RIGID_BONE = {"l_shoulder": "upperarm02.L", "l_forearm": "lowerarm02.L", "l_wrist": "wrist.L",
              "l_clavicle": "clavicle.L", "abdomen": "spine01", "waist": "spine04", "base": "spine05"}


def _markers(variant: str, subject, pose: dict, triangle: np.ndarray, bary: np.ndarray,
             joints: list[str]) -> np.ndarray:
    """True marker positions (M, 3) of one pose under a variant."""
    def on_surface(points: np.ndarray) -> np.ndarray:
        return np.einsum("mk,mkd->md", bary, points[subject.triangles[triangle]])

    if variant == "synth":
        return on_surface(posing.posed_points(subject, pose))
    transforms = posing.bone_transforms(subject, pose).copy()
    index = {n: i for i, n in enumerate(subject.bone_names)}
    if variant == "rigid":
        rest = on_surface(subject.rest_points)
        out = np.empty_like(rest)
        for m, joint in enumerate(joints):
            t = transforms[index[RIGID_BONE[joint]]]
            out[m] = t[:3, :3] @ rest[m] + t[:3, 3]
        return out
    if variant == "one-twist":
        for side in ("L", "R"):
            for a, b in (("upperarm01", "upperarm02"), ("lowerarm01", "lowerarm02")):
                transforms[index[f"{a}.{side}"]] = transforms[index[f"{b}.{side}"]]
    points = dual_quaternion(subject.rest_points, subject.weights, matrix_to_quat(transforms[:, :3, :3]),
                             transforms[:, :3, 3])
    return on_surface(points)


def observations(session: Path, variant: str) -> tuple[MarkerObservations, dict[str, np.ndarray]]:
    """A variant's marker positions where the scans saw the markers, and the true joint centres."""
    truth = json.loads((session / "truth" / "truth.json").read_text())
    with open(session / "markerset.toml", "rb") as handle:
        joint_of = {m["label"]: m["joint"] for m in tomllib.load(handle)["markers"]}
    with np.load(session / "truth" / "subject.npz") as data:
        triangle, bary = data["marker_triangle"], data["marker_barycentric"]
    subject = load_subject(truth["morph"])
    labels = truth["marker_labels"]
    joints = [joint_of[label] for label in labels]
    scans = ["reference", *(s for s in truth["scans"] if s != "reference")]
    positions = []
    for scan in scans:
        with np.load(session / "truth" / "scans" / f"{scan}.npz") as data:
            seen = data["marker_visible"] & data["marker_painted"]
            if scan == "reference":
                centres = dict(zip(truth["joint_names"], data["joint_centres"], strict=True))
        p = _markers(variant, subject, truth["scans"][scan]["pose"], triangle, bary, joints)
        p[~seen] = np.nan
        positions.append(p)
    positions = np.array(positions)
    keep = np.isfinite(positions[..., 0]).any(axis=0)
    obs = MarkerObservations(tuple(scans), tuple(truth["scans"][s]["dataset"] for s in scans),
                             tuple(np.array(labels)[keep]), tuple(np.array(joints)[keep]), positions[:, keep], 0)
    return obs, centres


def pinned(spec, centres: dict[str, np.ndarray]):
    """``spec`` with the arm's bone translations fixed at the true centres (as ``evaluate``'s floor)."""
    by_name = {j.name: j for j in spec.joints}
    joints = []
    for joint in spec.joints:
        original = by_name[joint.mirror] if joint.mirror else joint
        parent = by_name[original.parent] if original.parent else None
        if original.name in TRUE_CENTRES and parent is not None and parent.name in TRUE_CENTRES:
            t = centres[TRUE_CENTRES[original.name]] - centres[TRUE_CENTRES[parent.name]]
            t = t * np.array([-1.0, 1.0, 1.0]) if joint.mirror else t
            joint = dataclasses.replace(joint, translation=tuple(float(x) for x in t), translation_fixed=True)
        joints.append(joint)
    return dataclasses.replace(spec, joints=tuple(joints))


def _per_dataset(obs: MarkerObservations, residuals: np.ndarray) -> dict[str, float]:
    rows = np.array(obs.datasets)
    return {d: float(np.sqrt(np.nanmean(residuals[rows == d] ** 2)) * 1000) for d in dict.fromkeys(obs.datasets)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("session", type=Path)
    parser.add_argument("--variants", default=",".join(VARIANTS))
    args = parser.parse_args()
    for variant in args.variants.split(","):
        obs, centres = observations(args.session, variant)
        spec = load_skeleton(markers=dict(zip(obs.labels, obs.joints, strict=True)))
        floor = solve(pinned(spec, centres), obs, SolveOptions(underdetermined="allow"))
        free = solve(spec, obs, SolveOptions(underdetermined="allow"))
        frame = {n: free.frames[0, j, :3, 3] for j, n in enumerate(free.joints)}
        bones = []
        for bone, (a, b, ta, tb) in BONES.items():
            error = np.linalg.norm(frame[a] - frame[b]) - np.linalg.norm(centres[ta] - centres[tb])
            bones.append(f"{bone} {error * 1000:+.1f}")
        per = ", ".join(f"{d} {v:.2f}" for d, v in _per_dataset(obs, floor.residuals).items())
        print(f"{variant:15s} floor {floor.rms * 1000:.2f} mm ({per}); solve {free.rms * 1000:.2f} mm, "
              f"bones (mm) {', '.join(bones)}", flush=True)


if __name__ == "__main__":
    main()
