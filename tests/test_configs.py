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
