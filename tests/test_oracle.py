"""The convention oracle (``handpose.oracle``): known answers on the synthetic renders' own hands."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handpose.data import read_records
from handpose.data.synthetic import SyntheticConfig, SyntheticGenerator
from handpose.oracle import oracle_epes


@pytest.fixture(scope="module")
def hands(tmp_path_factory):
    """Eight rendered test hands (both sides) with both label sets and the exact hands that were rendered, in the
    frame of an un-augmented sample (right-hand frame, root-relative to the model's wrist)."""
    root = str(tmp_path_factory.mktemp("synthetic"))
    options = {"num_samples": 8, "progress": False, "image_size": 64}
    annotated = read_records("synthetic", root, "test", **options)
    control = read_records("synthetic", root, "test", labels="model", **options)
    generator = SyntheticGenerator(SyntheticConfig(image_size=64))
    joints, vertices, betas = [], [], []
    for rec in control:
        m = rec.meta
        v, j, _ = generator.pose_hand(m["hand_pose"], m["betas"], m["global_orient"])
        joints.append(j - j[0])
        vertices.append(v - j[0])
        betas.append(m["betas"])
    assert {r.is_left for r in control} == {False, True}  # both sides: the mirrored frame is checked too
    return annotated, control, np.stack(joints), np.stack(vertices), np.stack(betas), generator.convention


def test_exact_hands_reach_both_label_sets(hands):
    """The rendered hands themselves: the convention applied to them gives the annotated keypoints, for left hands
    (mirrored in the records) as for right ones."""
    annotated, control, joints, vertices, betas, convention = hands
    out = oracle_epes(joints, vertices, betas, control, annotated, convention)
    assert out["convention_oracle_prior_epe"] < 1e-3
    assert out["convention_oracle_test_epe"] < 1e-3
    # the two label sets themselves are far apart: the oracle is not trivially small
    gap = np.linalg.norm(
        np.stack([a.root_relative_right() - c.root_relative_right() for a, c in zip(annotated, control)]), axis=-1
    )
    assert gap.mean() > 5.0


def test_an_orientation_error_costs_more_on_the_annotated_keypoints(hands):
    """The lever arm: hands exact but turned by 20° about the wrist. The convention commutes with the rotation, so the
    oracle's error is that of the annotated keypoints turned by the same rotation (computed here directly), larger
    than the error against the model joints because the annotated keypoints lie farther from their root."""
    annotated, control, joints, vertices, betas, convention = hands
    turns = Rotation.from_rotvec(np.random.default_rng(0).normal(size=(len(joints), 3))).as_rotvec()
    turns = Rotation.from_rotvec(turns / np.linalg.norm(turns, axis=1, keepdims=True) * np.radians(20.0)).as_matrix()
    out = oracle_epes(np.einsum("bij,bkj->bki", turns, joints), np.einsum("bij,bkj->bki", turns, vertices), betas,
                      control, annotated, convention)  # fmt: skip
    y = np.stack([a.root_relative_right() for a in annotated])
    m = np.stack([c.root_relative_right() for c in control])
    want_annotated = np.linalg.norm(np.einsum("bij,bkj->bki", turns, y) - y, axis=-1).mean()
    want_model = np.linalg.norm(np.einsum("bij,bkj->bki", turns, m) - m, axis=-1).mean()
    assert out["convention_oracle_test_epe"] == pytest.approx(want_annotated, abs=1e-3)
    assert out["convention_oracle_prior_epe"] == pytest.approx(want_model, abs=1e-3)
    assert want_annotated > 1.05 * want_model
    # and the annotated keypoints are farther from their root, which is why
    assert np.linalg.norm(y, axis=-1).mean() > 1.05 * np.linalg.norm(m, axis=-1).mean()


def test_mismatched_lengths_are_named(hands):
    annotated, control, joints, vertices, betas, convention = hands
    with pytest.raises(ValueError, match="7 hands for 8 control"):
        oracle_epes(joints[:7], vertices[:7], betas[:7], control, annotated, convention)


def test_the_prior_runs_in_the_precision_the_stage_was_tested_in(hands):
    """The oracle applies the convention to the hands the stage's test measured: under ``bf16-mixed`` (the default
    where bf16 is native) the prior runs under bf16 autocast, as Lightning's test loop runs it, and its hands are
    not the fp32 ones (with fp32 hands, a bf16 smoke run's oracle missed its own prior's test EPE by 0.16 mm)."""
    import torch

    from handpose.data.datamodule import HandDataset
    from handpose.data.sample import SampleBuilder
    from handpose.oracle import prior_outputs
    from handpose.stages import PriorStage
    from handpose.utils.hardware import autocast_for

    _, control, *_ = hands
    torch.manual_seed(0)
    module = PriorStage(image_size=64, channels_last=False)
    dataset = HandDataset(control, SampleBuilder(image_size=64), False)
    module.train()
    fp32, bf16 = (prior_outputs(module, dataset, batch_size=5, precision=p) for p in ("32-true", "bf16-mixed"))
    assert module.training  # the module's mode is restored
    batch = torch.utils.data.default_collate(dataset.samples(list(range(len(dataset))), [None] * len(dataset)))
    module.eval()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        expected = module.prior(module._image({"image": batch["image"]})).joints3d.float()
    torch.testing.assert_close(bf16["joints3d"], expected, rtol=0, atol=1e-4)
    assert (bf16["joints3d"] - fp32["joints3d"]).abs().max() > 1e-3  # bf16 hands are not the fp32 ones
    assert fp32["joints3d"].dtype == bf16["joints3d"].dtype == torch.float32
    with autocast_for("32-true", "cpu"):
        assert not torch.is_autocast_enabled("cpu")
    with autocast_for("bf16-mixed", "cpu"):
        assert torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16
