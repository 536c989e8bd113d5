"""The convention oracle: what an exact correction of the annotation convention reaches from a control prior.

The embedded benchmark's fidelity targets compare stage I trained on the annotated keypoints with stage I trained on
the hand model's own joints (the control) and call the difference of their test EPEs the *gap the convention opens*.
That difference is not all something a refinement of the prior's output could remove. The annotated wrist lies
``wrist_proximal_mm`` beyond the model's (:mod:`handpose.data.annotation`), so root-relative annotated keypoints lie
farther from their root (on the default test split 115.8 against 104.7 mm on average): the same error in a hand's
orientation, the largest part of a weak prior's error, moves them farther. Part of the gap is that longer lever
arm, a property of the labels, not a bias in any network's output.

The oracle measures the removable part. It applies the convention *exactly* to the control prior's own hand
(:func:`annotate_hands` on the prior's joints, vertices and shape) and takes that hand's test EPE against the
annotated keypoints of the same images. A correction that knew the convention perfectly would reach it; the
annotated run's stage I minus this EPE is the part of the gap a refinement can remove, this EPE minus the control's
own stage-I EPE the part it cannot.

``python -m handpose.train data.reader_options.labels=model`` records it in the prior stage's row of
``summary.json`` (``convention_oracle_test_epe``); the fidelity report (``python -m handpose.report``) uses it.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import torch

from handpose.data.annotation import AnnotationConvention, annotate
from handpose.data.synthetic import SyntheticConfig
from handpose.hand.skeleton import ROOT
from handpose.utils.hardware import autocast_for

log = logging.getLogger(__name__)


def annotate_hands(
    joints: np.ndarray, vertices: np.ndarray, betas: np.ndarray, convention: AnnotationConvention
) -> np.ndarray:
    """``(B, 21, 3)`` annotated keypoints of ``B`` hands, root-relative to the annotated wrist (mm, float64).

    ``joints`` (B, 21, 3) and ``vertices`` (B, V, 3) in mm in any one frame per hand (rigid, or mirrored: every
    offset of the convention is built from the hand's own points and commutes with a reflection); ``betas`` (B, 10).
    """
    out = np.stack([annotate(j, v, b, convention) for j, v, b in zip(joints, vertices, betas)])
    return out - out[:, ROOT : ROOT + 1]


def _synthetic_options(datamodule: Any) -> dict[str, Any] | None:
    hp = datamodule.hparams
    if hp.name != "synthetic" or (hp.reader_options or {}).get("labels") != "model":
        return None
    return dict(hp.reader_options or {})


@torch.no_grad()
def convention_oracle(
    module: Any, datamodule: Any, batch_size: int = 100, precision: str = "32-true"
) -> dict[str, float] | None:
    """The oracle's test EPE for a stage-I ``module`` trained on the synthetic control labels, else None.

    Returns :func:`oracle_epes` of the prior's hands on the test split, or None where the run is not on the
    synthetic control labels, or where the prior's hand model is not the embedded one on whose skin the
    convention's knuckle vertices are chosen. ``precision`` (a Lightning precision) is the one the stage was tested
    in: the prior's hands are computed under the same autocast, so that they are the hands the test measured
    (under ``bf16-mixed`` they differ from fp32 ones: by 0.16 mm of EPE for an untrained smoke-size prior, by
    4e-4 mm for the trained default's).
    """
    from handpose.data.datamodule import HandDataset

    options = _synthetic_options(datamodule)
    if options is None:
        return None
    if not module.prior.hand_model.description.startswith("embedded "):
        log.info(
            "convention oracle: skipped, the prior's hand model is not the embedded one the convention is built on"
        )
        return None
    hp = datamodule.hparams
    where = f"the data.test_split key set to {hp.test_split!r}"
    control = datamodule._read(hp.name, hp.root, hp.test_split, options, where)
    annotated = datamodule._read(hp.name, hp.root, hp.test_split, {**options, "labels": "annotated"}, where)
    dataset = HandDataset(control, datamodule._builder(False), False)
    out = {k: v.double().numpy() for k, v in prior_outputs(module, dataset, batch_size, precision).items()}
    return oracle_epes(out["joints3d"], out["vertices"], out["betas"], control, annotated, convention_of(options))


@torch.no_grad()
def prior_outputs(module: Any, dataset: Any, batch_size: int = 100, precision: str = "32-true") -> dict[str, torch.Tensor]:
    """A stage module's prior on every un-augmented sample of ``dataset`` (a ``HandDataset``), in eval mode (the
    module's mode is restored) and under the autocast of ``precision``
    (:func:`handpose.utils.hardware.autocast_for`): ``features`` (B, F),
    ``joints3d`` (B, 21, 3), ``vertices`` (B, V, 3) and ``betas`` (B, 10), float32 tensors on the CPU."""
    keys = ("features", "joints3d", "vertices", "betas")
    outputs: dict[str, list[torch.Tensor]] = {k: [] for k in keys}
    was_training = module.training
    module.eval()
    try:
        for start in range(0, len(dataset), batch_size):
            indices = list(range(start, min(start + batch_size, len(dataset))))
            batch = dataset.batch(indices, [None] * len(indices))
            with autocast_for(precision, module.device.type):
                prior = module.prior(module._image({"image": batch["image"].to(module.device)}))
            for k in keys:
                outputs[k].append(getattr(prior, k).float().cpu())
    finally:
        module.train(was_training)
    return {k: torch.cat(v) for k, v in outputs.items()}


def convention_of(reader_options: dict[str, Any]) -> AnnotationConvention:
    """The annotation convention of the synthetic data read with ``data.reader_options`` (its renderer's)."""
    fields = SyntheticConfig.__dataclass_fields__
    options = {k: tuple(v) if isinstance(v, list) else v for k, v in (reader_options or {}).items() if k in fields}
    return SyntheticConfig(**options).convention()


def oracle_epes(
    joints: np.ndarray,
    vertices: np.ndarray,
    betas: np.ndarray,
    control: list[Any],
    annotated: list[Any],
    convention: AnnotationConvention,
) -> dict[str, float]:
    """The oracle for predicted hands (``joints`` (B, 21, 3), ``vertices`` (B, V, 3), ``betas`` (B, 10), mm,
    root-relative in the frame of an un-augmented sample) of the records ``control`` (model joints) and
    ``annotated`` (the same samples' annotated keypoints).

    Returns ``convention_oracle_test_epe``, the EPE (root-relative, mm, every joint) of the hands with the
    convention applied against the annotated keypoints, and ``convention_oracle_prior_epe``, the hands' own EPE
    against the model joints (the prior stage's test EPE: a check that both are measured on the same samples).
    """
    from handpose.metrics import evaluate

    if not (len(joints) == len(vertices) == len(betas) == len(control) == len(annotated)):
        raise ValueError(
            f"oracle_epes: {len(joints)} hands for {len(control)} control and {len(annotated)} annotated records"
        )
    model = np.stack([r.root_relative_right() for r in control])
    target = np.stack([r.root_relative_right() for r in annotated])
    hands = annotate_hands(joints, vertices, betas, convention)
    valid = np.ones(joints.shape[:2], dtype=bool)
    return {
        "convention_oracle_test_epe": float(evaluate(hands, target, valid, "root_relative")["epe_mean"]),
        "convention_oracle_prior_epe": float(evaluate(joints, model, valid, "root_relative")["epe_mean"]),
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m handpose.oracle RUN [RUN ...] [--write]``: the oracle of finished control runs' stage I.

    Each RUN is a folder of ``python -m handpose.train data.reader_options.labels=model`` with its stage-I checkpoint;
    the oracle is measured on its test split as the run's data config reads it now. ``--write`` records the result
    in the prior stage's row of the run's ``summary.json`` (for runs from before the training run recorded it), so
    that ``python -m handpose.report`` splits their gap too. ``--reader-option KEY=VALUE`` measures the same prior
    on the synthetic data read with that ``data.reader_options`` value instead of the run's own, e.g.
    ``wrist_proximal_mm=10`` for a run trained with the wrist at the model's: the lever arm of one prior under
    another annotation convention (not recorded: it is not the run's setting).
    """
    import argparse
    import json
    from pathlib import Path

    import yaml
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from handpose.runs import read_summary, write_summary
    from handpose.train import _stage_trainer_cfg
    from handpose.utils.config import register_resolvers

    parser = argparse.ArgumentParser(prog="python -m handpose.oracle", description=main.__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--write", action="store_true", help="record the result in each run's summary.json")
    parser.add_argument("--reader-option", action="append", default=[], metavar="KEY=VALUE",
                        help="measure on the synthetic data read with this data.reader_options value instead of the "
                        "run's own (repeatable; a renderer or convention setting, not labels; not with --write)")  # fmt: skip
    args = parser.parse_args(argv)
    fields = sorted(set(SyntheticConfig.__dataclass_fields__) - {"hand_model"})
    options = {}
    for item in args.reader_option:
        key, sep, value = item.partition("=")
        if not sep or key not in fields:
            parser.error(f"--reader-option {item!r}: expected KEY=VALUE with KEY one of the synthetic renderer's "
                         f"settings {fields} (the labels stay the run's control labels)")  # fmt: skip
        options[key] = yaml.safe_load(value)
    if options and args.write:
        parser.error("--reader-option measures a setting other than the run's own: it is not recorded (drop --write)")
    register_resolvers()
    status = 0
    for run in args.runs:
        config = run / ".hydra" / "config.yaml"
        summary = read_summary(run) if (run / "summary.json").is_file() else None
        row = next((r for r in (summary or {}).get("stages", []) if r.get("stage") == "prior"), None)
        if not config.is_file() or row is None or not row.get("checkpoint"):
            print(f"{run}: not a finished run with stage I (needs .hydra/config.yaml and summary.json's prior row)")
            status = 2
            continue
        cfg = OmegaConf.load(config)
        if cfg.data.name != "synthetic" or OmegaConf.select(cfg, "data.reader_options.labels") != "model":
            print(f"{run}: trained on {cfg.data.name} with labels={OmegaConf.select(cfg, 'data.reader_options.labels')}; "
                  "the oracle is measured on runs of the synthetic control labels (data.reader_options.labels=model)")  # fmt: skip
            status = 2
            continue
        for key, value in options.items():
            OmegaConf.update(cfg, f"data.reader_options.{key}", value, force_add=True)
        checkpoint = Path(row["checkpoint"])
        if not checkpoint.is_file():  # a run folder moved since: the checkpoint by its place in the run
            checkpoint = run / "prior" / "checkpoints" / checkpoint.name
        module = instantiate(cfg.stage.prior.module, _convert_="all")
        module.load_weights_from(str(checkpoint))
        # the precision the run's stage I is tested in on this machine (handpose.utils.hardware resolves it)
        precision = str(_stage_trainer_cfg(cfg, "prior").precision)
        result = convention_oracle(module, instantiate(cfg.data, _convert_="all"), precision=precision)
        if result is None:
            print(f"{run}: no oracle (the prior's hand model is not the embedded one)")
            status = 2
            continue
        where = "".join(f" {k}={v}" for k, v in options.items())
        print(f"{run}:{' with data.reader_options' + where + ',' if where else ''} "
              f"stage I {result['convention_oracle_prior_epe']:.2f} mm on the model joints; with the convention "
              f"applied exactly {result['convention_oracle_test_epe']:.2f} mm on the annotated keypoints "
              f"({json.dumps(result)})")  # fmt: skip
        if args.write:
            row.update(result)
            write_summary(run, summary)
    return status


if __name__ == "__main__":
    raise SystemExit(main())
