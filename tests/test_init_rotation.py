"""Where the regressor's global rotation starts: the mean orientation of the training hands (``init_rotation=data``).

Checked against an independent computation (scipy's per-pair ``Rotation.align_vectors`` and its ``Rotation.mean``),
on hands turned by known rotations, with left hands mirrored as the crops are, and through the stages that use it
(stage I's 6D bias, the direct control's heads, a stage initialised from a checkpoint, a real fit's set-up hook).
"""

from __future__ import annotations

from types import SimpleNamespace

import lightning as L
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from handpose.data.record import HandRecord
from handpose.models.rotation import matrix_to_rot6d, mean_orientation, rot6d_to_matrix
from handpose.stages import DirectRegressionStage, PriorStage
from tests.helpers import random_batch

SIZE = 32


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees((Rotation.from_matrix(a) * Rotation.from_matrix(b).inv()).magnitude()))


def _turned(reference: np.ndarray, rotations: Rotation, noise_mm: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.einsum("nij,kj->nki", rotations.as_matrix(), reference)
    return poses + rng.normal(0.0, noise_mm, poses.shape)


def _records(poses: np.ndarray, left: np.ndarray) -> list[HandRecord]:
    """Records of camera-frame hands at 400 mm depth; a left hand is stored mirrored (as a dataset stores it)."""
    out = []
    for pose, is_left in zip(poses, left):
        joints3d = (pose * np.array([-1.0, 1.0, 1.0]) if is_left else pose) + np.array([10.0, -20.0, 400.0])
        joints2d = joints3d[:, :2] / joints3d[:, 2:] * 500.0 + 64.0
        out.append(HandRecord("x.jpg", joints2d.astype(np.float32), joints3d.astype(np.float32),
                              np.ones(21, bool), np.ones(21, bool), None, bool(is_left)))  # fmt: skip
    return out


def _datamodule(records: list[HandRecord]) -> SimpleNamespace:
    return SimpleNamespace(datasets={"train": SimpleNamespace(records=records)})


def test_one_exact_rotation_is_recovered():
    reference = np.random.default_rng(1).normal(0.0, 50.0, (21, 3))
    truth = Rotation.from_rotvec([0.4, -2.1, 0.9])
    got = mean_orientation(reference, _turned(reference, Rotation.concatenate([truth]), 0.0))
    np.testing.assert_allclose(got, truth.as_matrix(), atol=1e-9)
    assert np.linalg.det(got) == pytest.approx(1.0)


def test_the_mean_equals_scipys_alignment_and_mean():
    rng = np.random.default_rng(2)
    reference = rng.normal(0.0, 50.0, (21, 3))
    rotations = Rotation.from_rotvec(rng.normal(0.0, 0.5, (40, 3))) * Rotation.from_rotvec([0.0, 2.0, 0.5])
    poses = _turned(reference, rotations, 3.0)
    # independent: scipy's least-squares rotation per hand (align_vectors(a, b) turns b onto a), then its mean
    each = Rotation.concatenate([Rotation.align_vectors(p, reference)[0] for p in poses])
    np.testing.assert_allclose(mean_orientation(reference, poses), each.mean().as_matrix(), atol=1e-9)


def test_a_mirror_image_never_comes_out():
    # a flat reference (all joints in one plane) aligns with its mirror image as well as with the hand: the rotation
    # must still be proper
    rng = np.random.default_rng(3)
    reference = np.concatenate([rng.normal(0.0, 50.0, (21, 2)), np.zeros((21, 1))], axis=1)
    poses = _turned(reference, Rotation.random(5, random_state=4), 0.5)
    assert np.linalg.det(mean_orientation(reference, poses)) == pytest.approx(1.0)


def test_bad_shapes_name_the_function():
    with pytest.raises(ValueError, match=r"mean_orientation: reference must be \(J, 3\)"):
        mean_orientation(np.zeros((21, 2)), np.zeros((3, 21, 2)))
    with pytest.raises(ValueError, match="no poses"):
        mean_orientation(np.zeros((21, 3)), np.zeros((0, 21, 3)))


def test_rot6d_round_trip():
    r = torch.tensor(Rotation.random(8, random_state=5).as_matrix())
    torch.testing.assert_close(rot6d_to_matrix(matrix_to_rot6d(r)), r)


def test_stage_one_starts_at_the_training_hands_orientation():
    torch.manual_seed(0)
    stage = PriorStage(image_size=SIZE, channels_last=False, init_rotation="data")
    reference = stage.start_pose().numpy().astype(np.float64)
    truth = Rotation.from_rotvec([0.3, 1.9, -0.6])
    rotations = Rotation.from_rotvec(np.random.default_rng(6).normal(0.0, 0.3, (30, 3))) * truth
    poses = _turned(reference, rotations, 2.0)
    left = np.arange(30) % 3 == 0  # every third hand a left one: mirrored back before the rotation is fitted
    got = stage.start_at_data_orientation(_datamodule(_records(poses, left)))
    assert got is not None and _angle_deg(got, rotations.mean().as_matrix()) < 1.0
    bias = stage.prior.regressor.out.bias[:6].detach()
    np.testing.assert_allclose(rot6d_to_matrix(bias).numpy(), got, atol=1e-5)
    # the untrained network's prediction now lies near the turned hands; with the identity it did not
    stage.eval()
    with torch.no_grad():
        pred = stage(torch.zeros(2, 3, SIZE, SIZE)).joints3d[0].numpy()
    mean_pose = np.einsum("ij,kj->ki", got, reference)
    identity = PriorStage(image_size=SIZE, channels_last=False).eval()
    with torch.no_grad():
        before = identity(torch.zeros(2, 3, SIZE, SIZE)).joints3d[0].numpy()
    err_now = np.linalg.norm(pred - mean_pose, axis=1).mean()
    err_before = np.linalg.norm(before - mean_pose, axis=1).mean()
    assert err_now < 0.1 * err_before


def test_incomplete_or_2d_only_hands_are_left_out():
    stage = PriorStage(image_size=SIZE, channels_last=False, init_rotation="data")
    reference = stage.start_pose().numpy().astype(np.float64)
    good = _records(_turned(reference, Rotation.from_rotvec([[0.0, 0.0, 1.0]] * 4), 0.0), np.zeros(4, bool))
    # a hand with an unannotated joint and a 2D-only hand, both turned the other way: they must not count
    odd = _records(_turned(reference, Rotation.from_rotvec([[0.0, 0.0, -1.0]] * 2), 0.0), np.zeros(2, bool))
    odd[0].valid3d[5] = False
    odd[1] = HandRecord("y.jpg", odd[1].joints2d, None, np.ones(21, bool), np.zeros(21, bool), None, False)
    got = stage.start_at_data_orientation(_datamodule(good + odd))
    assert _angle_deg(got, Rotation.from_rotvec([0.0, 0.0, 1.0]).as_matrix()) < 1e-4
    # nothing to average: the rotation stays where it was
    before = stage.prior.regressor.out.bias.detach().clone()
    assert stage.start_at_data_orientation(_datamodule(odd[1:])) is None
    torch.testing.assert_close(stage.prior.regressor.out.bias.detach(), before)


def test_the_direct_control_starts_at_the_same_turned_pose():
    torch.manual_seed(0)
    direct = DirectRegressionStage(image_size=SIZE, channels_last=False, init_rotation="data")
    rotation = torch.tensor(Rotation.from_rotvec([1.0, -0.5, 2.0]).as_matrix(), dtype=torch.float32)
    direct.set_start_rotation(rotation)
    want = direct.start_pose(rotation) / direct.hparams.coord_scale_mm
    torch.testing.assert_close(direct.head[-1].bias.detach().view(21, 3), want)
    torch.testing.assert_close(want * direct.hparams.coord_scale_mm, direct.start_pose() @ rotation.T, atol=1e-3, rtol=0)
    # and the 2D head starts at that pose's projection by the unit camera (half-crop units around the centre)
    half = SIZE / 2.0
    uv = direct.prior.camera_scale * want[:, :2] * direct.hparams.coord_scale_mm
    torch.testing.assert_close(direct.head2d.bias.detach().view(21, 2), uv / half)


def test_a_stage_initialised_from_a_checkpoint_keeps_its_rotation(tmp_path):
    torch.manual_seed(0)
    source = PriorStage(image_size=SIZE, channels_last=False)
    with torch.no_grad():
        source.prior.regressor.out.bias[:6] = matrix_to_rot6d(torch.tensor(Rotation.from_rotvec([0, 0, 2.0]).as_matrix()))
    path = tmp_path / "stage1.ckpt"
    torch.save({"state_dict": source.state_dict(), "hyper_parameters": dict(source.hparams)}, path)
    stage = PriorStage(image_size=SIZE, channels_last=False, init_rotation="data")
    stage.load_weights_from(str(path))
    called = []
    stage.start_at_data_orientation = lambda dm: called.append(dm)  # type: ignore[method-assign]
    stage._trainer = SimpleNamespace(datamodule=_datamodule([]))  # the hook reads the trainer's data module only
    stage.setup("fit")
    assert called == []
    torch.testing.assert_close(stage.prior.regressor.out.bias, source.prior.regressor.out.bias)


class _Data(L.LightningDataModule):
    """Two random batches to train on, and the records whose hands set the starting rotation."""

    def __init__(self, records: list[HandRecord]) -> None:
        super().__init__()
        self.datasets = {"train": SimpleNamespace(records=records)}
        self.batches = [random_batch(2, SIZE, seed=i) for i in range(2)]

    def train_dataloader(self):
        return torch.utils.data.DataLoader(self.batches, batch_size=None)


def test_fitting_from_scratch_sets_the_rotation_and_a_fit_from_a_checkpoint_does_not(tmp_path):
    torch.manual_seed(0)
    stage = PriorStage(image_size=SIZE, channels_last=False, init_rotation="data", lr=1e-9)
    reference = stage.start_pose().numpy().astype(np.float64)
    truth = Rotation.from_rotvec([-0.8, 0.2, 2.4])
    records = _records(_turned(reference, Rotation.concatenate([truth] * 3), 0.0), np.array([False, True, False]))

    def fit(module):
        L.Trainer(max_steps=1, accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
                  enable_model_summary=False, limit_val_batches=0, num_sanity_val_steps=0).fit(module, datamodule=_Data(records))  # fmt: skip

    fit(stage)
    bias = stage.prior.regressor.out.bias[:6].detach()
    assert _angle_deg(rot6d_to_matrix(bias).numpy().astype(np.float64), truth.as_matrix()) < 0.01
    # stage I's checkpoint into a new stage I with init_rotation=data: the checkpoint's rotation, not the data's
    path = tmp_path / "start.ckpt"
    source = PriorStage(image_size=SIZE, channels_last=False)
    torch.save({"state_dict": source.state_dict(), "hyper_parameters": dict(source.hparams)}, path)
    again = PriorStage(image_size=SIZE, channels_last=False, init_rotation="data", lr=1e-9)
    again.load_weights_from(str(path))
    fit(again)
    bias = again.prior.regressor.out.bias[:6].detach()
    assert _angle_deg(rot6d_to_matrix(bias).numpy().astype(np.float64), np.eye(3)) < 0.01


def test_an_unknown_choice_is_refused():
    with pytest.raises(ValueError, match="init_rotation must be one of"):
        PriorStage(image_size=SIZE, init_rotation="mean")
