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
import os
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import hydra
import lightning as L
import numpy as np
from omegaconf import DictConfig, OmegaConf, open_dict

from handpose.runs import StageStore, command_line_overrides, is_rank_zero, read_summary, stage_key, write_summary
from handpose.utils.io import atomic_write_json, atomic_write_text
from handpose.errors import USER_ERROR_EXIT, ConfigError, HandposeError
from handpose.oracle import convention_oracle
from handpose.utils.config import check_accelerator, check_hand_model, register_resolvers
from handpose.utils.schema import validate_train_config

log = logging.getLogger("handpose.train")
register_resolvers()



def _instantiate_group(group: DictConfig | None) -> dict[str, Any]:
    return {k: hydra.utils.instantiate(c, _convert_="all") for k, c in (group or {}).items() if c and "_target_" in c}


def _mean_pose_baseline(datamodule: Any) -> float | None:
    """Test EPE (root-relative, mm) of always predicting the training set's mean root-relative right-hand pose."""
    from handpose.metrics import evaluate

    train = getattr(datamodule.datasets.get("train"), "records", None)
    test = getattr(datamodule.datasets.get("test"), "records", None)
    if not train or not test or train[0].joints3d is None or test[0].joints3d is None:
        return None

    def rel(records: list) -> np.ndarray:  # float32, as the labels (a float32 difference, rounded once either way)
        return np.stack([r.root_relative_right() for r in records]).astype(np.float32)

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
    check_accelerator(cfg)  # and a GPU run on a machine without one
    validate_train_config(cfg)  # types, ranges, choices and unknown keys, each named by its dotted key
    keep = cfg.get("keep_checkpoints", "selected")
    out_dir = Path(cfg.paths.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    resuming = bool(cfg.get("resume"))
    previous = read_summary(out_dir) if resuming and (out_dir / "summary.json").is_file() else None
    summary: dict[str, Any] = {
        "status": "running",
        "task_name": str(cfg.task_name),
        "overrides": command_line_overrides(),
        "seed": int(cfg.seed),
        "data": str(cfg.data.name),
        # the synthetic data's label convention (annotated keypoints or the hand model's joints; None elsewhere):
        # what the fidelity table of `python -m handpose.report` pairs runs by
        "labels": OmegaConf.select(cfg, "data.reader_options.labels", default=None),
        "stages": [],
        "extra_tests": {},
        "mean_pose_baseline_test_epe": None,
        "output_dir": str(out_dir),
    }
    done: dict[str, dict[str, Any]] = {}
    if previous is not None:
        # the killed run's own record: its finished stages stay as they are, the rest is done now
        summary.update({k: previous[k] for k in ("overrides", "extra_tests", "mean_pose_baseline_test_epe") if k in previous})
        summary["resumed"] = [*previous.get("resumed", []), time.strftime("%Y-%m-%dT%H:%M:%S")]
        done = {r["stage"]: r for r in previous.get("stages", [])}
    write_summary(out_dir, summary)

    datamodule = hydra.utils.instantiate(cfg.data, _convert_="all")
    extra_data = {n: hydra.utils.instantiate(c, _convert_="all") for n, c in (cfg.get("test_data") or {}).items()}
    store = StageStore(Path(cfg.paths.log_dir) / ".stage_index") if cfg.get("reuse_stages") else None
    init_from, parent_key = cfg.init_from, None
    for name in cfg.stages:
        # Every stage starts from the run's seed, so its result does not depend on whether the stages before it were
        # trained in this process, reused or resumed.
        L.seed_everything(cfg.seed, workers=True, verbose=False)
        key = stage_key(cfg, name, parent_key, init_from) if store else None
        stage_dir = out_dir / name
        if name in done:  # finished before the run was killed
            log.info("stage %s: finished before the interruption (%s)", name, done[name]["checkpoint"])
            summary["stages"].append(done[name])
            if getattr(hydra.utils.get_class(cfg.stage[name].module._target_), "initialises_next_stage", True):
                init_from, parent_key = done[name]["checkpoint"] or init_from, key
            continue
        found = store.find(key) if store else None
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
                trainer.test(module, datamodule=extra, ckpt_path=row["checkpoint"] or None, weights_only=True,
                             verbose=bool(cfg.get("verbose")))  # fmt: skip
                results = module.test_results
                atomic_write_json(stage_dir / f"test_results_{data_name}.json", results)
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
    """Fit one stage, keep its checkpoints by ``keep_checkpoints`` and test the selected one.

    Resumable at every point (``resume=RUN``): a stage killed while fitting continues from its ``last.ckpt`` (the full
    training state after its last finished epoch, generator states included); one killed after fitting
    (``fit_done.json`` written) goes straight on to its checkpoint clean-up and test.
    """
    stage_cfg = cfg.stage[name]
    select = stage_cfg.get("select", "best")
    verbose = bool(cfg.get("verbose"))
    started = time.time()
    module = hydra.utils.instantiate(stage_cfg.module, _convert_="all")
    ckpt_dir = stage_dir / "checkpoints"
    last = ckpt_dir / "last.ckpt"
    fit_done = _read_json(stage_dir / FIT_DONE) if cfg.get("resume") else None
    counted_from = started  # the start of this process's part not yet in fit_done["minutes"]
    if fit_done is None:
        resume_ckpt = str(last) if cfg.get("resume") and _is_training_state(last) else None
        if resume_ckpt is None and init_from:
            module.load_weights_from(str(init_from))
        trainer, best_cb, loggers = _fit_trainer(cfg, name, module, stage_dir, resume_ckpt)
        log.info("stage %s: %s%s", name, getattr(module, "description", None) or module.prior.hand_model.description,
                 f" (resumed from {resume_ckpt})" if resume_ckpt else "")  # fmt: skip
        history = _set_metrics_aside(stage_dir, resume_ckpt) if resume_ckpt else None
        trainer.fit(module, datamodule=datamodule, ckpt_path=resume_ckpt)
        before_resume = _fit_seconds_before_resume(trainer)
        if history is not None:
            _merge_metrics(history, stage_dir)
        best = best_cb.best_model_path if best_cb is not None else ""
        best_score = float(best_cb.best_model_score) if best_cb is not None and best_cb.best_model_score is not None else None
        if select == "last" or not best:
            # The weights after the final optimiser step, whatever the callbacks last wrote (a step budget can end
            # after the last validation); where ModelCheckpoint keeps its last.ckpt.
            if last.is_symlink() and trainer.is_global_zero:  # ModelCheckpoint(save_last="link"): never write through
                last.unlink()
            trainer.save_checkpoint(last, weights_only=keep == "selected")
            chosen = str(last)
        else:
            chosen = best
        _finish_wandb(loggers)
        fit_done = {"best": best, "best_val_epe": best_score, "checkpoint": chosen,
                    # the stage's minutes so far: this process's and the fit's before an interruption
                    "minutes": (time.time() - started + before_resume) / 60.0,
                    "minutes_before_resume": before_resume / 60.0}  # fmt: skip
        counted_from = time.time()
        if trainer.is_global_zero:
            atomic_write_json(stage_dir / FIT_DONE, fit_done)
    else:
        log.info("stage %s: fitted before the interruption; testing %s", name, fit_done["checkpoint"])
    best, chosen = fit_done["best"], fit_done["checkpoint"]
    if keep == "selected" and is_rank_zero():
        # Nothing twice: the selected weights stay (the next stage's initialisation, evaluation, export); the
        # optimiser state in last.ckpt is only needed to resume a stage that has not finished.
        for path in (Path(best) if best else None, last):
            if path is not None and str(path) != chosen and path.exists():
                path.unlink()
    row: dict[str, Any] = {"stage": name, "best_val_epe": fit_done["best_val_epe"], "select": select, "checkpoint": chosen}
    if fit_done.get("minutes_before_resume"):
        row["minutes_before_resume"] = fit_done["minutes_before_resume"]
    if cfg.test:
        tester = _test_trainer(cfg, name, stage_dir)
        tester.test(module, datamodule=datamodule, ckpt_path=chosen or None, weights_only=True, verbose=verbose)
        results = module.test_results
        atomic_write_json(stage_dir / "test_results.json", results)
        row.update(_test_row(results, module.headline))
        if name == "prior":  # on the synthetic control labels: what an exact correction of the convention reaches
            row.update(convention_oracle(module, datamodule, precision=str(tester.precision)) or {})
    _write_eval_config(cfg, module, stage_dir, chosen)
    # Wall minutes of the stage from its start, interruptions left out: the fit's (the part before a resume from
    # the checkpoint's Timer state) plus its test and evaluation config in this process.
    row["minutes"] = fit_done.get("minutes", 0.0) + (time.time() - counted_from) / 60.0
    return row, module


def _fit_seconds_before_resume(trainer: Any) -> float:
    """Seconds the stage's fit had run before the interruption it was resumed from (0 for a fit in one piece):
    Lightning's ``Timer`` keeps its elapsed training time in the checkpoint and adds it when it is restored."""
    timer = next((cb for cb in trainer.callbacks if isinstance(cb, L.pytorch.callbacks.Timer)), None)
    if timer is None or timer.start_time("train") is None or timer.end_time("train") is None:
        return 0.0
    return max(0.0, timer.time_elapsed("train") - (timer.end_time("train") - timer.start_time("train")))


#: Written when a stage's fit has finished (its selected checkpoint, best score): a resumed run does not fit it again.
FIT_DONE = "fit_done.json"


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def _is_training_state(path: Path) -> bool:
    """Whether ``path`` is a full Lightning checkpoint (loops and optimisers: resumable), not weights only."""
    if not path.is_file():
        return False
    import torch

    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as e:  # AtomicCheckpointIO never leaves half a file: this one was written another way
        log.warning("%s is unreadable (%s: %s); the stage starts over", path, type(e).__name__, e)
        return False
    return "optimizer_states" in ckpt and "loops" in ckpt


def _fit_trainer(cfg: DictConfig, name: str, module: Any, stage_dir: Path, resume_ckpt: str | None) -> tuple[Any, Any, list[Any]]:
    """The stage's trainer with its callbacks (checkpoints in ``stage_dir/checkpoints``) and loggers."""
    from handpose.callbacks import AtomicCheckpointIO, EpochLine, RNGState

    stage_cfg = cfg.stage[name]
    verbose = bool(cfg.get("verbose"))
    callbacks = _instantiate_group(cfg.callbacks)
    loggers = []
    for lg_cfg in (cfg.logger or {}).values():
        if lg_cfg and "_target_" in lg_cfg:
            overrides: dict[str, Any] = {"save_dir": str(stage_dir)}
            if "CSVLogger" in lg_cfg._target_:
                overrides["version"] = 0  # one history per stage, continued by a resumed run
            if "WandbLogger" in lg_cfg._target_:
                overrides["name"] = f"{name}-{stage_dir.parent.name}"
                if not verbose:
                    overrides["settings"] = _quiet_wandb_settings()
            loggers.append(hydra.utils.instantiate(lg_cfg, **overrides, _convert_="all"))
    if not loggers:
        callbacks.pop("lr_monitor", None)  # LearningRateMonitor needs a logger (logger=none)
    if not verbose:
        callbacks.pop("progress_bar", None)
    best_cb = callbacks.get("model_checkpoint")
    for cb in callbacks.values():
        if isinstance(cb, L.pytorch.callbacks.ModelCheckpoint):
            cb.dirpath = str(stage_dir / "checkpoints")
    if best_cb is not None:
        best_cb.monitor = stage_cfg.monitor
    trainer_cfg = _stage_trainer_cfg(cfg, name)
    if stage_cfg.get("max_batches"):
        # global_step counts optimiser steps; a stage with several optimisers takes more than one per batch.
        per_batch = getattr(module, "optimizer_steps_per_batch", lambda *_: 1)(module.hparams.get("n_critic", 1))
        trainer_cfg.max_steps = int(stage_cfg.max_batches) * per_batch
        trainer_cfg.max_epochs = -1
    if not verbose:
        trainer_cfg.enable_progress_bar = False
        trainer_cfg.enable_model_summary = False
    # A Timer keeps the fit's elapsed time in the checkpoint, so a resumed stage reports all of it (trainer.max_time
    # makes Lightning add its own, which does the same; two would clash).
    timer = [] if trainer_cfg.get("max_time") else [L.pytorch.callbacks.Timer(verbose=False)]
    if profiler := _profile_into(trainer_cfg, stage_dir):
        log.info("stage %s: %s profiler, reports in %s", name, profiler, stage_dir / "{fit,test}-profile.txt")
    trainer = hydra.utils.instantiate(
        trainer_cfg, callbacks=[EpochLine(name), RNGState(), *timer, *callbacks.values()], logger=loggers or False,
        default_root_dir=str(stage_dir), plugins=[AtomicCheckpointIO()], _convert_="all",
    )  # fmt: skip
    return trainer, best_cb, loggers


def _quiet_wandb_settings() -> Any:
    import wandb

    return wandb.Settings(silent=True, disable_git=True, console="off")


def _set_metrics_aside(stage_dir: Path, resume_ckpt: str) -> Path | None:
    """Before a resumed fit (CSVLogger would delete it): move the stage's ``metrics.csv`` aside, keeping the rows of
    the epochs the checkpoint holds (a killed epoch's rows are logged again by the resumed one)."""
    import csv

    import torch

    metrics = stage_dir / "csv" / "version_0" / "metrics.csv"
    if not metrics.is_file():
        return None
    epoch = int(torch.load(resume_ckpt, map_location="cpu", weights_only=True, mmap=True)["epoch"])
    with metrics.open(newline="") as fh:
        reader = csv.DictReader(fh)
        fields, rows = list(reader.fieldnames or []), list(reader)
    kept = [r for r in rows if not r.get("epoch") or float(r["epoch"]) <= epoch]
    aside = metrics.with_name("metrics.before_resume.csv")
    _write_csv(aside, fields, kept)
    metrics.unlink()
    return aside


def _merge_metrics(aside: Path, stage_dir: Path) -> None:
    """One ``metrics.csv`` again: the rows before the interruption, then the resumed fit's."""
    import csv

    metrics = aside.with_name("metrics.csv")
    parts = []
    for path in (aside, metrics):
        if path.is_file():
            with path.open(newline="") as fh:
                reader = csv.DictReader(fh)
                parts.append((list(reader.fieldnames or []), list(reader)))
    fields = sorted({f for fs, _ in parts for f in fs})
    _write_csv(metrics, fields, [r for _, rows in parts for r in rows])
    aside.unlink()


def _write_csv(path: Path, fields: list[str], rows: list[dict[str, Any]]) -> None:
    import csv
    import io

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fields)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(path, buf.getvalue())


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
            atomic_write_text(stage_dir / "test_results.json", results_file.read_text())
    atomic_write_json(stage_dir / "reused_from.json", {"stage_dir": str(source), "checkpoint": row["checkpoint"]})
    _write_eval_config(cfg, module, stage_dir, row["checkpoint"])
    log.info("stage %s: reused from %s (same settings and code; reuse_stages=false retrains)", name, source)
    return row, module


def _stage_trainer_cfg(cfg: DictConfig, name: str) -> DictConfig:
    """The trainer config of stage ``name``: ``trainer`` with the stage's own ``stage.<name>.trainer`` merged on."""
    return OmegaConf.merge(OmegaConf.to_container(cfg.trainer), cfg.stage[name].get("trainer") or {})


_PROFILERS = {"simple": "SimpleProfiler", "advanced": "AdvancedProfiler", "pytorch": "PyTorchProfiler"}


def _profile_into(trainer_cfg: DictConfig, stage_dir: Path) -> str | None:
    """``trainer.profiler=simple`` (or ``advanced``, ``pytorch``): Lightning's profiler of that name, its report
    written into the stage folder (``<stage>/fit-profile.txt``, ``<stage>/test-profile.txt``: the time of every
    hook, ``training_step``, ``backward``, ``optimizer_step`` and the loader's ``train_dataloader_next`` among them)
    instead of to the log, which the entry point keeps quiet. A profiler given as a ``_target_`` is left as it is.
    Returns the profiler's name when one was set up here."""
    name = trainer_cfg.get("profiler")
    if not (isinstance(name, str) and name in _PROFILERS):
        return None
    trainer_cfg.profiler = {"_target_": f"lightning.pytorch.profilers.{_PROFILERS[name]}", "dirpath": str(stage_dir),
                            "filename": "profile"}  # fmt: skip
    return name


def _test_trainer(cfg: DictConfig, name: str, stage_dir: Path) -> Any:
    """A trainer for testing only (no loggers, no callbacks) with the stage's device and precision settings."""
    trainer_cfg = _stage_trainer_cfg(cfg, name)
    if not cfg.get("verbose"):
        trainer_cfg.enable_progress_bar = False
        trainer_cfg.enable_model_summary = False
    _profile_into(trainer_cfg, stage_dir)
    return hydra.utils.instantiate(trainer_cfg, logger=False, callbacks=[], default_root_dir=str(stage_dir), _convert_="all")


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
    atomic_write_text(stage_dir / "eval.yaml", text)


def _finish_wandb(loggers: list[Any]) -> None:
    # One wandb run per stage: close it so the next stage (or the next multirun job) opens its own.
    if any(type(lg).__name__ == "WandbLogger" for lg in loggers):
        import wandb

        wandb.finish()


#: Short column names of the summary table's protocols (the console table fits 100 columns; summary.json has all).
SHORT = {"root_relative": "root-rel", "root_scale": "scaled", "procrustes": "PA", "pixel2d": "2D px", "tips": "tips"}


def stage_table(summary: dict[str, Any]) -> tuple[str, list[str], list[list[str]]]:
    """``summary.json``'s stage rows as ``(title, header, rows)`` of formatted cells: what a run prints at its end
    and what :func:`stage_table_markdown` writes (test EPE in mm, 2D protocols in px; AUC; minutes)."""
    protocols = sorted({p for r in summary["stages"] for p in r.get("protocols", {})})
    headline = next((r.get("protocol") for r in summary["stages"] if r.get("protocol")), None)
    others = [p for p in protocols if p != headline]
    header = ["stage", "val", "test", "AUC", "prior", *[SHORT.get(p, p) for p in others], "min"]

    def fmt(x: Any, digits: int = 2) -> str:
        return "-" if x is None else f"{x:.{digits}f}"

    rows = [
        [r["stage"], fmt(r["best_val_epe"]), fmt(r.get("test_epe")), fmt(r.get("test_auc"), 3), fmt(r.get("test_epe_prior")),
         *[fmt(r.get("protocols", {}).get(p)) for p in others], fmt(r["minutes"], 1)]
        for r in summary["stages"]
    ]  # fmt: skip
    if summary.get("mean_pose_baseline_test_epe") is not None:
        rows.append(["mean pose", "-", fmt(summary["mean_pose_baseline_test_epe"]), *["-"] * (len(others) + 3)])
    return f"test EPE per stage (mm; 2D in px) - headline: {headline}", header, rows


#: What the columns of :func:`stage_table` are, printed under it.
STAGE_TABLE_LEGEND = "val: best validation EPE; prior: the stage's own prior; mean pose: always the training mean"


def stage_table_markdown(summary: dict[str, Any]) -> str:
    """:func:`stage_table` as a Markdown table, its title and legend around it."""
    title, header, rows = stage_table(summary)
    lines = [f"**{title}**", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join([*lines, "", STAGE_TABLE_LEGEND])


def _print_summary(summary: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    title, header, rows = stage_table(summary)
    table = Table(title=title, title_justify="left")
    for col in header:
        table.add_column(col, justify="right")
    for row in rows:
        table.add_row(*row)
    Console(width=100).print(table)
    print(STAGE_TABLE_LEGEND)
    print(f"run folder: {summary['output_dir']} (every number in summary.json)")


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
        atomic_write_text(out_dir / "error.txt", "".join(traceback.format_exception(error)))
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


def resume_config(cfg: DictConfig) -> DictConfig:
    """``resume=RUN``: the killed run's own composed config (``RUN/.hydra/config.yaml``), writing into ``RUN``.

    Raises:
        ConfigError: ``RUN`` is not a run folder, or other overrides were given (a resumed run keeps its settings).
    """
    run_dir = Path(str(cfg.resume)).expanduser().resolve()
    saved_file = run_dir / ".hydra" / "config.yaml"
    if not saved_file.is_file():
        raise ConfigError(
            f"resume={cfg.resume!r}: {saved_file} does not exist; resume takes the folder of a run of python -m "
            "handpose.train (the one holding summary.json and .hydra/, e.g. outputs/train/runs/<time>)"
        )
    extra = [o for o in command_line_overrides() if o.partition("=")[0].lstrip("+~") not in ("resume", "verbose")]
    if extra:
        raise ConfigError(
            f"resume={cfg.resume!r} continues that run with its own settings; drop the other overrides {extra} (to "
            f"change settings, start a new run, e.g. with init_from=<a stage's checkpoint>)"
        )
    saved = OmegaConf.load(saved_file)
    previous = _read_json(run_dir / "summary.json") or {}
    with open_dict(saved):
        saved.paths.output_dir = str(run_dir)
        saved.task_name = previous.get("task_name") or run_dir.parent.parent.name
        saved.resume = str(run_dir)
        saved.verbose = bool(cfg.get("verbose"))
        saved.pop("resume_from", None)
    return saved


def _drop_unused_run_dir(cfg: DictConfig) -> None:
    """A command refused before it ran: remove the run folder Hydra made for it, but only while it holds nothing but
    Hydra's own files of this command (``.hydra/`` and an empty ``train.log``) — never a folder with a run in it, and
    never the folder ``resume=`` names."""
    from omegaconf.errors import OmegaConfBaseException

    try:
        run_dir = Path(str(cfg.paths.output_dir))
    except (OmegaConfBaseException, ValueError):  # no Hydra runtime (a composed config): nothing was made
        return
    if cfg.get("resume") and run_dir.resolve() == Path(str(cfg.resume)).expanduser().resolve():
        return
    log_file = run_dir / "train.log"
    if (run_dir.is_dir() and {p.name for p in run_dir.iterdir()} <= {".hydra", "train.log"}
            and (not log_file.exists() or log_file.stat().st_size == 0)):  # fmt: skip
        import shutil

        shutil.rmtree(run_dir, ignore_errors=True)


def _user_error(error: BaseException) -> HandposeError | None:
    """The :class:`HandposeError` behind ``error`` (Hydra's ``instantiate`` and Lightning wrap what they call)."""
    seen: set[int] = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, HandposeError):
            return error
        seen.add(id(error))
        error = error.__cause__ or error.__context__  # type: ignore[assignment]
    return None


def _interrupted_here(cfg: DictConfig) -> bool:
    """Whether the run folder already holds an unfinished run launched with the same overrides."""
    previous = _read_json(Path(cfg.paths.output_dir) / "summary.json")
    return bool(previous) and previous.get("status") != "completed" and previous.get("overrides") == command_line_overrides()


def configure_console(verbose: bool) -> None:
    """Quiet by default: Lightning's info lines (devices, tips) and known-harmless warnings are dropped; other
    warnings go through logging (console and ``train.log``) once. ``verbose=true`` keeps everything."""
    import warnings

    if verbose:
        return
    for name in ("lightning.pytorch", "lightning.fabric"):
        logging.getLogger(name).setLevel(logging.WARNING)
    from lightning.pytorch.utilities.warnings import PossibleUserWarning

    warnings.filterwarnings("ignore", category=PossibleUserWarning)
    for message in (
        r".*Experiment logs directory .* exists and is not empty.*",  # a resumed stage continues its own history
        r".*Checkpoint directory .* exists and is not empty.*",
        r".*could not find the monitored key.*",  # a step budget that ends between validations
        r".*is deprecated.*",
    ):
        warnings.filterwarnings("ignore", message=message)
    logging.captureWarnings(True)
    os.environ.setdefault("WANDB_SILENT", "true")


@hydra.main(version_base="1.3", config_path="../../conf", config_name="train")
def main(cfg: DictConfig) -> float | None:
    """Run (or ``resume=RUN`` a killed run), and return the last stage's best ``val/epe`` (a sweeper's objective).

    A failing job is recorded in its ``summary.json`` (``status: failed``, ``error``) and ``error.txt``. A problem
    with the input (:class:`~handpose.errors.HandposeError`: a config value, a dataset, a file) prints
    ``error: <message>`` alone and exits with status 2; a crash prints its one-line reason and where the traceback
    is, exit status 1 (``verbose=true`` or ``HANDPOSE_VERBOSE=1``: the traceback itself). In a basic-sweeper
    multirun (a grid) a failed job returns NaN so the remaining jobs run; under other sweepers the error propagates
    — Optuna marks the trial failed and goes on until failures exceed ``hydra.sweeper.max_failure_rate``.
    """
    verbose = bool(cfg.get("verbose")) or os.environ.get("HANDPOSE_VERBOSE") == "1"
    configure_console(verbose)
    sweeper = _sweeper_target()
    if cfg.get("resume"):
        try:
            if sweeper is not None:
                raise ConfigError("resume=RUN continues one run; it cannot be part of a multirun (-m)")
            cfg = resume_config(cfg)
        except ConfigError as e:  # a wrong resume command: the run itself is left as it is
            _drop_unused_run_dir(cfg)
            if verbose:
                raise
            print(f"error: {e}", file=sys.stderr)
            sys.exit(USER_ERROR_EXIT)
    elif _interrupted_here(cfg):
        # the same command again in the same folder (a SLURM requeue, or hydra.run.dir=<that run>): continue it
        log.info("%s holds an interrupted run of this command: continuing it", cfg.paths.output_dir)
        with open_dict(cfg):
            cfg.resume = str(cfg.paths.output_dir)
    try:
        summary = run(cfg)
    except Exception as e:
        record_failure(cfg, e)
        if sweeper is not None and sweeper.endswith("BasicSweeper"):
            log.error("job failed (%s: %s); recorded in %s/summary.json, the sweep goes on", type(e).__name__, e,
                      cfg.paths.output_dir)  # fmt: skip
            return float("nan")
        if sweeper is not None or verbose:
            raise
        user_error = _user_error(e)
        if user_error is not None:
            print(f"error: {user_error}", file=sys.stderr)
            sys.exit(USER_ERROR_EXIT)
        print(f"error: {type(e).__name__}: {e}\n(traceback in {Path(cfg.paths.output_dir) / 'error.txt'}; verbose=true "
              f"prints it; if the cause was transient: python -m handpose.train resume={cfg.paths.output_dir})", file=sys.stderr)  # fmt: skip
        sys.exit(1)
    last = summary["stages"][-1] if summary["stages"] else {}
    return last.get("best_val_epe")


if __name__ == "__main__":
    main()
