"""The direct-regression control: shapes, root-relative output, it learns, checkpoints, and the one-command run."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from handpose.losses import pose_loss, supervised_losses
from handpose.stages import STAGES, DirectRegressionStage, PriorStage, stage_class_for
from tests.helpers import compose_train, random_batch

SIZE = 32


def _batch(size: int = 8, image_size: int = SIZE, seed: int = 0) -> dict[str, torch.Tensor]:
    return random_batch(size, image_size, seed)


@pytest.fixture(scope="module")
def stage() -> DirectRegressionStage:
    return DirectRegressionStage(image_size=SIZE, scheduler="none")


def test_forward_shapes_and_root_relative(stage):
    with torch.no_grad():
        pred = stage.eval()(_batch(4)["image"])
    assert pred.joints3d.shape == (4, 21, 3) and pred.joints2d.shape == (4, 21, 2)
    assert pred.joints3d.dtype == torch.float32
    assert torch.all(pred.joints3d[:, 0] == 0.0)  # exactly zero, not merely small
    assert pred.prior.features.shape == (4, stage.prior.feature_dim)
    assert pred.prior.joints3d is pred.joints3d and pred.prior.vertices.shape == (4, 0, 3)  # no mesh


def test_starts_at_the_hand_models_mean_pose(stage):
    hm = stage.prior.hand_model
    out = hm(torch.eye(3)[None], torch.zeros(1, hm.pose_dim), torch.zeros(1, 10))
    mean = (out.joints - out.joints[:, :1])[0]
    bias = stage.head[-1].bias.detach().view(21, 3) * stage.hparams.coord_scale_mm
    torch.testing.assert_close(bias - bias[:1], mean, atol=1e-4, rtol=0)


def test_model_is_encoder_and_heads_only(stage):
    trained = {n for n, p in stage.named_parameters() if p.requires_grad}
    assert trained and all(n.startswith(("prior.encoder.", "head.", "head2d.")) for n in trained)
    assert stage.prior.regressor is None
    assert {id(p) for p in stage.generator_parameters()} == {id(p) for p in stage.parameters()}
    # loss: L_pose (+ the 2D read-out's L_proj); no bone losses
    w = stage.loss_weights()
    assert w["lambda_len"] == 0.0 and w["lambda_dir"] == 0.0
    frozen = DirectRegressionStage(image_size=SIZE, lambda_proj=0.0)
    assert not any(p.requires_grad for p in frozen.head2d.parameters())


def test_2d_readout_does_not_train_the_encoder(stage):
    stage.train().zero_grad()
    pred = stage(_batch(2)["image"])
    pred.joints2d.sum().backward()
    assert stage.head2d.weight.grad is not None
    assert all(p.grad is None for p in stage.prior.encoder.parameters())
    assert all(p.grad is None for p in stage.head.parameters())
    stage.zero_grad()


def test_overfits_one_batch():
    torch.manual_seed(0)
    stage = DirectRegressionStage(image_size=SIZE, scheduler="none", channels_last=False).train()
    batch = _batch(8)
    opt = stage.configure_optimizers()

    def terms() -> dict[str, torch.Tensor]:
        return supervised_losses(*stage.predict_joints(batch), batch, **stage.loss_weights())

    start = terms()["pose"].item()
    for _ in range(30):
        opt.zero_grad()
        terms()["loss"].backward()
        opt.step()
    end = terms()["pose"].item()
    assert end < 0.5 * start, (start, end)
    # below the best constant pose too: it fits each image, not just the batch mean
    mean = batch["joints3d"].mean(0, keepdim=True).expand_as(batch["joints3d"])
    assert end < pose_loss(mean, batch["joints3d"], batch["valid3d"]).item()


def test_init_from_is_ignored(tmp_path, stage):
    path = tmp_path / "prior.ckpt"
    torch.save({"state_dict": PriorStage(image_size=SIZE).state_dict()}, path)
    before = {k: v.clone() for k, v in stage.state_dict().items()}
    stage.load_weights_from(str(path))
    for k, v in stage.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_registered_for_evaluation_and_export(stage):
    assert STAGES["direct"] is DirectRegressionStage
    assert stage_class_for({}, "direct") is DirectRegressionStage
    assert stage_class_for(dict(stage.hparams)) is DirectRegressionStage  # a checkpoint without the recorded name


BUDGETS = [[], ["+experiment=smoke"], ["stage.prior.trainer.max_epochs=7", "stage.prior.module.scheduler=none"]]


@pytest.mark.parametrize("overrides", BUDGETS)
def test_config_follows_stage_one_budget_and_leaves_default_pipeline_alone(overrides, tmp_path):
    cfg = compose_train(overrides, output_dir=str(tmp_path))
    assert list(cfg.stages) == ["prior", "generator", "adversarial"]
    direct, prior = cfg.stage.direct, cfg.stage.prior
    assert direct.module._target_ == "handpose.stages.DirectRegressionStage"
    shared = ("backbone", "weights", "head_hidden", "dropout", "image_size", "scale_factor", "lr", "weight_decay",
              "scheduler", "headline_protocol", "eval_protocols", "lambda_pose", "lambda_proj", "channels_last")
    for key in shared:
        assert direct.module[key] == prior.module[key], key
    assert direct.trainer == prior.trainer
    for key in ("max_batches", "monitor", "select"):
        assert direct.get(key) == prior.get(key, "best"), key
    assert direct.module.lambda_len == 0.0 and direct.module.lambda_dir == 0.0


def test_experiment_runs_the_control_only(tmp_path):
    cfg = compose_train(["+experiment=direct_regression"], output_dir=str(tmp_path))
    assert list(cfg.stages) == ["direct"] and cfg.task_name == "direct_regression"
    assert cfg.stage.direct.module.lr == pytest.approx(1.41e-3) and cfg.stage.direct.module.scheduler == "cosine"
    assert cfg.stage.direct.trainer.max_epochs == 20
    own = compose_train(["+experiment=direct_regression", "stage.direct.trainer={max_epochs: 3}"], str(tmp_path))
    assert own.stage.direct.trainer.max_epochs == 3 and own.stage.prior.trainer.max_epochs == 20


def test_one_command_trains_tests_and_checkpoints(tmp_path, cache_dir):
    from handpose.evaluate import checkpoint_stage
    from handpose.export import load_stage
    from handpose.train import run

    overrides = ["+experiment=[smoke,direct_regression]"]  # smoke: stage I (and so the control) trains 1 epoch
    cfg = compose_train(overrides, output_dir=str(tmp_path), cache_dir=cache_dir)
    summary = run(cfg)
    assert [r["stage"] for r in summary["stages"]] == ["direct"]
    row = summary["stages"][0]
    assert row["test_epe"] > 0 and row["test_epe_prior"] is None
    results = json.loads((tmp_path / "direct" / "test_results.json").read_text())
    headline = cfg.data.protocol
    assert results[headline]["epe_mean"] == pytest.approx(row["test_epe"])
    assert results[headline]["auc"] >= 0 and len(results[headline]["thresholds"]) > 0
    assert (tmp_path / "direct" / "eval.yaml").is_file()

    best = Path(row["checkpoint"])
    ckpt = torch.load(best, map_location="cpu", weights_only=True)
    assert ckpt["handpose_stage"] == "direct"
    assert checkpoint_stage(str(best))[0] is DirectRegressionStage
    module = DirectRegressionStage.load_from_checkpoint(best, map_location="cpu", weights_only=True).eval()
    for key, value in module.state_dict().items():
        torch.testing.assert_close(value, ckpt["state_dict"][key], msg=key)
    loaded = load_stage(str(best))
    assert type(loaded) is DirectRegressionStage and loaded.hparams.image_size == cfg.data.image_size
    image = torch.randn(2, 3, cfg.data.image_size, cfg.data.image_size)
    with torch.no_grad():
        torch.testing.assert_close(loaded(image).joints3d, module(image).joints3d)


def test_exports_to_onnx(stage, tmp_path):
    from handpose.export import check_onnx, export_onnx

    path = export_onnx(stage.eval(), str(tmp_path / "direct.onnx"), SIZE, batch_size=1, exporter="torchscript")
    assert check_onnx(stage, path, SIZE, batch_size=1) <= 1e-4


def test_control_before_the_pipeline_does_not_initialise_it(tmp_path, cache_dir, monkeypatch):
    """``stages=[direct,prior]``: one table with the control and stage I, and stage I trains from scratch."""
    from handpose.stages.base import HandPoseStage
    from handpose.train import run

    loaded: list[str] = []
    monkeypatch.setattr(HandPoseStage, "load_weights_from", lambda self, path: loaded.append(str(path)))
    cfg = compose_train(["+experiment=smoke", "stages=[direct,prior]"], output_dir=str(tmp_path), cache_dir=cache_dir)
    summary = run(cfg)
    assert [r["stage"] for r in summary["stages"]] == ["direct", "prior"]
    assert loaded == []
