"""One LightningModule per training stage over a shared base."""

from handpose.stages.base import HandPoseStage
from handpose.stages.adversarial import AdversarialStage
from handpose.stages.direct import DirectRegressionStage
from handpose.stages.generator import GeneratorStage
from handpose.stages.prior import PriorStage

import os
from typing import Any

from handpose.errors import InputFileError

STAGES = {
    "prior": PriorStage, "generator": GeneratorStage, "adversarial": AdversarialStage, "direct": DirectRegressionStage,
}  # fmt: skip


class CheckpointError(InputFileError):
    """A checkpoint the user pointed to is unreadable or not a handpose stage checkpoint."""


class MissingCheckpointError(CheckpointError, FileNotFoundError):
    """The checkpoint file does not exist (also a ``FileNotFoundError``)."""


def stage_name(cls: type[HandPoseStage]) -> str:
    """The key of ``cls`` in :data:`STAGES` (``PriorStage`` → ``"prior"``)."""
    return next((name for name, c in STAGES.items() if c is cls), cls.__name__)


def stage_class_for(hparams: dict[str, Any], recorded: str | None = None) -> type[HandPoseStage]:
    """The stage class of a checkpoint: the name it recorded (``checkpoint["handpose_stage"]``, a key of
    :data:`STAGES` or a class name), else inferred from its ``hyper_parameters`` (the adversarial stage has
    ``deformation`` too, so ``critic`` is checked first; only the direct-regression control has a top-level
    ``coord_scale_mm``). The same inference applies to the ``model`` section of a run's ``eval.yaml``."""
    if recorded in STAGES:
        return STAGES[recorded]
    by_class = {cls.__name__: cls for cls in STAGES.values()}
    if recorded in by_class:
        return by_class[recorded]
    if "coord_scale_mm" in hparams:
        return STAGES["direct"]
    if "critic" in hparams:
        return STAGES["adversarial"]
    if "deformation" in hparams:
        return STAGES["generator"]
    return STAGES["prior"]


def read_checkpoint(path: str, option: str = "--ckpt_path") -> tuple[type[HandPoseStage], dict[str, Any]]:
    """The stage class that wrote the Lightning checkpoint ``path`` and its hyper-parameters (one CPU
    ``weights_only`` load). ``option`` names the command-line option in the messages. Raises
    :class:`MissingCheckpointError` for a missing file and :class:`CheckpointError` for a file that is not a
    handpose stage checkpoint."""
    import torch

    hint = "pass a stage checkpoint of a training run, e.g. RUN/prior/checkpoints/best.ckpt"
    if not os.path.isfile(path):
        raise MissingCheckpointError(f"{option} {path!r} does not exist; {hint}")
    with open(path, "rb") as fh:
        magic = fh.read(4)
    if magic[:2] != b"PK" and magic[:1] != b"\x80":  # torch.save writes a zip archive (a pickle before PyTorch 1.6)
        raise CheckpointError(
            f"{option} {path!r} is not a PyTorch checkpoint file (neither a zip archive nor a pickle); {hint}"
        )
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - pickle, zip and torch errors alike mean: not a readable checkpoint
        text = str(exc)
        if "Weights only load failed" in text:
            detail = text.split("WeightsUnpickler error:", 1)[-1].strip().split("\n")[0].split(". ")[0]
            why = f"it holds more than tensors and plain values ({detail}), which handpose checkpoints never do"
        else:
            why = (text.strip().splitlines() or [type(exc).__name__])[0].split(". ")[0]
            why = f"{why}; the file is probably truncated or corrupt"
        raise CheckpointError(f"{option} {path!r} could not be loaded with weights_only=True: {why}; {hint}") from exc
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise CheckpointError(f"{option} {path!r} is not a Lightning checkpoint (it has no 'state_dict'); {hint}")
    hparams = dict(ckpt.get("hyper_parameters") or {})
    recorded = ckpt.get("handpose_stage")
    known = set(STAGES) | {cls.__name__ for cls in STAGES.values()}
    if recorded is not None and recorded not in known:
        raise CheckpointError(f"{option} {path!r} records stage {recorded!r}, not one of {sorted(STAGES)}; {hint}")
    if recorded is None and "backbone" not in hparams:
        raise CheckpointError(
            f"{option} {path!r} is a Lightning checkpoint but not of a handpose stage (no 'handpose_stage' and no "
            f"stage hyper-parameters); {hint}"
        )
    return stage_class_for(hparams, recorded), hparams


__all__ = [
    "HandPoseStage", "PriorStage", "GeneratorStage", "AdversarialStage", "DirectRegressionStage",
    "STAGES", "stage_class_for", "stage_name", "read_checkpoint", "CheckpointError", "MissingCheckpointError",
]  # fmt: skip
