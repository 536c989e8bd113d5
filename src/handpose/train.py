"""Hydra entry point: ``python -m handpose.train [overrides]`` runs the configured stages in order.

Each stage is fitted, then its selected checkpoint is tested and the next stage starts from it:
``stage.<name>.select=best`` (the default) takes the lowest ``val/epe``, ``select=last`` the model after the last
epoch (what He & Hu report; ``rules=paper`` sets it). The run folder holds, per stage, the selected checkpoint
(``checkpoints/best.ckpt`` or ``last.ckpt``; ``keep_checkpoints``), CSV/wandb logs, ``test_results.json`` and
``eval.yaml``; ``summary.json`` (status, overrides, one row per stage) is rewritten after every stage and a summary
table is printed at the end. With ``reuse_stages=true`` a stage that an earlier run trained with the same settings
and code is reused instead of retrained (:mod:`handpose.runs`). The function returns the last stage's best
``val/epe`` so Hydra sweepers (Optuna) can minimise it.
"""

from __future__ import annotations

import json
import logging
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import hydra
import lightning as L
import numpy as np
from omegaconf import DictConfig, OmegaConf

from handpose.runs import StageStore, command_line_overrides, is_rank_zero, read_summary, stage_key, write_summary
from handpose.utils.config import HandModelConfigError, check_hand_model, register_resolvers

log = logging.getLogger("handpose.train")
register_resolvers()

#: ``stage.<name>.select``: which checkpoint of a stage is tested and handed to the next stage.
SELECT = ("best", "last")


#: ``keep_checkpoints``: what a finished stage keeps on disk.
KEEP = ("selected", "all")


def _instantiate_group(group: DictConfig | None) -> dict[str, Any]:
    return {k: hydra.utils.instantiate(c, _convert_="all") for k, c in (group or {}).items() if c and "_target_" in c}


def _mean_pose_baseline(datamodule: Any) -> float | None:
    """Test EPE (root-relative, mm) of always predicting the training set's mean root-relative right-hand pose."""
    from handpose.metrics import evaluate

    train = getattr(datamodule.datasets.get("train"), "records", None)
    test = getattr(datamodule.datasets.get("test"), "records", None)
    if not train or not test or train[0].joints3d is None or test[0].joints3d is None:
        return None

    def rel(records: list) -> np.ndarray:
        j = np.stack([r.joints3d - r.joints3d[:1] for r in records])
        left = np.array([r.is_left for r in records])
        j[left, :, 0] *= -1.0  # the model sees right hands
        return j

    mean = rel(train).mean(axis=0)
    gt = rel(test)
    valid = np.stack([r.valid3d for r in test])
    return float(evaluate(np.repeat(mean[None], len(gt), axis=0), gt, valid, "root_relative")["epe_mean"])


def run(cfg: DictConfig) -> dict[str, Any]:
    """Fit and test every stage in ``cfg.stages``; returns the summary (also written to ``summary.json``).

    ``summary.json`` is rewritten after every stage (``status: running``, then ``completed``; :func:`main` writes
    ``failed`` with the reason when a stage raises), and records the command-line overrides, so a sweep's jobs can be
    compared from their files alone (``python -m handpose.report``).
    """
    check_hand_model(cfg)  # before anything is read or built: a MANO run without its file stops here
    unknown = [s for s in cfg.stages if s not in cfg.stage]
    if unknown:
        raise ValueError(f"stages={list(cfg.stages)}: no stage config for {unknown}; configured stages: {list(cfg.stage)}")
    selects = {s: cfg.stage[s].get("select", "best") for s in cfg.stages}
    bad_select = {s: v for s, v in selects.items() if v not in SELECT}
    if bad_select:
        raise ValueError(f"stage.<name>.select must be one of {SELECT}; got {bad_select}")
    keep = cfg.get("keep_checkpoints", "selected")
    if keep not in KEEP:
        raise ValueError(f"keep_checkpoints must be one of {KEEP}; got {keep!r}")
    if cfg.resume_from and len(cfg.stages) != 1:
        raise ValueError("resume_from resumes one stage: also set stages=[<that stage>]")
    out_dir = Path(cfg.paths.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {
        "status": "running",
        "task_name": str(cfg.task_name),
        "overrides": command_line_overrides(),
        "seed": int(cfg.seed),
        "data": str(cfg.data.name),
        "stages": [],
        "extra_tests": {},
        "mean_pose_baseline_test_epe": None,
        "output_dir": str(out_dir),
    }
    write_summary(out_dir, summary)

    datamodule = hydra.utils.instantiate(cfg.data, _convert_="all")
    extra_data = {n: hydra.utils.instantiate(c, _convert_="all") for n, c in (cfg.get("test_data") or {}).items()}
    store = StageStore(Path(cfg.paths.log_dir) / ".stage_index") if cfg.get("reuse_stages") and not cfg.resume_from else None
    init_from, parent_key = cfg.init_from, None
    for name in cfg.stages:
        # Every stage starts from the run's seed, so its result does not depend on whether the stages before it were
        # trained in this process or reused.
        L.seed_everything(cfg.seed, workers=True)
        key = stage_key(cfg, name, parent_key, init_from) if store else None
        found = store.find(key) if store else None
        stage_dir = out_dir / name
        if found:
            row, module = _reuse_stage(cfg, name, found, stage_dir)
        else:
            row, module = _train_stage(cfg, name, datamodule, init_from, stage_dir, keep)
            if store:
                store.add(key, row, stage_dir)
        if cfg.test and extra_data:
            # a trainer without loggers: the other dataset's hyper-parameters (protocols) differ from the model's
            trainer = _test_trainer(cfg, name, stage_dir)
            for data_name, extra in extra_data.items():
                trainer.test(module, datamodule=extra, ckpt_path=row["checkpoint"] or None, weights_only=True)
                results = module.test_results
                (stage_dir / f"test_results_{data_name}.json").write_text(json.dumps(results, indent=2))
                head = results[module.headline]
                summary["extra_tests"].setdefault(data_name, {"protocol": module.headline, "stages": {}})
                summary["extra_tests"][data_name]["stages"][name] = {"test_epe": head["epe_mean"], "test_auc": head["auc"]}
        if cfg.test and cfg.report_mean_pose_baseline and summary["mean_pose_baseline_test_epe"] is None:
            summary["mean_pose_baseline_test_epe"] = _mean_pose_baseline(_with_splits(datamodule))
        summary["stages"].append(row)
        write_summary(out_dir, summary)
        if getattr(module, "initialises_next_stage", True):  # the direct-regression control hands nothing on
            init_from = row["checkpoint"] or init_from
            parent_key = key
    summary["status"] = "completed"
    write_summary(out_dir, summary)
    _print_summary(summary)
    return summary


def _train_stage(cfg: DictConfig, name: str, datamodule: Any, init_from: str | None, stage_dir: Path, keep: str) -> tuple[dict[str, Any], Any]:
    """Fit one stage, keep its checkpoints by ``keep_checkpoints`` and test the selected one."""
    stage_cfg = cfg.stage[name]
    select = stage_cfg.get("select", "best")
    started = time.time()
    module = hydra.utils.instantiate(stage_cfg.module, _convert_="all")
    if init_from and not cfg.resume_from:
        module.load_weights_from(str(init_from))
    callbacks = _instantiate_group(cfg.callbacks)
    best_cb = callbacks.get("model_checkpoint")
    for cb in callbacks.values():
        if isinstance(cb, L.pytorch.callbacks.ModelCheckpoint):
            cb.dirpath = str(stage_dir / "checkpoints")
    if best_cb is not None:
        best_cb.monitor = stage_cfg.monitor
    loggers = []
    for lg_cfg in (cfg.logger or {}).values():
        if lg_cfg and "_target_" in lg_cfg:
            overrides = {"save_dir": str(stage_dir)}
            if "WandbLogger" in lg_cfg._target_:
                overrides["name"] = f"{name}-{stage_dir.parent.name}"
            loggers.append(hydra.utils.instantiate(lg_cfg, **overrides, _convert_="all"))
    trainer_cfg = _stage_trainer_cfg(cfg, name)
    if stage_cfg.get("max_batches"):
        # global_step counts optimiser steps; a stage with several optimisers takes more than one per batch.
        per_batch = getattr(module, "optimizer_steps_per_batch", lambda *_: 1)(module.hparams.get("n_critic", 1))
        trainer_cfg.max_steps = int(stage_cfg.max_batches) * per_batch
        trainer_cfg.max_epochs = -1
    trainer = hydra.utils.instantiate(
        trainer_cfg, callbacks=list(callbacks.values()), logger=loggers or False, default_root_dir=str(stage_dir),
        _convert_="all",
    )  # fmt: skip
    log.info("stage %s: %s", name, getattr(module, "description", None) or module.prior.hand_model.description)
    trainer.fit(module, datamodule=datamodule, ckpt_path=cfg.resume_from)
    ckpt_dir = stage_dir / "checkpoints"
    best = best_cb.best_model_path if best_cb is not None else ""
    last = ckpt_dir / "last.ckpt"
    if select == "last" or not best:
        # The weights after the final optimiser step, whatever the callbacks last wrote (a step budget can end after
        # the last validation); where ModelCheckpoint keeps its last.ckpt.
        if last.is_symlink() and trainer.is_global_zero:  # ModelCheckpoint(save_last="link"): never write through
            last.unlink()
        trainer.save_checkpoint(last, weights_only=keep == "selected")
        chosen = str(last)
    else:
        chosen = best
    if keep == "selected" and trainer.is_global_zero:
        # Nothing twice: the selected weights stay (the next stage's initialisation, evaluation, export); the
        # optimiser state in last.ckpt is only needed to resume a stage that has not finished.
        for path in (Path(best) if best else None, last):
            if path is not None and str(path) != chosen and path.exists():
                path.unlink()
    row: dict[str, Any] = {
        "stage": name,
        "best_val_epe": float(best_cb.best_model_score) if best_cb is not None and best_cb.best_model_score is not None else None,
        "select": select,
        "checkpoint": chosen,
    }
    if cfg.test:
        trainer.test(module, datamodule=datamodule, ckpt_path=chosen or None, weights_only=True)
        results = module.test_results
        (stage_dir / "test_results.json").write_text(json.dumps(results, indent=2))
        row.update(_test_row(results, module.headline))
    _write_eval_config(cfg, module, stage_dir, chosen)
    row["minutes"] = (time.time() - started) / 60.0
    _finish_wandb(loggers)
    return row, module


def _test_row(results: dict[str, Any], headline: str) -> dict[str, Any]:
    head = results[headline]
    prior = results.get(f"prior/{headline}")
    return {
        "test_epe": head["epe_mean"],
        "test_auc": head["auc"],
        "protocol": headline,
        "protocols": {p: r["epe_mean"] for p, r in results.items() if not p.startswith("prior/")},
        "test_epe_prior": prior["epe_mean"] if prior else None,
    }


def _reuse_stage(cfg: DictConfig, name: str, found: dict[str, Any], stage_dir: Path) -> tuple[dict[str, Any], Any]:
    """A stage trained before with the same settings: its checkpoint and test results, nothing retrained."""
    stage_cfg = cfg.stage[name]
    module = hydra.utils.instantiate(stage_cfg.module, _convert_="all")
    stage_dir.mkdir(parents=True, exist_ok=True)
    source = Path(found["stage_dir"])
    row = {**found["row"], "reused_from": str(source), "minutes": 0.0}
    if cfg.test:
        results_file = source / "test_results.json"
        if results_file.is_file():
            (stage_dir / "test_results.json").write_text(results_file.read_text())
    (stage_dir / "reused_from.json").write_text(json.dumps({"stage_dir": str(source), "checkpoint": row["checkpoint"]}, indent=2))
    _write_eval_config(cfg, module, stage_dir, row["checkpoint"])
    log.info("stage %s: reused from %s (same settings and code; reuse_stages=false retrains)", name, source)
    return row, module


def _stage_trainer_cfg(cfg: DictConfig, name: str) -> DictConfig:
    """The trainer config of stage ``name``: ``trainer`` with the stage's own ``stage.<name>.trainer`` merged on."""
    return OmegaConf.merge(OmegaConf.to_container(cfg.trainer), cfg.stage[name].get("trainer") or {})


def _test_trainer(cfg: DictConfig, name: str, stage_dir: Path) -> Any:
    """A trainer for testing only (no loggers, no callbacks) with the stage's device and precision settings."""
    return hydra.utils.instantiate(_stage_trainer_cfg(cfg, name), logger=False, callbacks=[], default_root_dir=str(stage_dir),
                                   _convert_="all")  # fmt: skip


def _with_splits(datamodule: Any) -> Any:
    """The data module with its train and test datasets read (all stages may have been reused, nothing set up)."""
    if "train" not in datamodule.datasets or "test" not in datamodule.datasets:
        datamodule.prepare_data()
        datamodule.setup(None)
    return datamodule


def _write_eval_config(cfg: DictConfig, module: Any, stage_dir: Path, best: str) -> None:
    """``eval.yaml`` for ``python -m handpose.evaluate``: the data, trainer and model settings of this stage."""
    import yaml

    data = OmegaConf.to_container(cfg.data, resolve=True)
    data.pop("_target_", None)
    trainer = OmegaConf.to_container(cfg.trainer, resolve=True)
    keep = ("accelerator", "precision", "deterministic")
    trainer = {k: v for k, v in trainer.items() if k in keep}
    model = json.loads(json.dumps(dict(module.hparams)))  # tuples → lists, plain types only
    text = (
        f"# {type(module).__name__} of {stage_dir}\n"
        f"# python -m handpose.evaluate test --config {stage_dir / 'eval.yaml'} --ckpt_path {best or 'CKPT'}\n"
        + yaml.safe_dump({"seed_everything": int(cfg.seed), "trainer": trainer, "model": model, "data": data,
                          "out_dir": str(stage_dir / "eval")}, sort_keys=False)  # fmt: skip
    )
    (stage_dir / "eval.yaml").write_text(text)


def _finish_wandb(loggers: list[Any]) -> None:
    # One wandb run per stage: close it so the next stage (or the next multirun job) opens its own.
    if any(type(lg).__name__ == "WandbLogger" for lg in loggers):
        import wandb

        wandb.finish()


def _print_summary(summary: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title="handpose: test metrics per stage (EPE in mm for 3D protocols, px for pixel2d)")
    protocols = sorted({p for r in summary["stages"] for p in r.get("protocols", {})})
    cols = ["stage", "best val EPE", "test EPE", "test AUC", "test EPE of its prior", *[f"EPE {p}" for p in protocols], "minutes"]
    for col in cols:
        table.add_column(col, justify="right")

    def fmt(x: Any, digits: int = 2) -> str:
        return "-" if x is None else f"{x:.{digits}f}"

    for r in summary["stages"]:
        table.add_row(
            r["stage"], fmt(r["best_val_epe"]), fmt(r.get("test_epe")), fmt(r.get("test_auc"), 3), fmt(r.get("test_epe_prior")),
            *[fmt(r.get("protocols", {}).get(p)) for p in protocols], fmt(r["minutes"], 1),
        )  # fmt: skip
    if summary.get("mean_pose_baseline_test_epe") is not None:
        table.add_row("mean-pose baseline", "-", fmt(summary["mean_pose_baseline_test_epe"]), *["-"] * (len(protocols) + 3))
    Console(width=160).print(table)
    print(f"run folder: {summary['output_dir']}")


def record_failure(cfg: DictConfig, error: BaseException) -> dict[str, Any]:
    """Mark the run's ``summary.json`` failed, with the reason; the stages that finished keep their rows and files."""
    out_dir = Path(cfg.paths.output_dir)
    try:
        summary = read_summary(out_dir)
    except (FileNotFoundError, ValueError):
        summary = {"task_name": str(cfg.get("task_name")), "overrides": command_line_overrides(), "stages": [],
                   "output_dir": str(out_dir)}  # fmt: skip
    out_dir.mkdir(parents=True, exist_ok=True)
    summary.update(status="failed", error=f"{type(error).__name__}: {error}")
    if is_rank_zero():
        (out_dir / "error.txt").write_text("".join(traceback.format_exception(error)))
    write_summary(out_dir, summary)
    return summary


def _sweeper_target() -> str | None:
    """The running multirun's sweeper class (``None`` for a single run)."""
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        hydra_cfg = HydraConfig.get()
        return str(hydra_cfg.sweeper._target_) if hydra_cfg.mode == RunMode.MULTIRUN else None
    except Exception:
        return None


@hydra.main(version_base="1.3", config_path="../../conf", config_name="train")
def main(cfg: DictConfig) -> float | None:
    """Run, and return the last stage's best ``val/epe`` (the objective a sweeper minimises).

    A failing job (a crash, or a diverging stage: a non-finite loss stops it) is recorded in its ``summary.json``
    (``status: failed``, ``error``) and ``error.txt``. In a basic-sweeper multirun (a grid) the job then returns
    NaN so the remaining jobs run and the sweep ends normally; elsewhere the error propagates — the Optuna sweeper
    marks the trial failed and goes on until failures exceed ``hydra.sweeper.max_failure_rate``.
    """
    try:
        summary = run(cfg)
    except HandModelConfigError as e:  # a setup error, not a crash: the message alone, no traceback
        sys.exit(f"error: {e}")
    except Exception as e:
        record_failure(cfg, e)
        sweeper = _sweeper_target()
        if sweeper is not None and sweeper.endswith("BasicSweeper"):
            log.error("job failed (%s: %s); recorded in %s/summary.json, the sweep goes on", type(e).__name__, e,
                      cfg.paths.output_dir)  # fmt: skip
            return float("nan")
        raise
    last = summary["stages"][-1] if summary["stages"] else {}
    return last.get("best_val_epe")


if __name__ == "__main__":
    main()
