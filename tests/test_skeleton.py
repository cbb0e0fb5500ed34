"""The skeleton template: parsing, mirrors, locks and the errors a person gets for a bad file."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
import tomli_w

from pipeline.errors import InputError
from pipeline.specs.skeleton import check_markers, load_skeleton
from pipeline.specs.templates import SKELETON_TEMPLATE, load_joint_graph

MIRROR = np.diag([-1.0, 1.0, 1.0])


def test_template_parses_with_mirrors_and_locks(tmp_path):
    spec = load_skeleton()
    assert spec.names == tuple(j.name for j in load_joint_graph())  # the graph reader still agrees
    for joint in spec.joints:
        if joint.mirror:
            original = spec.joint(joint.mirror)
            np.testing.assert_array_equal(joint.translation, MIRROR @ np.array(original.translation))
            if joint.axis is not None:
                np.testing.assert_array_equal(joint.axis, -MIRROR @ np.array(original.axis))
    # The collarbone's skin follows the waist too, on both sides; a mirror follows the mirror images.
    assert spec.joint("l_clavicle").skin_follows == spec.joint("r_clavicle").skin_follows == ("waist",)
    doc = _template()
    _joint(doc, "l_forearm")["skin_follows"] = ["l_shoulder"]
    assert load_skeleton(_write(tmp_path, doc)).joint("r_forearm").skin_follows == ("r_shoulder",)
    # The elbow's twist sits within a millimetre of its hinge (the paper prefers a small translation between the two);
    # its mirror has the same spread.
    assert spec.joint("l_forearm").translation_spread == spec.joint("r_forearm").translation_spread == 0.001
    assert spec.joint("l_elbow").translation_spread is None
    assert spec.joint("l_hand").translation_fixed and spec.joint("waist").translation_fixed
    assert not spec.joint("l_elbow").translation_fixed
    rotations = {j.name for j in spec.joints if j.kind in ("quaternion", "axis")}
    right_arm = {"r_clavicle", "r_shoulder", "r_elbow", "r_forearm", "r_wrist"}
    assert spec.locked("reference") == rotations
    assert spec.locked("arm") == spec.locked("shoulder") == {"waist", "abdomen"} | right_arm
    assert spec.locked("torso") == {"l_clavicle", "l_shoulder", "l_elbow", "l_forearm", "l_wrist"} | right_arm
    # Defaults: an adult's arm out along +X, the elbow's incoming bone perpendicular to its hinge.
    assert 0.2 < spec.joint("l_elbow").translation[0] < 0.35
    assert abs(np.dot(spec.joint("l_elbow").translation, spec.joint("l_elbow").axis)) < 1e-12


def _template() -> dict:
    with open(SKELETON_TEMPLATE, "rb") as handle:
        return tomllib.load(handle)


def _write(tmp_path, doc: dict):
    path = tmp_path / "skeleton.toml"
    path.write_text(tomli_w.dumps(doc))
    return path


def _joint(doc: dict, name: str) -> dict:
    return next(j for j in doc["joints"] if j["name"] == name)


@pytest.mark.parametrize("edit, match", [
    (lambda d: _joint(d, "l_elbow").update(parent="ghost"), "parent 'ghost' is unknown"),
    (lambda d: _joint(d, "waist").update(parent="abdomen"), "joint 'waist': parent 'abdomen' is declared after it"),
    (lambda d: _joint(d, "l_elbow").update(kind="hinge"), "kind must be one of"),
    (lambda d: _joint(d, "abdomen").update(kind="free"), "joint 'abdomen'.*only the root"),
    (lambda d: _joint(d, "abdomen").pop("translation"), "joint 'abdomen'.*needs a translation"),
    (lambda d: _joint(d, "abdomen").update(translation=[0, 1]), "joint 'abdomen'.*three finite numbers"),
    (lambda d: _joint(d, "l_elbow").pop("axis"), "joint 'l_elbow'.*needs an axis"),
    (lambda d: _joint(d, "l_elbow").update(axis=[0, 0, 0]), "joint 'l_elbow'.*axis must not be zero"),
    (lambda d: _joint(d, "abdomen").update(axis=[0, 1, 0]), "joint 'abdomen'.*only axis joints"),
    (lambda d: _joint(d, "abdomen").update(lenght=1), "joint 'abdomen'.*unknown key 'lenght'"),
    (lambda d: _joint(d, "r_elbow").update(mirror="l_wrist"), "joint 'r_elbow'.*not the mirror image"),
    (lambda d: _joint(d, "r_elbow").update(mirror="l_shoulder"), "joint 'r_elbow'.*is 'axis' but its mirror"),
    (lambda d: _joint(d, "r_elbow").update(mirror="r_shoulder"), "joint 'r_elbow'.*must be an original joint"),
    (lambda d: _joint(d, "r_elbow").update(translation=[0, 0, 0]), "joint 'r_elbow'.*mirrored joint takes no"),
    (lambda d: d["joints"].append({"name": "finger", "parent": "l_hand", "kind": "axis",
                                   "translation": [0.1, 0, 0], "axis": [0, 0, 1]}),
     "joint 'finger'.*is an end joint"),
    (lambda d: _joint(d, "l_clavicle").update(skin_follows=["belly"]), "'l_clavicle': skin_follows.*unknown joint"),
    (lambda d: _joint(d, "l_clavicle").update(skin_follows=["abdomen"]), "'l_clavicle': skin_follows.*its parent"),
    (lambda d: _joint(d, "l_forearm").update(skin_follows=["l_hand"]), "'l_forearm': skin_follows.*'l_hand' is an end"),
    (lambda d: _joint(d, "l_clavicle").update(skin_follows="waist"), "'l_clavicle': skin_follows.*list of joint"),
    (lambda d: _joint(d, "r_clavicle").update(skin_follows=["waist"]),
     "'r_clavicle'.*mirrored joint takes no 'skin_follows'"),
    (lambda d: _joint(d, "abdomen").update(translation_spread=0), "'abdomen'.*translation_spread must be a positive"),
    (lambda d: _joint(d, "abdomen").update(translation_spread="1mm"), "'abdomen'.*translation_spread must be a posi"),
    (lambda d: _joint(d, "abdomen").update(translation_spread=float("inf")), "'abdomen'.*translation_spread must"),
    (lambda d: _joint(d, "waist").update(translation_spread=0.01), "'waist'.*translation_spread.*translation_fixed"),
    (lambda d: _joint(d, "l_hand").update(translation_spread=0.01), "'l_hand'.*translation_spread.*an end joint"),
    (lambda d: _joint(d, "r_forearm").update(translation_spread=0.01),
     "'r_forearm'.*mirrored joint takes no 'translation_spread'"),
    (lambda d: _joint(d, "base").update(translation_spread=0.01), "'base'.*takes no 'translation_spread'"),
    (lambda d: d["locks"].update(arm=["waist", "belly"]), "locks.arm.*unknown joint 'belly'"),
    (lambda d: d["locks"].update(arm=["base"]), "locks.arm.*'base'.*cannot be locked"),
    (lambda d: d["locks"].update(arm=["l_hand"]), "locks.arm.*'l_hand' is an end joint"),
    (lambda d: d.update(format=2), "format"),
])
def test_bad_templates_name_the_joint(tmp_path, edit, match):
    doc = _template()
    edit(doc)
    with pytest.raises(InputError, match=match):
        load_skeleton(_write(tmp_path, doc))


def test_marker_checks():
    spec = load_skeleton()
    markers = {"A": "base", "B": "waist", "C": "abdomen", "D": "l_clavicle", "E": "l_shoulder", "F": "l_forearm",
               "G": "l_wrist"}
    check_markers(spec, markers)  # l_elbow carries none but l_forearm below it does; the right arm is locked
    with pytest.raises(InputError, match=r"marker 'X'.*unknown joint 'l_toe'"):
        check_markers(spec, {**markers, "X": "l_toe"})
    without_hand = {k: v for k, v in markers.items() if v != "l_wrist"}
    with pytest.raises(InputError, match=r"joint 'l_wrist'.*no marker"):
        check_markers(spec, without_hand)
    with pytest.raises(InputError, match=r"joint 'l_wrist'.*no marker"):
        load_skeleton(SKELETON_TEMPLATE, markers=without_hand)
    unknown_set = spec.locked
    with pytest.raises(InputError, match="no locks declared for data set 'legs'"):
        unknown_set("legs")
