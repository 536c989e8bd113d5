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


def _root_relative_right(record: Any) -> np.ndarray:
    """A record's 3D labels as an un-augmented sample holds them: mirrored for a left hand, minus the root."""
    j = record.joints3d.astype(np.float64)
    if record.is_left:
        j[:, 0] *= -1.0
    return j - j[ROOT]


def _synthetic_options(datamodule: Any) -> dict[str, Any] | None:
    hp = datamodule.hparams
    if hp.name != "synthetic" or (hp.reader_options or {}).get("labels") != "model":
        return None
    return dict(hp.reader_options or {})


@torch.no_grad()
def convention_oracle(module: Any, datamodule: Any, batch_size: int = 100) -> dict[str, float] | None:
    """The oracle's test EPE for a stage-I ``module`` trained on the synthetic control labels, else None.

    Returns :func:`oracle_epes` of the prior's hands on the test split, or None where the run is not on the
    synthetic control labels, or where the prior's hand model is not the embedded one on whose skin the
    convention's knuckle vertices are chosen.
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
    was_training = module.training
    module.eval()
    joints, vertices, betas = [], [], []
    try:
        for start in range(0, len(dataset), batch_size):
            indices = list(range(start, min(start + batch_size, len(dataset))))
            batch = torch.utils.data.default_collate(dataset.samples(indices, [None] * len(indices)))
            out = module.prior(module._image({"image": batch["image"].to(module.device)}))
            joints.append(out.joints3d.double().cpu().numpy())
            vertices.append(out.vertices.double().cpu().numpy())
            betas.append(out.betas.double().cpu().numpy())
    finally:
        module.train(was_training)
    return oracle_epes(np.concatenate(joints), np.concatenate(vertices), np.concatenate(betas), control, annotated,
                       convention_of(options))  # fmt: skip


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
    model = np.stack([_root_relative_right(r) for r in control])
    target = np.stack([_root_relative_right(r) for r in annotated])
    hands = annotate_hands(joints, vertices, betas, convention)
    valid = np.ones(joints.shape[:2], dtype=bool)
    return {
        "convention_oracle_test_epe": float(evaluate(hands, target, valid, "root_relative")["epe_mean"]),
        "convention_oracle_prior_epe": float(evaluate(joints, model, valid, "root_relative")["epe_mean"]),
    }
