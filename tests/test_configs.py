"""Every config file composes; bad keys fail at composition with Hydra's error, not later."""

from __future__ import annotations

import pytest
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from handpose.utils.config import CONFIG_DIR
from tests.helpers import compose_train

GROUPS = sorted(p.name for p in CONFIG_DIR.iterdir() if p.is_dir() and p.name not in ("experiment", "stage", "hydra"))


def _options(group: str) -> list[str]:
    """A group's options, subfolders included (experiment/table3/fc.yaml → table3/fc)."""
    return sorted(str(p.relative_to(CONFIG_DIR / group).with_suffix("")) for p in (CONFIG_DIR / group).rglob("*.yaml"))


@pytest.mark.parametrize("group,option", [(g, o) for g in GROUPS for o in _options(g)])
def test_every_group_option_composes(group, option, tmp_path):
    cfg = compose_train([f"{group}={option}"], output_dir=str(tmp_path))
    OmegaConf.to_container(cfg, resolve=True, throw_on_missing=False)


@pytest.mark.parametrize("experiment", _options("experiment"))
def test_every_experiment_composes(experiment, tmp_path):
    cfg = compose_train([f"+experiment={experiment}"], output_dir=str(tmp_path))
    OmegaConf.to_container(cfg, resolve=True, throw_on_missing=False)
    assert set(cfg.stages) <= set(cfg.stage)


def test_default_config_resolves_paths_from_the_checkout(tmp_path):
    cfg = compose_train([], output_dir=str(tmp_path))
    assert cfg.paths.root_dir == str(CONFIG_DIR.parent)
    assert cfg.data.root.startswith(cfg.paths.cache_dir)
    assert cfg.stages == ["prior", "generator", "adversarial"]
    assert cfg.stage.prior.module.headline_protocol == "root_relative"


def test_the_synthetic_default_crops_tighter_than_the_real_datasets(tmp_path):
    """1.1 × the joints' box on the embedded default, in every stage's camera prior; the real datasets keep 2.2 ×."""
    default = compose_train([], output_dir=str(tmp_path))
    assert default.data.scale_factor == 1.1
    assert all(default.stage[s].module.scale_factor == 1.1 for s in ("prior", "generator", "adversarial", "direct"))
    for data in ("stb", "rhd", "mpii_nzsl"):
        assert compose_train([f"data={data}"], output_dir=str(tmp_path)).data.scale_factor == 2.2, data


CPU_BUDGETS = [("cpu_long", [30, 4, 4]), ("cpu_10_4_4", [10, 4, 4]), ("cpu_b32", [14, 2, 2])]


@pytest.mark.parametrize(("budget", "epochs"), CPU_BUDGETS)
def test_cpu_budgets_change_only_the_stages_epochs_and_the_batch(tmp_path, budget, epochs):
    """The older CPU sizes differ from the default only in epochs, the batch and stage I's rate (square-root rule)."""
    default, other = (compose_train(o, output_dir=str(tmp_path)) for o in ([], [f"budget={budget}"]))
    stages = ("prior", "generator", "adversarial")
    assert [default.stage[s].trainer.max_epochs for s in stages] == [20, 2, 2]
    assert default.data.batch_size == 64 and default.stage.prior.module.lr == pytest.approx(1.41e-3)
    assert [other.stage[s].trainer.max_epochs for s in stages] == epochs
    assert other.data.batch_size == 32 and other.stage.prior.module.lr == pytest.approx(1e-3)
    assert other.stage.direct.trainer.max_epochs == epochs[0]  # the direct-regression control follows stage I's budget
    assert other.stage.direct.module.lr == pytest.approx(1e-3)  # ... and its rate
    raw_default, raw_other = (OmegaConf.to_container(c, resolve=False) for c in (default, other))
    for s in stages:
        raw_other["stage"][s]["trainer"]["max_epochs"] = raw_default["stage"][s]["trainer"]["max_epochs"]
    raw_other["data"]["batch_size"] = raw_default["data"]["batch_size"]
    raw_other["stage"]["prior"]["module"]["lr"] = raw_default["stage"]["prior"]["module"]["lr"]
    assert raw_other == raw_default


def test_unknown_key_is_a_composition_error(tmp_path):
    with pytest.raises(ConfigCompositionException, match="not_a_key"):
        compose_train(["data.not_a_key=1"])
    with pytest.raises(ConfigCompositionException, match="nonexistent"):
        compose_train(["model=nonexistent"])


def test_stage_module_instantiates_with_primitive_hparams(tmp_path):
    import hydra

    cfg = compose_train([], output_dir=str(tmp_path))
    module = hydra.utils.instantiate(cfg.stage.prior.module, _convert_="all")
    def primitive(x):
        if isinstance(x, dict):
            return all(isinstance(k, str) and primitive(v) for k, v in x.items())
        if isinstance(x, (list, tuple)):
            return all(primitive(v) for v in x)
        return x is None or isinstance(x, (int, float, str, bool))
    assert primitive(dict(module.hparams))


@pytest.mark.parametrize("experiment", _options("experiment"))
def test_every_experiment_builds_its_stage_modules(experiment, tmp_path, mano_file):
    import hydra

    from handpose.models.deformation import DeformationFC, DeformationGCN

    overrides = [f"+experiment={experiment}"]
    if compose_train(overrides, output_dir=str(tmp_path)).hand_model.source == "mano":
        # paper experiments need the official MANO file: a MANO-format pickle of random arrays stands in for it
        overrides.append(f"hand_model.path={mano_file}")
    cfg = compose_train(overrides, output_dir=str(tmp_path))
    module = hydra.utils.instantiate(cfg.stage.adversarial.module, _convert_="all")
    expected = DeformationFC if cfg.model.deformation == "fc" else DeformationGCN
    assert isinstance(module.deform, expected)
    assert type(module.critic).__name__ == {"multi": "MultiSourceCritic", "single": "SingleSourceCritic"}[cfg.model.critic]


def test_compose_run_sets_the_run_up_as_the_command_line_does(tmp_path, monkeypatch):
    """The public composer notebooks and benchmarks use: Hydra's run folder under the project root (HANDPOSE_ROOT)
    and the task name of the experiment, as `python -m handpose.train +experiment=smoke` would choose them; or the
    folders given."""
    from pathlib import Path

    from hydra.core.hydra_config import HydraConfig

    from handpose.utils.config import compose_run

    monkeypatch.setenv("HANDPOSE_ROOT", str(tmp_path))
    cfg = compose_run(["+experiment=smoke"])
    run_dir = Path(cfg.paths.output_dir)
    assert run_dir.parent == tmp_path / "outputs" / cfg.task_name / "runs"
    assert cfg.task_name == "smoke"
    assert "hydra" not in cfg and list(HydraConfig.get().overrides.task) == ["+experiment=smoke"]
    assert cfg.paths.log_dir == str(tmp_path / "outputs")

    cfg = compose_run(["seed=3"], output_dir=tmp_path / "run", cache_dir=tmp_path / "cache", log_dir=tmp_path / "idx")
    assert (cfg.paths.output_dir, cfg.paths.cache_dir, cfg.paths.log_dir, cfg.seed) == (
        str(tmp_path / "run"), str(tmp_path / "cache"), str(tmp_path / "idx"), 3,
    )  # fmt: skip
    assert list(HydraConfig.get().overrides.task) == ["seed=3"] and cfg.task_name == "train"


def test_stage_table_markdown_known_answer():
    from handpose.train import stage_table_markdown

    summary = {
        "stages": [
            {"stage": "prior", "best_val_epe": 40.123, "test_epe": 40.38, "test_auc": 0.4567, "test_epe_prior": None,
             "protocol": "root_relative", "protocols": {"root_relative": 40.38, "procrustes": 16.04}, "minutes": 6.66},
            {"stage": "generator", "best_val_epe": 38.0, "test_epe": 38.43, "test_auc": 0.5, "test_epe_prior": 40.38,
             "protocol": "root_relative", "protocols": {"root_relative": 38.43, "procrustes": 15.5}, "minutes": 2.6},
        ],
        "mean_pose_baseline_test_epe": 75.18,
    }  # fmt: skip
    lines = stage_table_markdown(summary).splitlines()
    assert lines[0] == "**test EPE per stage (mm; 2D in px) - headline: root_relative**"
    assert lines[2:7] == [
        "| stage | val | test | AUC | prior | PA | min |",
        "|---|---|---|---|---|---|---|",
        "| prior | 40.12 | 40.38 | 0.457 | - | 16.04 | 6.7 |",
        "| generator | 38.00 | 38.43 | 0.500 | 40.38 | 15.50 | 2.6 |",
        "| mean pose | - | 75.18 | - | - | - | - |",
    ]


def test_synthetic_gpu_budget_changes_only_size_and_device(tmp_path):
    """budget=synthetic_gpu: the embedded benchmark (embedded hand model, synthetic data, the same method settings)
    with more and larger renders, larger crops, more epochs and one GPU; nothing else moves."""
    default, gpu = (compose_train(o, output_dir=str(tmp_path)) for o in ([], ["budget=synthetic_gpu"]))
    assert gpu.hand_model.source == "embedded" and gpu.data.name == "synthetic" and gpu.model.backbone == "resnet18"
    assert gpu.trainer.accelerator == "gpu" and gpu.trainer.devices == 1
    assert [gpu.stage[s].trainer.max_epochs for s in ("prior", "generator", "adversarial", "direct")] == [50, 20, 10, 50]
    assert gpu.data.reader_options.image_size == 256 and gpu.data.image_size == 128
    assert gpu.data.reader_options.labels == "annotated" and gpu.data.scale_factor == default.data.scale_factor
    raw_default, raw_gpu = (OmegaConf.to_container(c, resolve=False) for c in (default, gpu))
    for raw in (raw_default, raw_gpu):
        raw["trainer"].pop("accelerator")
        raw["data"]["reader_options"].pop("image_size")
        for key in ("num_samples", "image_size", "batch_size", "eval_batch_size", "num_workers"):
            raw["data"].pop(key)
        for s in ("prior", "generator", "adversarial"):
            raw["stage"][s]["trainer"].pop("max_epochs")
    assert raw_gpu == raw_default


def test_a_gpu_run_without_cuda_stops_before_anything_is_built(tmp_path, monkeypatch):
    import torch

    import handpose.train as train
    from handpose.errors import ConfigError
    from handpose.utils.config import check_accelerator

    def forbidden(*args, **kwargs):
        raise AssertionError("run() built something before checking the accelerator")

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(train.hydra.utils, "instantiate", forbidden)
    out = tmp_path / "run"
    cfg = compose_train(["budget=synthetic_gpu"], output_dir=str(out))
    with pytest.raises(ConfigError, match=r"trainer.accelerator='gpu'.*no CUDA device.*trainer.accelerator=cpu"):
        train.run(cfg)
    assert not (out / "summary.json").exists()
    stage_only = compose_train(["+stage.generator.trainer.accelerator=gpu"], output_dir=str(tmp_path))
    with pytest.raises(ConfigError, match=r"stage.generator.trainer.accelerator="):
        check_accelerator(stage_only)
    check_accelerator(compose_train(["stages=[prior]", "+stage.generator.trainer.accelerator=gpu"], output_dir=str(tmp_path)))
    check_accelerator(compose_train(["budget=synthetic_gpu", "trainer.accelerator=cpu"], output_dir=str(tmp_path)))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    check_accelerator(cfg)  # a machine with CUDA passes
