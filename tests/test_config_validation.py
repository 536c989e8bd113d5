"""``validate_train_config``: every rule reports the dotted key, the value and what is allowed, before anything is
built; and every shipped config validates clean (the validator never rejects a valid config)."""

from __future__ import annotations

import pytest
import torch

from handpose.errors import ConfigError, InputFileError
from handpose.utils.config import CONFIG_DIR
from handpose.utils.schema import encoder_feature_size, signature_of, validate_train_config
from tests.helpers import compose_train


def _problems(overrides: list[str], tmp_path) -> str:
    """The ConfigError message for ``overrides`` (the test fails when the config validates)."""
    cfg = compose_train(overrides, output_dir=str(tmp_path))
    with pytest.raises(ConfigError) as info:
        validate_train_config(cfg)
    return str(info.value)


# -- types -------------------------------------------------------------------------------------------------------------


def test_a_wrong_type_names_the_key_the_value_and_the_type(tmp_path):
    # before: TypeError: '>' not supported between instances of 'int' and 'str', from inside the data loader
    message = _problems(["data.batch_size=abc"], tmp_path)
    assert message.startswith("data.batch_size='abc': expected int, got str")
    assert "HandDataModule.batch_size" in message


def test_types_are_strict_but_a_list_stands_for_a_tuple(tmp_path):
    assert "stage.prior.module.lr='1e-3'" in _problems(["stage.prior.module.lr='1e-3'"], tmp_path)
    assert "expected float" in _problems(["stage.prior.module.lr='1e-3'"], tmp_path)
    # critic_betas: tuple[float, float] in the signature, a list in YAML
    validate_train_config(compose_train(["stage.adversarial.module.critic_betas=[0.4,0.9]"], output_dir=str(tmp_path)))
    message = _problems(["stage.adversarial.module.critic_betas=[0.5,0.9,0.1]"], tmp_path)
    assert "stage.adversarial.module.critic_betas=[0.5, 0.9, 0.1]: expected tuple[float, float]" in message
    message = _problems(["stage.adversarial.module.critic_betas=[0.5,1.5]"], tmp_path)
    assert "stage.adversarial.module.critic_betas=[0.5, 1.5]: item 1.5 must be in [0, 1)" in message


def test_root_keys_are_typed(tmp_path):
    assert "seed='abc': expected int" in _problems(["seed=abc"], tmp_path)
    assert "reuse_stages='maybe': expected bool" in _problems(["reuse_stages=maybe"], tmp_path)
    assert "test=1: expected bool" in _problems(["test=1"], tmp_path)
    assert "init_from=5: expected str | None" in _problems(["init_from=5"], tmp_path)
    message = _problems(["stages=[prior,generatr]"], tmp_path)
    assert "stages=['prior', 'generatr']: no stage config for 'generatr' (did you mean 'generator'?)" in message
    assert "resume=7: expected str | None" in _problems(["resume=7"], tmp_path)


# -- sizes, weights, rates ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "override,expected",
    [
        ("data.batch_size=0", "data.batch_size=0: must be ≥ 1"),
        ("data.eval_batch_size=-4", "data.eval_batch_size=-4: must be ≥ 1"),
        ("data.image_size=0", "data.image_size=0: must be ≥ 1"),
        ("data.num_workers=-1", "data.num_workers=-1: must be ≥ 0"),
        ("stage.prior.trainer.max_epochs=0", "stage.prior.trainer.max_epochs=0: must be ≥ 1"),
        ("stage.generator.max_batches=0", "stage.generator.max_batches=0: must be ≥ 1"),
        ("+trainer.max_steps=0", "trainer.max_steps=0: must be ≥ 1 (or -1"),
        ("model.small_map_wgrad=-1", "model.small_map_wgrad=-1 (used as stage.prior.module.small_map_wgrad): must be ≥ 0"),
    ],
)
def test_sizes_must_be_positive(override, expected, tmp_path):
    assert expected in _problems([override], tmp_path)


def test_max_epochs_minus_one_needs_a_step_budget(tmp_path):
    assert "must be ≥ 1 (or -1 together with" in _problems(["stage.prior.trainer.max_epochs=-1"], tmp_path)
    for ok in (["stage.prior.trainer.max_epochs=-1", "stage.prior.max_batches=5"],
               ["stage.prior.trainer.max_epochs=-1", "+stage.prior.trainer.max_steps=5"]):  # fmt: skip
        validate_train_config(compose_train(ok, output_dir=str(tmp_path)))


def test_negative_loss_weights(tmp_path):
    # set in the loss group: reported once, under the key that was set, although every stage module reads it
    message = _problems(["loss.lambda_proj=-0.1"], tmp_path)
    assert message.startswith("loss.lambda_proj=-0.1: must be ≥ 0 (a loss weight)")
    message = _problems(["stages=[direct]", "stage.direct.module.lambda_len=-1"], tmp_path)
    assert "stage.direct.module.lambda_len=-1: must be ≥ 0" in message
    message = _problems(["stages=[adversarial]", "loss.lambda_wass=-1"], tmp_path)
    assert "loss.lambda_wass=-1: must be ≥ 0" in message


@pytest.mark.parametrize(
    "override,expected",
    [
        ("stage.prior.module.lr=0", "stage.prior.module.lr=0: must be > 0 (a learning rate)"),
        ("stage.adversarial.module.critic_lr=-1e-4", "stage.adversarial.module.critic_lr=-0.0001: must be > 0"),
        ("stage.generator.module.deformation_lr=0.0", "stage.generator.module.deformation_lr=0.0: must be > 0"),
    ],
)
def test_learning_rates_must_be_positive(override, expected, tmp_path):
    assert expected in _problems([override], tmp_path)


# -- choices -----------------------------------------------------------------------------------------------------------


def test_unknown_protocols(tmp_path):
    message = _problems(["data.protocol=root_relativ"], tmp_path)
    assert "data.protocol='root_relativ': must be one of" in message and "did you mean 'root_relative'?" in message
    assert "procrustes" in message  # the known ones are listed
    message = _problems(["data.eval_protocols=[root_relative,pa]"], tmp_path)
    assert "data.eval_protocols=['root_relative', 'pa']: item 'pa' must be one of" in message


@pytest.mark.parametrize(
    "override,expected",
    [
        ("data.eval_count=all", "data.eval_count='all': must be one of ['annotated', 'visible']"),
        ("stage.prior.select=first", "stage.prior.select='first': must be one of ['best', 'last']"),
        ("keep_checkpoints=some", "keep_checkpoints='some': must be one of ['selected', 'all']"),
        ("model.backbone=resnet19", "model.backbone='resnet19' (used as stage.prior.module.backbone): must be one of"),
        ("stage.prior.module.scheduler=linear", "stage.prior.module.scheduler='linear': must be one of ['none', 'cos"),
        ("trainer.precision=bf17", "trainer.precision='bf17': expected 64 | 32 | 16"),
    ],
)
def test_choices(override, expected, tmp_path):
    assert expected in _problems([override], tmp_path)


def test_an_interpolated_value_is_reported_once_at_its_key(tmp_path):
    message = _problems(["model.backbone=resnet19"], tmp_path)
    assert message.count("resnet19") == 1 and "problems" not in message  # 3 stage modules read it


# -- the crops the encoder can train on --------------------------------------------------------------------------------


def test_encoder_feature_size_matches_the_real_encoder():
    from handpose.models.backbone import ResNetEncoder

    encoder = ResNetEncoder("resnet18").eval()
    seen = []
    encoder.net.layer4.register_forward_hook(lambda _m, _i, out: seen.append(out.shape[-1]))
    for size in (1, 32, 33, 64):
        with torch.no_grad():
            encoder(torch.zeros(1, 3, size, size))
        assert encoder_feature_size("resnet18", size) == seen[-1], size
    assert encoder_feature_size("resnet50", 224) == 7
    assert encoder_feature_size("resnet18", 0) is None


def test_a_crop_the_encoder_cannot_train_on(tmp_path):
    # ≤ 32 px the last feature map is 1×1: BatchNorm in training fails on a batch of one
    message = _problems(["data.image_size=32", "data.batch_size=1"], tmp_path)
    assert message.startswith("data.image_size=32 (used as stage.prior.module.image_size): with data.batch_size=1")
    assert "BatchNorm" in message and "data.image_size ≥ 33 or data.batch_size ≥ 2" in message
    for ok in (["data.image_size=33", "data.batch_size=1"], ["data.image_size=16", "data.batch_size=2"]):
        validate_train_config(compose_train(ok, output_dir=str(tmp_path)))


def test_joined_rules(tmp_path):
    message = _problems(["stage.prior.module.image_size=96"], tmp_path)
    assert "stage.prior.module.image_size=96: differs from data.image_size=64" in message
    message = _problems(["+experiment=table3/fc", "data.batch_size=1", "model.deformation_options.norm=batch"],
                        tmp_path)  # fmt: skip
    assert "model.deformation_options.norm='batch'" in message
    assert "BatchNorm1d needs training batches of ≥ 2" in message
    message = _problems(["stage.adversarial.trainer.gradient_clip_val=1.0"], tmp_path)
    assert "stage.adversarial.trainer.gradient_clip_val=1.0: stage adversarial optimises manually" in message


# -- unknown keys ------------------------------------------------------------------------------------------------------


def test_unknown_keys_of_a_target_list_the_allowed_keys_and_the_closest(tmp_path):
    message = _problems(["+data.batchsize=16"], tmp_path)
    assert message.startswith("data.batchsize=16: unknown key, handpose.data.datamodule.HandDataModule takes no 'batch")
    assert "did you mean 'batch_size'?" in message and "Allowed keys: augment, batch_size, eval_batch_size" in message
    # the stages forward **kwargs to their base class: the set of keys is still closed
    message = _problems(["+stage.adversarial.module.lamda_wass=0.1"], tmp_path)
    assert "stage.adversarial.module.lamda_wass=0.1: unknown key" in message
    assert "did you mean 'lambda_wass'?" in message
    assert "critic_lr" in message and "lambda_pose" in message  # its own and its bases' parameters
    message = _problems(["+stage.prior.trainer.max_epoch=3"], tmp_path)
    assert "stage.prior.trainer.max_epoch=3: unknown key, lightning.pytorch.Trainer" in message
    assert "did you mean 'max_epochs'?" in message
    message = _problems(["+stage.prior.selct=last"], tmp_path)
    assert "stage.prior.selct='last': unknown key" in message and "did you mean 'select'?" in message


def test_nested_targets_are_validated_as_their_own_target(tmp_path):
    profiler = "{_target_:lightning.pytorch.profilers.SimpleProfiler,extend:false}"
    message = _problems([f"trainer.profiler={profiler}"], tmp_path)
    assert "trainer.profiler.extend=False: unknown key" in message and "did you mean 'extended'?" in message
    early = "{_target_:lightning.pytorch.callbacks.EarlyStopping,monitor:val/epe,patience:x}"
    message = _problems([f"+callbacks.early={early}"], tmp_path)
    assert "callbacks.early.patience='x': expected int" in message
    assert "cannot be imported" in _problems(["trainer._target_=lightning.pytorch.Trainr"], tmp_path)


def test_a_kwargs_target_takes_any_key(tmp_path):
    assert signature_of(__import__("lightning").pytorch.loggers.WandbLogger).open
    validate_train_config(compose_train(["logger=wandb", "+logger.wandb.entity=me"], output_dir=str(tmp_path)))


# -- option dicts ------------------------------------------------------------------------------------------------------


def test_unknown_option_dict_keys_in_the_config(tmp_path):
    message = _problems(["+model.deformation_options.num_block=3"], tmp_path)
    path = "stage.generator.module.deformation_options.num_block"
    assert message.startswith(f"{path}=3 (set as model.deformation_options.num_block): unknown key")
    assert "did you mean 'num_blocks'?" in message and "num_layers (fc only)" in message
    message = _problems(["+model.critic_options.kcs_hiden=64"], tmp_path)
    assert "stage.adversarial.module.critic_options.kcs_hiden=64" in message and "did you mean 'kcs_hidden'?" in message
    assert "expected int" in _problems(["model.deformation_options.hidden=wide"], tmp_path)
    assert "must be one of" in _problems(["model.deformation_options.norm=batchnorm"], tmp_path)
    # another kind's key is no error (one config serves both sides of the ablation): the default GCN options in FC
    validate_train_config(compose_train(["+experiment=table3/fc"], output_dir=str(tmp_path)))
    assert "hand_model.num_pca_com=4" in _problems(["+hand_model.num_pca_com=4"], tmp_path)
    assert "data.augment.rotation=10" in _problems(["+data.augment.rotation=10"], tmp_path)


def test_unknown_option_dict_keys_at_construction():
    from handpose.models.critic import build_critic
    from handpose.stages import GeneratorStage

    with pytest.raises(ConfigError) as info:
        GeneratorStage(image_size=32, deformation_options={"hidden": 8, "num_block": 1})
    message = str(info.value)
    assert message.startswith("stage.generator.module.deformation_options.num_block=1: unknown key")
    assert "did you mean 'num_blocks'?" in message and "Allowed keys: activation, adjacency (gcn only)" in message
    with pytest.raises(ConfigError, match=r"stage\.adversarial\.module\.critic_options\.hiden=8.*mean 'hidden'"):
        build_critic("single", 16, options_key="stage.adversarial.module.critic_options", hiden=8)
    assert build_critic("single", 16, kcs_hidden=8).__class__.__name__ == "SingleSourceCritic"  # multi-only: dropped


# -- several problems, files -------------------------------------------------------------------------------------------


def test_every_problem_in_one_message(tmp_path):
    message = _problems(["data.batch_size=0", "stage.prior.module.lr=-1", "+data.batchsize=3"], tmp_path)
    assert message.startswith("3 problems in the config (nothing was built):")
    assert all(k in message for k in ("data.batch_size=0", "stage.prior.module.lr=-1", "data.batchsize=3"))


def test_a_missing_init_from_is_an_input_file_error(tmp_path):
    cfg = compose_train([f"init_from={tmp_path}/none.ckpt"], output_dir=str(tmp_path))
    with pytest.raises(InputFileError, match=r"init_from='.*none\.ckpt': no such file"):
        validate_train_config(cfg)


# -- every shipped config is valid -------------------------------------------------------------------------------------


def _experiments() -> list[str]:
    root = CONFIG_DIR / "experiment"
    return sorted(str(p.relative_to(root).with_suffix("")) for p in root.rglob("*.yaml"))


@pytest.mark.parametrize("experiment", _experiments())
def test_every_shipped_experiment_validates(experiment, tmp_path, mano_file):
    overrides = [f"+experiment={experiment}"]
    for extra in ([], ["budget=paper"]):
        cfg = compose_train(overrides + extra, output_dir=str(tmp_path))
        if cfg.hand_model.source == "mano":
            cfg = compose_train(overrides + extra + [f"hand_model.path={mano_file}"], output_dir=str(tmp_path))
        validate_train_config(cfg)


def test_the_default_and_every_group_option_validate(tmp_path, mano_file):
    groups = [p.name for p in CONFIG_DIR.iterdir() if p.is_dir() and p.name not in ("experiment", "stage", "hydra")]
    validate_train_config(compose_train([], output_dir=str(tmp_path)))
    for group in sorted(groups):
        folder = CONFIG_DIR / group
        for option in sorted(str(p.relative_to(folder).with_suffix("")) for p in folder.rglob("*.yaml")):
            mano = (group, option) in {("hand_model", "mano"), ("budget", "paper")}
            overrides = [f"{group}={option}"] + ([f"hand_model.path={mano_file}"] if mano else [])
            validate_train_config(compose_train(overrides, output_dir=str(tmp_path)))
