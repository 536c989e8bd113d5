"""The global rotation fitted to read-out joints (``model.rotation=readout``): the palm frame and the rotation between
two palms against scipy, the regressor's start, the stage's read-out loss against a hand-written L_pose, that the
paper's kind (``6d``) keeps its parameters, which configs select which, training reaches the read-out layer, and the
ONNX export still matches."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from handpose.losses import supervised_losses
from handpose.models.prior import ManoRegressor
from handpose.models.rotation import palm_frame, rotation_between_palms
from handpose.stages import GeneratorStage, PriorStage
from tests.helpers import compose_train, random_batch

SIZE = 32


def _hand(seed: int = 0) -> torch.Tensor:
    """A root-relative (21, 3) mm point set whose palm is not degenerate."""
    joints = torch.randn(21, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * 40.0
    return joints - joints[:1]


def test_palm_frame_is_a_rotation_that_turns_with_the_hand():
    joints = _hand(1)
    frame = palm_frame(joints)
    torch.testing.assert_close(frame.T @ frame, torch.eye(3, dtype=frame.dtype), atol=1e-12, rtol=0)
    assert torch.det(frame).item() == pytest.approx(1.0)
    for rotvec in ([0.3, -1.2, 2.0], [np.pi - 1e-3, 0.0, 0.0]):
        rot = torch.as_tensor(Rotation.from_rotvec(rotvec).as_matrix())
        torch.testing.assert_close(palm_frame(joints @ rot.T), rot @ frame, atol=1e-10, rtol=0)
    # the first axis follows the four finger bases, the second lies in the plane of that axis and index - little
    along = joints[[5, 9, 13, 17]].sum(0) - 4 * joints[0]
    torch.testing.assert_close(frame[:, 0], along / along.norm(), atol=1e-12, rtol=0)
    across = joints[5] - joints[17]
    assert torch.dot(frame[:, 2], across).abs().item() < 1e-9


def test_rotation_between_palms_recovers_scipys_rotation_and_fits_noisy_palms():
    template = _hand(2)
    truth = Rotation.from_rotvec([[0.4, -2.1, 0.9], [0.0, 0.0, 0.0], [2.5, 1.0, -0.3]])
    turned = torch.einsum("nij,kj->nki", torch.as_tensor(truth.as_matrix()), template)
    got = rotation_between_palms(template, turned)
    np.testing.assert_allclose(got.numpy(), truth.as_matrix(), atol=1e-10)
    # with noise on the joints the result is still a rotation, close to the one scipy fits to the same palm points
    noisy = turned + torch.randn(turned.shape, generator=torch.Generator().manual_seed(3), dtype=turned.dtype)
    got = rotation_between_palms(template, noisy).numpy()
    palm = [0, 5, 9, 13, 17]
    for g, pose in zip(got, noisy.numpy()):
        np.testing.assert_allclose(g.T @ g, np.eye(3), atol=1e-10)
        fitted, _ = Rotation.align_vectors(pose[palm[1:]] - pose[0], template.numpy()[palm[1:]])
        assert np.degrees((Rotation.from_matrix(g) * fitted.inv()).magnitude()) < 3.0


def test_readout_regressor_starts_where_the_6d_one_does():
    torch.manual_seed(0)
    a = PriorStage(image_size=SIZE, channels_last=False).eval()
    b = PriorStage(image_size=SIZE, channels_last=False, rotation="readout").eval()
    image = torch.zeros(2, 3, SIZE, SIZE)
    with torch.no_grad():
        pa, pb = a(image).prior, b(image).prior
    # (the small random output weights move it a little: under 0.3°)
    torch.testing.assert_close(pb.global_orient, torch.eye(3).expand(2, 3, 3), atol=5e-3, rtol=0)
    assert pa.readout is None and pb.readout.shape == (2, 21, 3)
    # untrained, the read-out is the mean hand and the prior is the mean hand: both as the 6D regressor's start
    torch.testing.assert_close(pb.readout[0], a.start_pose(), atol=0.5, rtol=0)
    torch.testing.assert_close(pb.joints3d, pa.joints3d, atol=0.5, rtol=0)
    # a start rotation moves the read-out's bias, and the prior then starts turned by it
    rot = torch.as_tensor(Rotation.from_rotvec([0.2, 1.7, -0.4]).as_matrix(), dtype=torch.float32)
    a.set_start_rotation(rot), b.set_start_rotation(rot)
    with torch.no_grad():
        pa, pb = a(image).prior, b(image).prior
    torch.testing.assert_close(pb.global_orient[0], rot, atol=5e-3, rtol=0)
    torch.testing.assert_close(pb.joints3d, pa.joints3d, atol=0.5, rtol=0)


def test_the_default_reads_out_and_the_paper_rules_keep_the_6d_output(tmp_path):
    stages = ("prior", "generator", "adversarial")
    default = compose_train([], output_dir=str(tmp_path))
    assert default.model.rotation == "readout"
    assert all(default.stage[s].module.rotation == "readout" for s in stages)
    assert default.stage.prior.module.lambda_readout == default.loss.lambda_readout == 3.0
    for overrides in (["rules=paper"], ["+experiment=table2/stages"], ["rules=paper", "model=resnet50"]):
        cfg = compose_train(overrides, output_dir=str(tmp_path))
        assert cfg.model.rotation == "6d", overrides
        assert all(cfg.stage[s].module.rotation == "6d" for s in stages), overrides
    # the option still wins over the rules on the command line, either way
    paper_readout = compose_train(["rules=paper", "model.rotation=readout"], output_dir=str(tmp_path))
    assert paper_readout.model.rotation == "readout"
    assert compose_train(["model.rotation=6d"], output_dir=str(tmp_path)).stage.prior.module.rotation == "6d"


def test_the_6d_regressor_keeps_its_parameters_and_a_bad_value_is_named():
    six_d = ManoRegressor(16, 45)
    assert six_d.readout is None and six_d.out.out_features == 6 + 45 + 10 + 3
    assert not any("readout" in k or "template" in k for k in six_d.state_dict())
    readout = PriorStage(image_size=SIZE, channels_last=False, rotation="readout").prior.regressor
    assert readout.out.out_features == readout.pose_dim + 10 + 3 and readout.readout.out_features == 63
    assert "template" not in readout.state_dict()  # rebuilt from the hand model, never stored
    with pytest.raises(ValueError, match="model.rotation must be one of"):
        ManoRegressor(16, 45, rotation="quaternion")
    with pytest.raises(ValueError, match="needs the hand model's"):
        ManoRegressor(16, 45, rotation="readout")
    with pytest.raises(ValueError, match="lambda_readout must be >= 0"):
        PriorStage(image_size=SIZE, rotation="readout", lambda_readout=-1.0)


@pytest.mark.parametrize("weight", [1.0, 0.25])
def test_supervised_terms_add_the_readouts_pose_loss(weight):
    torch.manual_seed(0)
    stage = PriorStage(image_size=SIZE, channels_last=False, rotation="readout", lambda_readout=weight)
    batch = random_batch(4, SIZE)
    batch["valid3d"][1, 7] = False
    batch["has3d"][3] = False
    pred = stage(batch["image"])
    terms = stage.supervised_terms(pred, batch)
    base = supervised_losses(pred.joints3d, pred.joints2d, batch, **stage.loss_weights())
    # L_pose by hand: per hand the sum of the annotated joints' distances, averaged over the 3D-labelled hands
    readout, target = pred.prior.readout.detach(), batch["joints3d"]
    dist = (readout - target).norm(dim=-1) * batch["valid3d"]
    want = dist.sum(-1)[batch["has3d"]].mean()
    torch.testing.assert_close(terms["readout"].detach(), want, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(terms["loss"].detach(), (base["loss"] + weight * want).detach(), rtol=1e-5, atol=1e-3)
    six_d = PriorStage(image_size=SIZE, channels_last=False)
    plain = six_d.supervised_terms(six_d(batch["image"]), batch)
    assert "readout" not in plain


def test_a_training_step_reaches_the_readout_and_the_stages_hand_it_on(tmp_path):
    torch.manual_seed(0)
    stage = PriorStage(image_size=SIZE, channels_last=False, rotation="readout")
    batch = random_batch(4, SIZE)
    before = stage.prior.regressor.readout.weight.detach().clone()
    opt = torch.optim.Adam(stage.generator_parameters(), lr=1e-3)
    loss = stage.training_step(batch, 0)
    loss.backward()
    grad = stage.prior.regressor.readout.weight.grad
    assert grad is not None and grad.abs().sum() > 0
    opt.step()
    assert not torch.equal(stage.prior.regressor.readout.weight, before)
    # stage II takes the weights over (strict loading of the prior, read-out layer included)
    path = tmp_path / "prior.ckpt"
    torch.save({"state_dict": stage.state_dict(), "hyper_parameters": dict(stage.hparams)}, path)
    generator = GeneratorStage(image_size=SIZE, channels_last=False, rotation="readout")
    generator.load_weights_from(str(path))
    torch.testing.assert_close(generator.prior.regressor.readout.weight, stage.prior.regressor.readout.weight)
    # a stage of the other rotation does not take them, and says which setting differs
    from handpose.errors import ConfigError

    with pytest.raises(ConfigError, match="rotation='readout' in the checkpoint vs '6d' here"):
        GeneratorStage(image_size=SIZE, channels_last=False).load_weights_from(str(path))


def test_onnx_export_of_a_readout_generator_matches_pytorch(tmp_path):
    from handpose.export import check_onnx, export_onnx

    torch.manual_seed(0)
    stage = GeneratorStage(image_size=64, rotation="readout").eval()
    with torch.no_grad():  # turn the read-out away from the template so the rotation is not the identity
        stage.prior.regressor.readout.weight.add_(0.02 * torch.randn_like(stage.prior.regressor.readout.weight))
    torch.set_num_threads(1)
    path = export_onnx(stage, str(tmp_path / "readout.onnx"), 64)
    assert check_onnx(stage, path, 64, batch_size=2, atol=1e-3) <= 1e-3
