"""Hydra/OmegaConf plumbing: the config folder, the ``${handpose_root:}`` resolver and checks run after composition."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from handpose.errors import ConfigError
from handpose.utils.hardware import auto_precision, auto_workers

#: The checkout the package runs from (``src/handpose/utils/config.py`` → repository root).
PROJECT_ROOT = Path(__file__).resolve().parents[3]
CONFIG_DIR = PROJECT_ROOT / "conf"


def experiments_from_overrides(overrides: list[str]) -> list[str]:
    """The experiment names in command-line overrides: ``+experiment=a`` and ``'+experiment=[a,b]'`` → ``[a, b]``."""
    names: list[str] = []
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or key.lstrip("+~") != "experiment":
            continue
        value = value.strip()
        if value.startswith("[") and value.endswith("]"):
            value = value[1:-1]
        names += [v.strip().strip("'\"") for v in value.split(",") if v.strip()]
    return names


def task_name() -> str:
    """``${handpose_task:}``: what was run — the command line's experiments joined by ``+``, and ``@<budget>`` when
    ``budget=`` is on the command line too (``smoke+table3/fc``, ``table3/fc@paper``; ``train`` without experiments).

    Reads the launching Hydra job's overrides; ``train`` outside a Hydra launch.
    """
    try:
        from hydra.core.hydra_config import HydraConfig

        overrides = [str(o) for o in HydraConfig.get().overrides.task]
    except Exception:  # composed without Hydra's run config (plain compose API)
        return "train"
    name = "+".join(experiments_from_overrides(overrides)) or "train"
    budgets = [o.split("=", 1)[1] for o in overrides if o.lstrip("+~").startswith("budget=")]
    if budgets:
        name += f"@{budgets[-1]}"
    return name


def run_dir(resume: str | None, new_dir: str) -> str:
    """``${handpose_run_dir:${resume},NEW}``: Hydra's run folder — the resumed run's own folder, else ``NEW``."""
    if resume and (Path(str(resume)).expanduser() / ".hydra" / "config.yaml").is_file():
        return str(Path(str(resume)).expanduser().resolve())
    return str(new_dir)  # (not a run folder: the entry point says so)


def hydra_subdir(resume: str | None) -> str:
    """``${handpose_hydra_subdir:${resume}}``: where Hydra saves the composed config. A resumed run keeps the
    original ``.hydra/`` (the config it resumes with) and records the resume command in ``.hydra/resume_<time>``."""
    if not resume or not (Path(str(resume)).expanduser() / ".hydra" / "config.yaml").is_file():
        return ".hydra"
    import time

    return f".hydra/resume_{time.strftime('%Y-%m-%d_%H-%M-%S')}"


def register_resolvers() -> None:
    """Register the project's resolvers (idempotent); call before composing configs."""
    resolvers = {"handpose_root": lambda: str(PROJECT_ROOT), "handpose_task": task_name, "handpose_run_dir": run_dir,
                 "handpose_hydra_subdir": hydra_subdir, "handpose_precision": auto_precision,
                 "handpose_workers": auto_workers}  # fmt: skip
    for name, fn in resolvers.items():
        if not OmegaConf.has_resolver(name):
            OmegaConf.register_new_resolver(name, fn)


def compose_run(
    overrides: Sequence[str] = (),
    output_dir: str | os.PathLike[str] | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    log_dir: str | os.PathLike[str] | None = None,
) -> DictConfig:
    """``conf/train.yaml`` with Hydra ``overrides``, set up as ``python -m handpose.train`` launches it — for code that
    calls :func:`handpose.train.run` itself (notebooks, benchmarks, tests).

    Hydra's runtime config is registered (a run reads its task name and the overrides it records in
    ``summary.json`` from it) and then dropped from the returned config. ``paths.output_dir`` is the run folder:
    Hydra's ``outputs/<task_name>/runs/<time>`` under the project root as on the command line, or ``output_dir``.
    ``cache_dir`` moves the render cache (``paths.cache_dir``); ``log_dir`` moves ``paths.log_dir``, where runs keep
    the stage index :func:`handpose.train.run` reuses stages from (pass a scratch folder to keep a throw-away run out
    of the checkout's ``outputs/``).
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import open_dict

    register_resolvers()
    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("train", overrides=list(overrides), return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    with open_dict(cfg):
        cfg.paths.output_dir = str(cfg.hydra.run.dir) if output_dir is None else os.fspath(output_dir)
        if cache_dir is not None:
            cfg.paths.cache_dir = os.fspath(cache_dir)
        if log_dir is not None:
            cfg.paths.log_dir = os.fspath(log_dir)
        del cfg.hydra
    return cfg


MANO_DOWNLOAD_URL = "https://mano.is.tue.mpg.de"
MANO_EXAMPLE_PATH = "/path/to/mano_v1_2/models/MANO_RIGHT.pkl"


class HandModelConfigError(ConfigError):
    """The composed config asks for the official MANO model (``hand_model.source=mano``) but gives no usable file."""


def _example_command(cfg: DictConfig) -> str:
    """The user's own command line (from Hydra, when launched by it) with ``hand_model.path`` added."""
    args: list[str] = []
    try:
        from hydra.core.hydra_config import HydraConfig

        args = [a for a in HydraConfig.get().overrides.task if not a.startswith("hand_model.path=")]
    except Exception:  # composed without launching (tests, notebooks): no Hydra run config
        pass
    if not args:
        args = ["+experiment=paper_resnet50", "data=stb", "data.root=/data/STB"]
    return " ".join(["python -m handpose.train", *args, f"hand_model.path={MANO_EXAMPLE_PATH}"])


def check_hand_model(cfg: DictConfig) -> None:
    """Stop a run that selects the official MANO model without a file for it, before anything is built.

    MANO (Romero, Tzionas & Black, SIGGRAPH Asia 2017) is distributed only from its own site under a licence that
    forbids redistribution, so no copy ships with this package: the user downloads it and passes ``hand_model.path``.
    Runs with the embedded hand model (``hand_model.source=embedded``) pass unchecked.

    Raises:
        HandModelConfigError: one message naming ``hand_model.path``, the download page, the licence and an example
            command (instead of Hydra's ``Missing mandatory value`` from deep inside model construction).
    """
    hand: Any = cfg.get("hand_model")
    if hand is None or hand.get("source") != "mano":
        return
    missing = OmegaConf.is_missing(hand, "path") or not hand.get("path")
    if not missing and os.path.exists(os.path.expanduser(str(hand.path))):
        return
    problem = (
        "hand_model.path is not set"
        if missing
        else f"hand_model.path={hand.path!r} does not exist"
    )
    raise HandModelConfigError(
        f"{problem}: this run uses the official MANO hand model (hand_model=mano, which budget=paper and paper_resnet50 select), "
        f"which cannot ship with handpose because the MANO licence forbids redistribution. Download it yourself from "
        f"{MANO_DOWNLOAD_URL} (free registration; never commit the files), unpack it and pass the right-hand file, "
        f"e.g.\n  {_example_command(cfg)}\n(the embedded hand model needs no download: hand_model=embedded, not "
        "the paper's setting)."
    )


def check_accelerator(cfg: DictConfig) -> None:
    """Stop a run whose trainer asks for a GPU on a machine without CUDA, before anything is rendered, read or built.

    Checks ``trainer.accelerator`` and the per-stage ``stage.<name>.trainer.accelerator`` of the stages the run
    trains (``budget=paper``, ``budget=synthetic_gpu`` and ``trainer=gpu`` select ``gpu``).

    Raises:
        ConfigError: naming the key, what this machine has and the two ways on (instead of Lightning's error after
            the data have been rendered or read).
    """
    import torch

    from handpose.errors import ConfigError

    keys = {"trainer.accelerator": OmegaConf.select(cfg, "trainer.accelerator", default="cpu")}
    for name in cfg.get("stages") or []:
        key = f"stage.{name}.trainer.accelerator"
        keys[key] = OmegaConf.select(cfg, key, default=None)
    for key, value in keys.items():
        if str(value).lower() in ("gpu", "cuda") and not torch.cuda.is_available():
            raise ConfigError(
                f"{key}={value!r}, but this machine has no CUDA device (torch.cuda.is_available() is False with torch "
                f"{torch.__version__}). budget=paper, budget=synthetic_gpu and trainer=gpu train on one GPU: run them "
                f"where there is one, or add {key}=cpu to train the same settings on the CPU (far slower)."
            )


register_resolvers()
