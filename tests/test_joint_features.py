"""Features read at the joints (``model.joint_features``): the encoder's maps, their sampling, the deformation's use."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from handpose.errors import ConfigError
from handpose.models.backbone import MAP_CHANNELS, ResNetEncoder
from handpose.models.deformation import DeformationFC, DeformationGCN, sample_at_joints
from handpose.stages import AdversarialStage, GeneratorStage
from tests.helpers import compose_train, random_batch

SMALL = {"image_size": 64, "deformation_options": {"hidden": 32, "num_blocks": 2, "feature_reduce": 16}}


@pytest.mark.parametrize("name", ["resnet18", "resnet50"])
def test_the_maps_pass_gives_the_encoders_feature_and_each_stages_map(name):
    encoder = ResNetEncoder(name).eval()
    image = torch.randn(2, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        feature, maps = encoder.forward_maps(image, ("layer1", "layer3"))
        assert torch.equal(feature, encoder(image))  # torchvision's own forward, bit for bit
    assert set(maps) == {"layer1", "layer3"}
    assert maps["layer1"].shape == (2, MAP_CHANNELS[name]["layer1"], 16, 16)  # stride 4
    assert maps["layer3"].shape == (2, MAP_CHANNELS[name]["layer3"], 4, 4)  # stride 16
    with pytest.raises(ValueError, match="layer5"):
        encoder.forward_maps(image, ("layer5",))


def test_sampling_reads_each_cell_at_its_centre_and_blends_between_them():
    """A 4 × 4 map over a 64 px crop: cell (r, c) is centred on crop pixel ((c + ½) · 16 − ½, (r + ½) · 16 − ½)."""
    grid = torch.arange(16.0).view(1, 1, 4, 4)
    centre = lambda k: (k + 0.5) * 16 - 0.5
    points = [(centre(c), centre(r)) for r in range(4) for c in range(4)]  # every cell centre, row by row
    points += [(centre(0.5), centre(0)), (centre(1), centre(2.5)), (-20.0, centre(3)), (100.0, -50.0), (31.5, 31.5)]
    joints = torch.tensor(points)[None]
    out = sample_at_joints([grid, 2 * grid], joints, 64)
    assert out.shape == (1, 21, 2)
    want = list(range(16)) + [0.5, 11.0, 12.0, 3.0, 7.5]  # halfway 0–1; halfway 9–13; left of 12; top right; middle
    torch.testing.assert_close(out[0, :, 0], torch.tensor(want, dtype=torch.float32))
    torch.testing.assert_close(out[0, :, 1], 2 * out[0, :, 0])


def test_sampling_carries_gradients_to_the_maps_not_to_the_positions():
    maps = torch.randn(2, 8, 4, 4, requires_grad=True)
    joints = (torch.rand(2, 21, 2) * 63).requires_grad_(True)
    sample_at_joints([maps], joints, 64).sum().backward()
    assert maps.grad is not None and maps.grad.abs().sum() > 0
    assert joints.grad is None


@pytest.mark.parametrize(
    "cls, options", [(DeformationGCN, {}), (DeformationGCN, {"self_weight": True}), (DeformationFC, {})]
)
def test_a_deformation_fits_offsets_that_only_the_joint_features_carry(cls, options):
    """Target Δ_j = 20 mm · c_j, c_j a random per-sample, per-joint value given only as joint j's feature: the module
    with the feature learns it, the same module without it (prior joints and global feature alike random) cannot.
    The FC, which knows each input's joint, learns nearly all of it; Kipf's graph convolutions blend every node's
    output with its neighbours' (Â h W in every layer), so the plain GCN keeps part of the error, and with its own
    weight for the self-loops (``self_weight``) it does not (measured: 0.48 of the offset left, 0.05 with
    ``self_weight``, 0.12 for the FC; without the feature all stay at 1.00)."""
    gen = torch.Generator().manual_seed(0)

    def data(n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        c = torch.randn(n, 21, 1, generator=gen)
        return (
            torch.randn(n, 21, 3, generator=gen) * 30,
            torch.randn(n, 16, generator=gen),
            c,
            20.0 * c.expand(-1, -1, 3),
        )

    def fit(with_joint: bool) -> float:
        torch.manual_seed(0)
        kwargs = {"hidden": 64, "feature_reduce": 8, "joint_feature_reduce": 8, "norm": "none"}
        kwargs |= ({"num_blocks": 2} if cls is DeformationGCN else {"num_layers": 3}) | options
        net = cls(16, joint_feature_dim=1 if with_joint else 0, **kwargs)
        opt = torch.optim.Adam(net.parameters(), lr=3e-3)
        for _ in range(300):
            x, f, c, y = data(64)
            loss = (net(x, f, c if with_joint else None) - y).abs().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        x, f, c, y = data(512)
        with torch.no_grad():
            return float((net(x, f, c if with_joint else None) - y).abs().mean() / y.abs().mean())

    assert fit(True) < (0.6 if cls is DeformationGCN and not options else 0.2)
    assert fit(False) > 0.95  # nothing to learn it from


def test_a_deformation_checks_its_joint_features():
    net = DeformationGCN(16, hidden=16, num_blocks=1, feature_reduce=8, joint_feature_dim=5)
    x, f = torch.zeros(2, 21, 3), torch.zeros(2, 16)
    with pytest.raises(
        ValueError, match=r"joint_features must be \(B, 21, joint_feature_dim\) = \(2, 21, 5\), got None"
    ):
        net(x, f)
    with pytest.raises(ValueError, match=r"got \(2, 21, 4\)"):
        net(x, f, torch.zeros(2, 21, 4))
    plain = DeformationGCN(16, hidden=16, num_blocks=1, feature_reduce=8)
    with pytest.raises(ValueError, match="joint_feature_dim=0"):
        plain(x, f, torch.zeros(2, 21, 5))
    options = {**SMALL["deformation_options"], "joint_feature_dim": 3}
    with pytest.raises(
        ConfigError, match=r"deformation_options.joint_feature_dim: the stage sets it.*model.joint_features"
    ):
        GeneratorStage(**{**SMALL, "deformation_options": options})


@pytest.mark.parametrize("stage_cls", [GeneratorStage, AdversarialStage])
def test_a_stage_with_joint_features_starts_at_its_prior_and_trains_the_reading_layer(stage_cls):
    stage = stage_cls(**SMALL, joint_features=["layer2", "layer3"])
    assert stage.prior.map_layers == ("layer2", "layer3")
    assert stage.deform.joint_feature_dim == 128 + 256
    batch = random_batch(4, 64, 0)
    stage.eval()
    with torch.no_grad():
        pred = stage(batch["image"])
    assert torch.equal(pred.joints3d, pred.prior.joints3d)  # Δ = 0 at step 0, as without the option
    assert set(pred.prior.feature_maps) == {"layer2", "layer3"}
    stage.train()
    torch.nn.init.normal_(stage.deform.head.weight, std=1e-2)  # a non-zero head: gradients reach the reading layer
    pred = stage(batch["image"])
    (pred.joints3d - batch["joints3d"]).abs().mean().backward()
    assert stage.deform.joint_reduce.weight.grad.abs().sum() > 0


def test_an_unknown_joint_feature_layer_is_named():
    with pytest.raises(ConfigError, match=r"stage.generator.module.joint_features=\['layer9'\].*model.joint_features"):
        GeneratorStage(**SMALL, joint_features=["layer9"])


def test_the_option_reaches_both_refining_stages():
    cfg = compose_train(["model.joint_features=[layer3]"])
    assert list(cfg.stage.generator.module.joint_features) == ["layer3"]
    assert list(cfg.stage.adversarial.module.joint_features) == ["layer3"]
    assert list(compose_train([]).stage.generator.module.joint_features) == []


@pytest.mark.parametrize(
    "deformation, options",
    [
        ("fc", {"hidden": 32, "num_layers": 3, "feature_reduce": 16}),
        (
            "gcn",
            {
                "hidden": 32,
                "num_blocks": 1,
                "feature_reduce": 16,
                "self_weight": True,
                "directed": True,
                "pose_context": True,
            },
        ),
    ],
)
def test_a_stage_with_joint_features_exports_to_onnx_as_it_runs(deformation, options, tmp_path):
    """The sampling is in the exported graph (ONNX GridSample): ONNX Runtime gives the stage's own joints (the GCN
    with every layer option on, so its extra weights and buffers are in the graph too)."""
    ort = pytest.importorskip("onnxruntime")
    from handpose.export import export_onnx

    stage = GeneratorStage(
        image_size=64, deformation=deformation, deformation_options=options, joint_features=["layer2"]
    )
    torch.nn.init.normal_(stage.deform.head.weight, std=1e-2)  # Δ ≠ 0, so the read features matter
    stage.eval()
    path = export_onnx(stage, str(tmp_path / "generator.onnx"), 64)
    image = torch.randn(3, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        pred = stage(image)
    assert (pred.joints3d - pred.prior.joints3d).abs().max() > 0.1
    session = ort.InferenceSession(path)
    joints3d = session.run(None, {session.get_inputs()[0].name: image.numpy()})[0]
    np.testing.assert_allclose(joints3d, pred.joints3d.numpy(), atol=1e-3)


def test_a_wrong_joint_feature_setting_stops_before_anything_trains(tmp_path):
    """Checked with the rest of the config (``validate_train_config``), before data or a stage is built."""
    from handpose.utils.schema import validate_train_config

    def problem(overrides: list[str]) -> str:
        with pytest.raises(ConfigError) as info:
            validate_train_config(compose_train(overrides, output_dir=str(tmp_path)))
        return str(info.value)

    message = problem(["model.joint_features=[layer9]"])
    assert "model.joint_features=['layer9']" in message and "'layer1', 'layer2', 'layer3', 'layer4'" in message
    message = problem(["+model.deformation_options.joint_feature_dim=3"])
    assert "deformation_options.joint_feature_dim=3" in message and "unknown key" in message
    assert "joint_feature_reduce" in problem(["+model.deformation_options.joint_feature_reduce=0"])
    validate_train_config(compose_train(["model.joint_features=[layer2,layer3]"], output_dir=str(tmp_path)))
