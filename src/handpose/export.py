"""ONNX export of a trained stage: normalised crop → root-relative 3D joints (mm) and crop-pixel 2D joints.

The exported graph is the stage's ``forward`` (prior network + deformation for stages II/III; the critic is not part
of inference) behind a wrapper that returns two plain tensors::

    image    (B, 3, S, S) float32, ImageNet-normalised RGB crop (``handpose.data.sample.normalize_image``)
    joints3d (B, 21, 3)   float32, mm, root-relative (wrist = 0), crop camera frame, canonical joint order
    joints2d (B, 21, 2)   float32, px in the S × S crop (weak-perspective camera of the prior)

Map the outputs back to the original image with the sample's ``M_inv`` and ``rotation``/``is_left``
(``handpose.data.sample.to_original_image`` and ``joints3d_to_camera``), exactly as for the PyTorch model.

Exporters: the torch.export-based exporter (``dynamo=True``) is tried first. smplx's ``lbs`` walks the kinematic tree
by indexing with the ``parents`` buffer, which torch.export sees as a data-dependent graph input and refuses; the tree
is a constant of the model, so during a dynamo export it is handed to ``lbs`` as a numpy array (same values, read at
trace time). If the dynamo export still fails, the TorchScript exporter (``dynamo=False``) is used.

Command line::

    python -m handpose.export --ckpt RUN/generator/checkpoints/best.ckpt --out model.onnx [--image-size N] [--check]

A missing checkpoint, a file that is not a handpose stage checkpoint or a non-positive size stops it with one
``error: ...`` line and exit status 2 (``HANDPOSE_VERBOSE=1`` shows the traceback).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
import warnings
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from handpose.errors import ConfigError
from handpose.stages import HandPoseStage, read_checkpoint, stage_class_for  # noqa: F401 - stage_class_for re-exported
from handpose.utils.cli import run_cli

# Named explicitly: under ``python -m handpose.export`` ``__name__`` is ``"__main__"``.
log = logging.getLogger("handpose.export")

INPUT_NAMES = ("image",)
OUTPUT_NAMES = ("joints3d", "joints2d")
EXPORTERS = ("auto", "dynamo", "torchscript")


class OnnxCheckError(RuntimeError):
    """ONNX Runtime and PyTorch disagree beyond the tolerance."""


class ExportWrapper(nn.Module):
    """``(B, 3, S, S)`` normalised crop → ``(joints3d (B, 21, 3) mm, joints2d (B, 21, 2) crop px)``, in float32.

    Autocast is switched off inside so the graph is traced in float32 even when called under a bf16 autocast
    context (the training default on CPU); memory format is irrelevant to ONNX, so channels-last inputs are fine.
    """

    def __init__(self, stage: HandPoseStage) -> None:
        super().__init__()
        self.stage = stage

    def forward(self, image: Tensor) -> tuple[Tensor, Tensor]:
        with torch.autocast(device_type=image.device.type, enabled=False):
            pred = self.stage(image.float())
            return pred.joints3d.float(), pred.joints2d.float()


def _check_stage(module: nn.Module, fn: str) -> None:
    if not isinstance(module, HandPoseStage):
        raise TypeError(f"{fn}: module must be a handpose stage (HandPoseStage subclass), got {type(module).__name__}")
    wrong = sorted({str(p.dtype) for p in module.parameters() if p.dtype != torch.float32})
    if wrong:
        raise TypeError(f"{fn}: the stage has {wrong} parameters; export runs in float32, call module.float() first")


@contextlib.contextmanager
def _eval_mode(module: nn.Module) -> Iterator[None]:
    """Eval mode (BatchNorm running statistics, no dropout) for the duration; the caller's mode is restored."""
    was_training = module.training
    module.eval()
    try:
        yield
    finally:
        module.train(was_training)


@contextlib.contextmanager
def _constant_kinematic_trees(module: nn.Module) -> Iterator[None]:
    """Hand every hand-model layer's ``parents`` buffer to smplx's ``lbs`` as a numpy array, restored afterwards.

    ``lbs`` only reads ``parents.shape[0]``, ``parents[i]`` and ``parents[1:]``, which a numpy array answers at
    trace time, so torch.export records constant indices instead of failing on a data-dependent one.
    """
    swapped: list[tuple[nn.Module, dict[str, Tensor | None]]] = []
    try:
        for sub in module.modules():
            if sub._buffers.get("parents") is not None:
                original = dict(sub._buffers)
                del sub._buffers["parents"]
                object.__setattr__(sub, "parents", original["parents"].detach().cpu().numpy().copy())
                swapped.append((sub, original))
        yield
    finally:
        for sub, original in swapped:
            object.__delattr__(sub, "parents")
            sub._buffers.clear()
            sub._buffers.update(original)  # same buffers in the same order: state_dict keys are unchanged


def _export_dynamo(wrapper: nn.Module, example: Tensor, path: str, dynamic: bool, opset: int | None) -> None:
    dynamic_shapes = {"image": {0: torch.export.Dim("batch", min=1, max=65536)}} if dynamic else None
    with _constant_kinematic_trees(wrapper), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracing chatter from torch.export; failures still raise
        torch.onnx.export(
            wrapper, (example,), path, dynamo=True, input_names=list(INPUT_NAMES), output_names=list(OUTPUT_NAMES),
            dynamic_shapes=dynamic_shapes, opset_version=opset, external_data=False, verbose=False,
        )  # fmt: skip


def _export_torchscript(wrapper: nn.Module, example: Tensor, path: str, dynamic: bool, opset: int | None) -> None:
    axes = {name: {0: "batch"} for name in (*INPUT_NAMES, *OUTPUT_NAMES)} if dynamic else None
    with warnings.catch_warnings():
        # TracerWarnings come from shape checks in the model that are constant for a given input shape.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapper, (example,), path, dynamo=False, input_names=list(INPUT_NAMES), output_names=list(OUTPUT_NAMES),
            dynamic_axes=axes, opset_version=opset, do_constant_folding=True,
        )  # fmt: skip


def _add_metadata(path: str, meta: dict[str, str]) -> None:
    import onnx

    model = onnx.load(path)
    for key, value in meta.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(model, path)


def export_onnx(
    module: HandPoseStage,
    path: str,
    image_size: int,
    batch_size: int | None = None,
    opset: int | None = None,
    exporter: str = "auto",
) -> str:
    """Export ``module``'s inference graph to ONNX; returns ``path``.

    Args:
        module: a trained stage (any :class:`HandPoseStage`), float32; its train/eval mode is restored afterwards.
        path: the ``.onnx`` file to write (one self-contained file; parent folders created).
        image_size: crop side ``S`` in px of the ``(B, 3, S, S)`` input. Use the size the stage was trained on:
            the prior's camera centre (and so ``joints2d``) is fixed at that size.
        batch_size: a fixed batch size, or None for a dynamic batch dimension named ``batch``.
        opset: ONNX opset, or None for the exporter's default.
        exporter: ``"auto"`` (torch.export-based, TorchScript if that fails), ``"dynamo"`` or ``"torchscript"``.

    The exporter that produced the file is logged and stored in the model's metadata (``handpose.exporter``), next
    to the stage class, the image size and the output units.
    """
    fn = "export_onnx"
    _check_stage(module, fn)
    if exporter not in EXPORTERS:
        raise ValueError(f"{fn}: exporter must be one of {EXPORTERS}, got {exporter!r}")
    if image_size < 1 or (batch_size is not None and batch_size < 1):
        raise ValueError(f"{fn}: image_size and batch_size must be positive, got {image_size} and {batch_size}")
    trained = int(module.hparams.get("image_size", image_size))
    if trained != image_size:
        log.warning("%s: exporting at %d px but the stage was trained on %d px crops; joints2d keeps the camera "
                    "centre of %d px", fn, image_size, trained, trained)  # fmt: skip
    path = os.fspath(path)
    parent = os.path.dirname(path)
    if parent:
        os.makedirs(parent, exist_ok=True)
    device = next(module.parameters()).device
    # Batch 2 for a dynamic export: torch.export specialises a dimension of size 1.
    example = torch.randn(batch_size or 2, 3, image_size, image_size, device=device)
    wrapper = ExportWrapper(module)
    used = ""
    with _eval_mode(module), torch.no_grad():
        if exporter in ("auto", "dynamo"):
            try:
                _export_dynamo(wrapper, example, path, batch_size is None, opset)
                used = "dynamo"
            except Exception as err:  # noqa: BLE001 - any tracing failure means: try the other exporter
                if exporter == "dynamo":
                    raise
                log.warning("%s: torch.onnx.export(dynamo=True) failed (%s: %s); falling back to dynamo=False",
                            fn, type(err).__name__, str(err).splitlines()[0] if str(err) else "")  # fmt: skip
        if not used:
            _export_torchscript(wrapper, example, path, batch_size is None, opset)
            used = "torchscript"
    _add_metadata(path, {
        "handpose.stage": type(module).__name__, "handpose.exporter": used, "handpose.image_size": str(image_size),
        "handpose.outputs": "joints3d (B,21,3) mm root-relative crop camera frame; joints2d (B,21,2) crop px",
    })  # fmt: skip
    log.info("%s: wrote %s with the %s exporter", fn, path, used)
    return path


def onnx_exporter_used(path: str) -> str:
    """``"dynamo"`` or ``"torchscript"``: which exporter wrote an :func:`export_onnx` file (from its metadata)."""
    import onnx

    props = {p.key: p.value for p in onnx.load(path, load_external_data=False).metadata_props}
    if "handpose.exporter" not in props:
        raise KeyError(
            f"onnx_exporter_used: {path!r} has no 'handpose.exporter' metadata; was it written by export_onnx?"
        )
    return props["handpose.exporter"]


def check_onnx(
    module: HandPoseStage, path: str, image_size: int, batch_size: int = 2, atol: float = 1e-4, seed: int = 0
) -> float:
    """Max abs difference between ONNX Runtime (CPU) and PyTorch on a random ``(batch_size, 3, S, S)`` crop.

    Both outputs are compared (``joints3d`` in mm and ``joints2d`` in px). Raises :class:`OnnxCheckError` naming
    the file and the output when the difference exceeds ``atol``.
    """
    import onnxruntime as ort

    fn = "check_onnx"
    _check_stage(module, fn)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{fn}: no ONNX file at {path!r}; write it with export_onnx first")
    gen = torch.Generator().manual_seed(seed)
    image = torch.randn(batch_size, 3, image_size, image_size, generator=gen)
    device = next(module.parameters()).device
    with _eval_mode(module), torch.no_grad():
        expected = ExportWrapper(module)(image.to(device))
    options = ort.SessionOptions()
    options.log_severity_level = 3  # warnings about unused initialisers are noise here
    session = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
    got = session.run(list(OUTPUT_NAMES), {INPUT_NAMES[0]: image.numpy()})
    worst = 0.0
    for name, ref, out in zip(OUTPUT_NAMES, expected, got):
        ref_np = ref.detach().cpu().numpy()
        if out.shape != ref_np.shape:
            raise OnnxCheckError(f"{fn}: {path!r} output {name!r} has shape {out.shape}, PyTorch gives {ref_np.shape}")
        diff = float(np.abs(out - ref_np).max())
        if not diff <= atol:  # also catches NaN
            raise OnnxCheckError(
                f"{fn}: {path!r} output {name!r} differs from PyTorch by {diff:.3g} (> atol {atol:g}) at batch "
                f"{batch_size}; re-export with exporter='torchscript' or a different opset and compare again"
            )
        worst = max(worst, diff)
    return worst


# --------------------------------------------------------------------------------------------------------------
# Loading a stage from a Lightning checkpoint.
# --------------------------------------------------------------------------------------------------------------


def load_stage(ckpt: str, map_location: str = "cpu") -> HandPoseStage:
    """Rebuild the stage saved in a Lightning checkpoint (``weights_only=True``) in eval mode.

    A missing file raises :class:`~handpose.stages.MissingCheckpointError` (also a ``FileNotFoundError``), a file
    that is not a handpose stage checkpoint :class:`~handpose.stages.CheckpointError`; both name the file.
    """
    cls, _ = read_checkpoint(ckpt, "--ckpt")
    log.info("%s: hyper-parameters match %s", ckpt, cls.__name__)
    stage = cls.load_from_checkpoint(ckpt, map_location=map_location, weights_only=True)
    return stage.eval()


def _main(argv: Sequence[str] | None) -> int:
    parser = argparse.ArgumentParser(prog="python -m handpose.export", description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", required=True, help="stage checkpoint, e.g. RUN/generator/checkpoints/best.ckpt")
    parser.add_argument("--out", required=True, help="ONNX file to write")
    parser.add_argument("--image-size", type=int, default=None, help="crop side in px (default: the stage's)")
    parser.add_argument("--batch-size", type=int, default=None, help="fixed batch size (default: dynamic)")
    parser.add_argument("--opset", type=int, default=None, help="ONNX opset (default: the exporter's)")
    parser.add_argument("--exporter", choices=EXPORTERS, default="auto")
    parser.add_argument("--check", action="store_true", help="compare ONNX Runtime with PyTorch after export")
    parser.add_argument("--atol", type=float, default=1e-4, help="tolerance of --check (mm and px)")
    args = parser.parse_args(argv)
    for option, value in (("--image-size", args.image_size), ("--batch-size", args.batch_size)):
        if value is not None and value < 1:
            raise ConfigError(f"{option} must be a positive number of pixels / samples, got {value}")
    # INFO for this module only: the exporters' own INFO logging is pages of graph-rewrite chatter.
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    log.setLevel(logging.INFO)
    stage = load_stage(args.ckpt)
    image_size = args.image_size or int(stage.hparams.get("image_size", 128))
    out = export_onnx(stage, args.out, image_size, args.batch_size, args.opset, args.exporter)
    print(f"wrote {out} ({type(stage).__name__}, {image_size}x{image_size}, exporter: {onnx_exporter_used(out)})")
    if args.check:
        diff = check_onnx(stage, out, image_size, batch_size=args.batch_size or 2, atol=args.atol)
        print(f"check: max |onnxruntime - torch| = {diff:.3g} (atol {args.atol:g})")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; a problem with the given files (missing or foreign checkpoint, bad sizes) prints one
    ``error: ...`` line and exits with status 2 (:func:`handpose.utils.cli.run_cli`), like argparse's usage errors."""
    return run_cli(lambda: _main(argv))


if __name__ == "__main__":
    sys.exit(main())
