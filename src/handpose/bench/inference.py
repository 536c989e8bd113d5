"""Inference latency of the generator (stage II's network; stage III's is the same): PyTorch vs ONNX Runtime, and
MediaPipe's hand landmarker on the same images when ``mediapipe`` is importable.

The stage is built from the config (random weights: latency does not depend on them), exported with
:func:`handpose.export.export_onnx` (dynamic batch; ``--quick`` uses the faster TorchScript exporter, the benchmark
the default ``auto``), checked against PyTorch, and both are timed on the same crops of synthetic test images,
interleaved. PyTorch: fp32, ``eval()``, ``no_grad``, channels-last input (the stage's encoder layout), the
process's torch threads. ONNX Runtime: CPU execution provider, ``intra_op_num_threads`` = the torch threads,
``inter_op_num_threads=1``, all graph optimisations.

MediaPipe (optional): the Tasks API ``HandLandmarker`` in IMAGE mode, one hand, on the whole rendered image (it
finds the hand itself; ours gets the crop around the known joints). Its model bundle is assembled at run time
from the palm-detection and hand-landmark ``.tflite`` files shipped inside the mediapipe wheel, in a temporary
folder (never committed); the legacy ``mediapipe.solutions.hands`` is used if the bundle does not load.
"""

from __future__ import annotations

import itertools
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from handpose.bench import common
from handpose.bench.core import Context, Unit, figure, interleave_calls, skipped, timed_side

MEDIAPIPE_MISSING = (
    "skipped: mediapipe not installed (pip install mediapipe to compare; the hand-landmarker "
    "bundle is assembled at benchmark time from the model files inside its wheel)"
)


def test_images(ctx: Context, cfg: Any, size: int, count: int) -> tuple[list[np.ndarray], torch.Tensor]:
    """``count`` synthetic test images (whole renders, uint8 RGB) and their eval crops ``(count, 3, size, size)``."""
    from handpose.data.image_io import load_image
    from handpose.data.sample import SampleBuilder

    dm = ctx.cached(f"dm-test:{id(cfg)}", lambda: common.datamodule(cfg, "test"))
    records = dm.datasets["test"].records
    chosen = [records[i % len(records)] for i in range(count)]
    builder = SampleBuilder(image_size=size, scale_factor=float(cfg.data.scale_factor))
    images = [load_image(r.image_path) for r in chosen]
    crops = torch.stack([builder(r, im)["image"] for r, im in zip(chosen, images)])
    return images, crops


def ort_session(path: str, threads: int) -> Any:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3
    return ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])


def exported_generator(ctx: Context, key: str, overrides: tuple[str, ...]) -> dict[str, Any]:
    """The generator stage of the config with ``overrides``, exported once per run."""

    def build() -> dict[str, Any]:
        from handpose.export import check_onnx, export_onnx, onnx_exporter_used

        cfg = common.ctx_config(ctx, *overrides)
        with common.quiet():
            stage = common.build_stage(cfg, "generator").eval()
        size = int(cfg.data.image_size)
        path = str(ctx.work_dir / f"{key}.onnx")
        with common.quiet():
            export_onnx(stage, path, size, exporter=ctx.pick("torchscript", "auto"))
        diff = check_onnx(stage, path, size, batch_size=2, atol=float("inf"))
        return {
            "cfg": cfg,
            "stage": stage,
            "size": size,
            "path": path,
            "exporter": onnx_exporter_used(path),
            "max_abs_diff": diff,
            "session": ort_session(path, torch.get_num_threads()),
        }

    return ctx.cached(f"onnx:{key}", build)


def torch_vs_ort(ctx: Context, key: str, overrides: tuple[str, ...], batches: tuple[int, ...]) -> list[dict[str, Any]]:
    g = exported_generator(ctx, key, overrides)
    stage, session, size, cfg = g["stage"], g["session"], g["size"], g["cfg"]
    _, crops = test_images(ctx, cfg, size, max(batches))
    repeats, warmup = ctx.pick(3, 20), ctx.pick(1, 3)
    label = f"{cfg.model.backbone} at {size} px"
    out = []
    for batch in batches:
        image = crops[:batch].contiguous()
        image_cl = image.contiguous(memory_format=torch.channels_last)
        feed = {"image": image.numpy()}

        def run_torch() -> Any:
            with torch.no_grad():
                return stage(image_cl).joints3d

        times = interleave_calls({"torch": run_torch, "ort": lambda: session.run(None, feed)}, repeats, warmup)
        per_image = {k: [t / batch for t in v] for k, v in times.items()}
        out.append(
            figure(
                ctx,
                f"inference.{key}.b{batch}",
                f"generator ({label}), batch {batch}: PyTorch vs ONNX Runtime",
                timed_side("PyTorch (fp32, eager, channels-last)", per_image["torch"], "ms/image"),
                timed_side(f"ONNX Runtime (CPU EP, {g['exporter']} export)", per_image["ort"], "ms/image"),
                repeats,
                "PyTorch latency / ONNX Runtime latency per image (> 1: ONNX Runtime is faster)",
                "none",
                settings={
                    "backbone": str(cfg.model.backbone),
                    "image_size": size,
                    "batch": batch,
                    "threads": torch.get_num_threads(),
                    "exporter": g["exporter"],
                },
                notes=[f"max |ONNX Runtime − PyTorch| = {g['max_abs_diff']:.2g} (mm / px)"],
                unit_id=f"inference.{key}",
                warmup=warmup,
            )
        )
    return out


# ----------------------------------------------------------------------------------------------------------------
# MediaPipe
# ----------------------------------------------------------------------------------------------------------------


def _wheel_models(root: Path) -> tuple[Path, Path]:
    """The palm-detection and hand-landmark ``.tflite`` files inside the installed mediapipe package."""

    def find(patterns: list[str]) -> Path:
        for pattern in patterns:
            hits = sorted(root.rglob(pattern))
            if hits:
                return hits[0]
        raise FileNotFoundError(f"no {patterns[0]} under {root}")

    return find(["palm_detection_full.tflite", "palm_detection*.tflite"]), find(
        ["hand_landmark_full.tflite", "hand_landmark*.tflite"]
    )


def mediapipe_detector(work_dir: Path) -> tuple[Any, str]:
    """``(detect(rgb uint8) -> number of hands found, description)``; raises ImportError without mediapipe."""
    import mediapipe as mp

    root = Path(mp.__file__).parent
    try:
        detector_file, landmark_file = _wheel_models(root)
        bundle = work_dir / "hand_landmarker.task"  # a .task bundle is a zip of the two models under these names
        with zipfile.ZipFile(bundle, "w") as zf:
            zf.write(detector_file, "hand_detector.tflite")
            zf.write(landmark_file, "hand_landmarks_detector.tflite")
        vision = mp.tasks.vision
        options = vision.HandLandmarkerOptions(
            base_options=mp.tasks.BaseOptions(model_asset_path=str(bundle)),
            running_mode=vision.RunningMode.IMAGE,
            num_hands=1,
        )
        landmarker = vision.HandLandmarker.create_from_options(options)

        def detect(rgb: np.ndarray) -> int:
            result = landmarker.detect(mp.Image(image_format=mp.ImageFormat.SRGB, data=np.ascontiguousarray(rgb)))
            return len(result.hand_landmarks)

        return detect, f"Tasks HandLandmarker ({detector_file.name} + {landmark_file.name} from the wheel)"
    except Exception as tasks_error:  # noqa: BLE001 - fall back to the legacy solution API
        try:
            hands = mp.solutions.hands.Hands(static_image_mode=True, max_num_hands=1)
        except Exception:  # noqa: BLE001
            raise RuntimeError(f"mediapipe hand landmarker could not be built ({tasks_error})") from tasks_error

        def detect(rgb: np.ndarray) -> int:
            result = hands.process(np.ascontiguousarray(rgb))
            return len(result.multi_hand_landmarks or [])

        return detect, f"mediapipe.solutions.hands (the Tasks bundle failed: {type(tasks_error).__name__})"


def run_mediapipe(ctx: Context) -> list[dict[str, Any]]:
    fig_id, title = (
        "inference.mediapipe.vs_generator",
        "generator (default model) vs MediaPipe hand landmarker, batch 1",
    )
    try:
        import mediapipe  # noqa: F401
    except ImportError:
        return [skipped(ctx, fig_id, title, MEDIAPIPE_MISSING, unit_id="inference.mediapipe")]
    g = exported_generator(ctx, "default", ())
    stage, session, size, cfg = g["stage"], g["session"], g["size"], g["cfg"]
    count = ctx.pick(4, 32)
    images, crops = test_images(ctx, cfg, size, count)
    detect, what = mediapipe_detector(ctx.work_dir)
    found = sum(detect(im) > 0 for im in images)
    it_torch, it_mp, it_ort = (
        itertools.cycle(range(count)),
        itertools.cycle(range(count)),
        itertools.cycle(range(count)),
    )

    def run_torch() -> None:
        i = next(it_torch)
        with torch.no_grad():
            stage(crops[i : i + 1].contiguous(memory_format=torch.channels_last))

    def run_ort() -> None:
        i = next(it_ort)
        session.run(None, {"image": crops[i : i + 1].numpy()})

    repeats, warmup = ctx.pick(4, 32), ctx.pick(1, 4)
    times = interleave_calls(
        {"torch": run_torch, "ort": run_ort, "mediapipe": lambda: detect(images[next(it_mp)])}, repeats, warmup
    )
    settings = {
        "backbone": str(cfg.model.backbone),
        "image_size": size,
        "render_size": list(images[0].shape[:2]),
        "images": count,
        "mediapipe": what,
    }
    notes = [
        f"MediaPipe found a hand in {found} of {count} images; it runs on the whole image (detection + "
        "landmarks), ours on the crop around the known joints (no detector)"
    ]
    mp_side = timed_side(f"MediaPipe {what.split(' (')[0]}", times["mediapipe"], "ms/image")
    return [
        figure(
            ctx,
            fig_id,
            title,
            timed_side("generator, PyTorch", times["torch"], "ms/image"),
            mp_side,
            repeats,
            "our PyTorch latency / MediaPipe latency per image",
            "lower",
            settings=settings,
            notes=notes,
            unit_id="inference.mediapipe",
            warmup=warmup,
        ),
        figure(
            ctx,
            "inference.mediapipe.ort_vs_mediapipe",
            "generator (ONNX Runtime) vs MediaPipe hand landmarker",
            timed_side("generator, ONNX Runtime", times["ort"], "ms/image"),
            mp_side,
            repeats,
            "our ONNX Runtime latency / MediaPipe latency per image",
            "lower",
            settings=settings,
            notes=notes,
            unit_id="inference.mediapipe",
            warmup=warmup,
        ),
    ]


PAPER = ("model=resnet50", "data.image_size=224")

UNITS = [
    Unit(
        "inference.default",
        lambda ctx: torch_vs_ort(ctx, "default", (), (1, 32)),
        "generator of the default config: PyTorch vs ONNX Runtime, batch 1 and 32",
    ),
    Unit(
        "inference.resnet50_224",
        lambda ctx: torch_vs_ort(ctx, "resnet50_224", PAPER, (1,)),
        "generator with ResNet-50 at 224 px: PyTorch vs ONNX Runtime, batch 1",
    ),
    Unit("inference.mediapipe", run_mediapipe, "generator vs MediaPipe hand landmarker (if mediapipe is installed)"),
]
