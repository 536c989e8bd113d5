"""The synthetic labels' annotation convention and the renderer's visibility: annotated is not the same as visible."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from handpose.data import read_records
from handpose.data.annotation import KNUCKLES, AnnotationConvention, annotate, bone_scales, dorsal_vertex_ids
from handpose.data.record import DatasetError
from handpose.data.render import Lighting, project_points, render_mesh
from handpose.data.synthetic import SyntheticConfig, SyntheticGenerator
from handpose.hand.skeleton import BONES, FINGERTIPS, MIDDLE_MCP


@pytest.fixture(scope="module")
def generator() -> SyntheticGenerator:
    return SyntheticGenerator(SyntheticConfig(image_size=128))


def _fixed_pose(generator):
    rng = np.random.default_rng(7)
    from handpose.hand.embedded import sample_natural_pose

    pose, betas = sample_natural_pose(rng, 1)[0], rng.normal(0, 1, 10)
    verts, joints, _ = generator.pose_hand(pose, betas, np.array([0.3, -0.2, 0.1]))
    return verts, joints, betas


def test_offsets_on_a_fixed_pose_are_the_documented_ones(generator):
    verts, joints, betas = _fixed_pose(generator)
    conv = AnnotationConvention(bone_scale_std=0.0)  # proportions checked separately below
    ann = annotate(joints, verts, betas, conv)
    ids = dorsal_vertex_ids()
    k = list(KNUCKLES)
    # knuckles: on the dorsal skin vertex over the joint, 4-12 mm from the centre (the finger's half-depth)
    np.testing.assert_allclose(ann[k], verts[ids[k]], atol=1e-9)
    depth = np.linalg.norm(ann[k] - joints[k], axis=1)
    assert (depth > 4).all() and (depth < 12).all(), depth
    # wrist: 10 mm proximal along wrist -> middle MCP
    axis = (joints[MIDDLE_MCP] - joints[0]) / np.linalg.norm(joints[MIDDLE_MCP] - joints[0])
    np.testing.assert_allclose(ann[0], joints[0] - conv.wrist_proximal_mm * axis, atol=1e-9)
    # tips: 4 mm short of the model's tip along the distal phalanx, then half-way toward the nail side
    for tip in FINGERTIPS:
        along = (joints[tip] - joints[tip - 1]) / np.linalg.norm(joints[tip] - joints[tip - 1])
        expected = joints[tip] - conv.tip_inset_mm * along + 0.5 * (verts[ids[tip - 1]] - joints[tip - 1])
        np.testing.assert_allclose(ann[tip], expected, atol=1e-9)
    # the control convention (all offsets zero) gives the model's joints back
    zero = AnnotationConvention(knuckle_fraction=0.0, tip_inset_mm=0.0, wrist_proximal_mm=0.0, bone_scale_std=0.0)
    tips_zero = annotate(joints, verts, betas, zero)
    non_tip = [j for j in range(21) if j not in FINGERTIPS]
    np.testing.assert_allclose(tips_zero[non_tip], joints[non_tip], atol=1e-9)


def test_bone_proportions_follow_the_shape_but_not_the_shape_space(generator):
    verts, joints, betas = _fixed_pose(generator)
    conv = AnnotationConvention(knuckle_fraction=0.0, tip_inset_mm=0.0, wrist_proximal_mm=0.0, bone_scale_std=0.04)
    ann = annotate(joints, verts, betas, conv)
    scales = bone_scales(betas, conv)
    non_tip_children = [(k, c, p) for k, (c, p) in enumerate(BONES) if c not in FINGERTIPS]
    for k, c, p in non_tip_children:  # each bone keeps its direction and is scaled by its own factor
        np.testing.assert_allclose(ann[c] - ann[p], scales[k] * (joints[c] - joints[p]), atol=1e-9)
    assert 0.9 < scales.min() and scales.max() < 1.1 and scales.std() > 0.005
    # deterministic in β, different for another hand, exactly 1 for the mean shape
    np.testing.assert_array_equal(scales, bone_scales(betas, conv))
    assert not np.allclose(scales, bone_scales(-betas, conv))
    np.testing.assert_allclose(bone_scales(np.zeros(10), conv), 1.0)


def test_samples_store_both_label_sets_with_exact_projections(generator):
    for i in range(6):
        s = generator.sample("train", i)
        for suffix in ("", "_model"):
            np.testing.assert_allclose(project_points(s["joints3d" + suffix], s["K"]), s["joints2d" + suffix], atol=1e-3)
        gap = np.linalg.norm((s["joints3d"] - s["joints3d"][:1]) - (s["joints3d_model"] - s["joints3d_model"][:1]), axis=1)
        assert 3 < gap[1:].mean() < 25, gap  # the convention opens a gap of the size real fits report (mm to cm)


def test_reader_labels_annotated_by_default_model_as_control(tmp_path):
    ann = read_records("synthetic", str(tmp_path), "val", num_samples=3, progress=False, image_size=64)
    ctl = read_records("synthetic", str(tmp_path), "val", num_samples=3, progress=False, image_size=64, labels="model")
    for a, c in zip(ann, ctl):
        assert a.image_path == c.image_path  # the same renders
        assert a.meta["labels"] == "annotated" and c.meta["labels"] == "model"
        assert a.valid3d.all() and c.valid3d.all() and a.visible is not None and c.visible is not None
        assert np.abs(a.joints3d - c.joints3d).max() > 1.0
    with pytest.raises(DatasetError, match="labels"):
        read_records("synthetic", str(tmp_path), "val", num_samples=1, progress=False, image_size=64, labels="skin")


def test_both_label_sets_see_the_same_crops(tmp_path):
    """The control differs from the default in its labels only: both crop around the annotated keypoints, so the
    network's input images are identical (cropping around the model joints would give the control tighter crops)."""
    from handpose.data.image_io import load_image
    from handpose.data.sample import AugmentConfig, SampleBuilder

    ann = read_records("synthetic", str(tmp_path), "val", num_samples=3, progress=False, image_size=64)
    ctl = read_records("synthetic", str(tmp_path), "val", num_samples=3, progress=False, image_size=64, labels="model")
    for augment in (AugmentConfig(enabled=False), AugmentConfig()):
        builder = SampleBuilder(image_size=32, augment=augment)
        for a, c in zip(ann, ctl):
            np.testing.assert_array_equal(a.crop2d, a.joints2d)
            np.testing.assert_array_equal(c.crop2d, a.joints2d)
            image = load_image(a.image_path)
            sa = builder(a, image, np.random.default_rng(a.meta["frame"]))
            sc = builder(c, image, np.random.default_rng(a.meta["frame"]))
            assert torch.equal(sa["image"], sc["image"]) and torch.equal(sa["M"], sc["M"])
            assert (sa["joints3d"] - sc["joints3d"]).abs().max() > 1.0  # the labels still differ


def test_fingers_curled_behind_the_palm_are_annotated_but_not_visible(generator):
    """A fist seen from the back of the hand: the fingertips are tucked behind the palm and proximal phalanges, so
    they are annotated (exact labels) but the depth test marks them hidden; the knuckles facing the camera stay
    visible. The same hand seen from the palm side shows the tips and hides the MCP joints."""
    from handpose.hand import embedded

    frames = embedded.joint_frames()
    local = np.zeros((15, 3))
    for name in ("index", "middle", "ring", "pinky"):
        mcp, pip, dip = embedded.FINGER_JOINTS[name]
        local[mcp - 1, 0], local[pip - 1, 0], local[dip - 1, 0] = np.deg2rad([85, 100, 70])
    pose = np.einsum("jab,jb->ja", frames, local).reshape(45)
    size, f = 128, 160.0
    K = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    # template: fingers +x, palm normal -y (dorsal +y). Camera looks along +z: put the dorsal side toward it.
    to_camera = Rotation.from_matrix(np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    results = {}
    for view, rot in (("back", Rotation.from_euler("y", 180, degrees=True) * to_camera), ("palm", to_camera)):
        verts, joints, ann = generator.pose_hand(pose, np.zeros(10), rot.as_rotvec())
        shift = np.array([0.0, 0.0, 450.0]) - joints.mean(axis=0)
        verts, joints, ann = verts + shift, joints + shift, ann + shift
        render = render_mesh(verts, generator.faces, K, (size, size), np.zeros((size, size, 3), np.uint8),
                             np.array([0.8, 0.6, 0.5]), Lighting(), supersample=1)  # fmt: skip
        results[view] = (generator.visibility(joints, K, render.depth), generator.visibility(ann, K, render.depth))
    tips = list(FINGERTIPS[1:])  # the four curled fingers
    mcps = [5, 9, 13, 17]
    for labels in (0, 1):  # model joints and annotated keypoints alike
        back, palm = results["back"][labels], results["palm"][labels]
        assert not back[tips].any(), back
        assert back[mcps].all(), back
        assert palm[[12, 16, 20]].all(), palm  # (the thumb lies over the curled index tip)
        if labels == 0:  # from the palm side the curled fingers hide the MCP joint centres
            assert not palm[mcps].any(), palm
