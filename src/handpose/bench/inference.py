"""Inference latency of the generator (stage II's network; stage III's is the same): PyTorch vs ONNX Runtime, and
MediaPipe's hand landmarker on the same images when ``mediapipe`` is importable.

The stage is built from the config (random weights: latency does not depend on them), exported with
:func:`handpose.export.export_onnx` (dynamic batch; ``--quick`` uses the faster TorchScript exporter, the benchmark
the default ``auto``), checked against PyTorch, and both are timed on the same crops of synthetic test images,
interleaved. PyTorch: fp32, ``eval()``, ``no_grad``, channels-last input (the stage's encoder layout), the
process's torch threads. ONNX Runtime: CPU execution provider, ``intra_op_num_threads`` = the torch threads,
``inter_op_num_threads=1``, all graph optimisations.

MediaPipe (optional, ``pip install -e ".[bench]"``: ``mediapipe==0.10.30``): the Tasks API ``HandLandmarker`` in
IMAGE mode, one hand, on the whole rendered image (it finds the hand itself; ours gets the crop around the known
joints). Wheels from 0.10.30 on ship no model files (Google publishes ``hand_landmarker.task`` as a separate
download, out of reach of a machine that sees only the package index), so the ``.task`` bundle is assembled at benchmark time (:func:`mediapipe_bundle`) from the full palm-detection and
hand-landmark ``.tflite`` files of the ``mediapipe==0.10.21`` wheel — fetched with ``pip download``, never
installed, sha256-checked — and kept in the render cache folder (never committed). Without mediapipe, or without
the model files, the figures are skipped with the reason.
"""

from __future__ import annotations

import itertools
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from handpose.bench import common
from handpose.bench.core import Context, Unit, figure, interleave_calls, skipped, timed_side

MEDIAPIPE_MISSING = (
    "skipped: mediapipe not installed (pip install -e \".[bench]\" to compare; the hand-landmarker "
    "bundle is assembled at benchmark time from the model files of the mediapipe 0.10.21 wheel)"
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
            export_onnx(stage, path, size, exporter=ctx.pick("torchscript", "auto", "auto"))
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
    repeats, warmup = ctx.pick(3, 10, 20), ctx.pick(1, 2, 3)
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


#: The model files the hand-landmarker bundle is built from: ``(member in the mediapipe 0.10.21 wheel, name inside
#: the ``.task`` bundle, sha256)``. Wheels from 0.10.30 on ship no model files; 0.10.21 is the last that does.
MEDIAPIPE_MODELS = (
    (
        "mediapipe/modules/palm_detection/palm_detection_full.tflite",
        "hand_detector.tflite",
        "1b14e9422c6ad006cde6581a46c8b90dd573c07ab7f3934b5589e7cea3f89a54",
    ),
    (
        "mediapipe/modules/hand_landmark/hand_landmark_full.tflite",
        "hand_landmarks_detector.tflite",
        "11c272b891e1a99ab034208e23937a8008388cf11ed2a9d776ed3d01d0ba00e3",
    ),
)
MEDIAPIPE_MODEL_WHEEL = "mediapipe==0.10.21"
#: A hand-landmarker ``.task`` file of your own (e.g. Google's published ``hand_landmarker.task``) to use instead.
MEDIAPIPE_TASK_ENV = "HANDPOSE_MEDIAPIPE_TASK"


class BundleUnavailable(RuntimeError):
    """The hand-landmarker model files could not be found or fetched (the figure is skipped with this message)."""


def assemble_bundle(models: dict[str, bytes], bundle: Path, source: str) -> Path:
    """Write the ``.task`` bundle (a zip of the two models under the names the Tasks API expects) to ``bundle``.

    ``models`` maps each wheel member of :data:`MEDIAPIPE_MODELS` to its bytes; every file's sha256 is checked
    first, so a different or damaged model is refused (naming ``source``) before anything is written.
    """
    import hashlib

    for member, _, sha in MEDIAPIPE_MODELS:
        if member not in models:
            raise BundleUnavailable(f"{source} has no {member}")
        digest = hashlib.sha256(models[member]).hexdigest()
        if digest != sha:
            raise BundleUnavailable(f"{member} in {source} has sha256 {digest[:12]}…, expected {sha[:12]}…")
    bundle.parent.mkdir(parents=True, exist_ok=True)
    partial = bundle.with_suffix(".part")
    with zipfile.ZipFile(partial, "w", zipfile.ZIP_STORED) as zf:
        for member, name, _ in MEDIAPIPE_MODELS:
            zf.writestr(name, models[member])
    partial.replace(bundle)
    return bundle


def models_from_wheel(wheel: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        return {member: zf.read(member) for member, _, _ in MEDIAPIPE_MODELS if member in names}


def models_from_package(root: Path) -> dict[str, bytes]:
    """The model files inside an installed mediapipe package (≤ 0.10.21 ship them), keyed like the wheel."""
    found = {}
    for member, _, _ in MEDIAPIPE_MODELS:
        path = root.parent / member
        if path.is_file():
            found[member] = path.read_bytes()
    return found


def download_model_wheel(dest: Path) -> Path:
    """``pip download`` the last mediapipe wheel that ships the models (no dependencies, ~36 MB) into ``dest``.

    Always the CPython 3.11 x86-64 Linux wheel: only its ``.tflite`` files are read, and they are the same on every
    platform, so this works on any machine that reaches the package index.
    """
    import subprocess
    import sys

    dest.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable, "-m", "pip", "download", "--quiet", "--no-deps", "--only-binary=:all:",
        "--python-version", "3.11", "--platform", "manylinux_2_28_x86_64", MEDIAPIPE_MODEL_WHEEL, "-d", str(dest),
    ]  # fmt: skip
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
    except (OSError, subprocess.TimeoutExpired) as err:
        raise BundleUnavailable(f"`pip download {MEDIAPIPE_MODEL_WHEEL}` did not run ({err})") from err
    wheels = sorted(dest.glob(MEDIAPIPE_MODEL_WHEEL.replace("==", "-") + "-*.whl"))
    if proc.returncode != 0 or not wheels:
        last = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        raise BundleUnavailable(f"`pip download {MEDIAPIPE_MODEL_WHEEL}` failed: {last[0]}")
    return wheels[0]


def mediapipe_bundle(cache_dir: Path, package_root: Path | None = None) -> tuple[Path, str]:
    """The hand-landmarker ``.task`` bundle and where it came from, in this order of preference:

    1. the file named by ``$HANDPOSE_MEDIAPIPE_TASK``;
    2. ``<cache_dir>/mediapipe/hand_landmarker.task``, built by an earlier run;
    3. the model files inside the installed package (mediapipe ≤ 0.10.21);
    4. the model files of the ``mediapipe==0.10.21`` wheel, fetched with ``pip download`` (no install).

    3 and 4 are checked against :data:`MEDIAPIPE_MODELS`' sha256 and written to 2; nothing is committed.
    Raises :class:`BundleUnavailable` with the reason when none of them works.
    """
    import tempfile

    own = os.environ.get(MEDIAPIPE_TASK_ENV)
    if own:
        if not Path(own).is_file():
            raise BundleUnavailable(f"${MEDIAPIPE_TASK_ENV}={own} is not a file: point it at a hand_landmarker.task")
        return Path(own), f"${MEDIAPIPE_TASK_ENV}"
    bundle = Path(cache_dir) / "mediapipe" / "hand_landmarker.task"
    if bundle.is_file():
        return bundle, f"cached bundle of the {MEDIAPIPE_MODEL_WHEEL} models"
    if package_root is not None:
        models = models_from_package(package_root)
        if len(models) == len(MEDIAPIPE_MODELS):
            return assemble_bundle(models, bundle, str(package_root)), "models of the installed mediapipe"
    with tempfile.TemporaryDirectory(prefix="mediapipe-wheel-") as tmp:
        wheel = download_model_wheel(Path(tmp))
        return assemble_bundle(models_from_wheel(wheel), bundle, wheel.name), f"models of {wheel.name}"


def mediapipe_detector(cache_dir: Path) -> tuple[Any, str, Any]:
    """``(detect(rgb uint8) -> number of hands found, description, close())``: the Tasks API ``HandLandmarker`` in
    IMAGE mode. Raises ImportError without mediapipe, :class:`BundleUnavailable` without its model files.
    """
    import mediapipe as mp

    bundle, source = mediapipe_bundle(cache_dir, Path(mp.__file__).parent)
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

    return detect, f"Tasks HandLandmarker {mp.__version__}, full models ({source})", landmarker.close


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
    count = ctx.pick(4, 16, 32)
    images, crops = test_images(ctx, cfg, size, count)
    try:
        detect, what, close = mediapipe_detector(Path(cfg.paths.cache_dir))
    except BundleUnavailable as err:
        note = f"skipped: the hand-landmarker model files are unavailable ({err}); set ${MEDIAPIPE_TASK_ENV} to a .task"
        return [skipped(ctx, fig_id, title, note, unit_id="inference.mediapipe")]
    # MediaPipe runs its landmark model only where its palm detector finds a hand; time it on those images (the
    # cost of a frame with a hand), or on all of them when it finds none.
    hands = [im for im in images if detect(im) > 0]
    mp_images = hands or images
    it_torch, it_mp, it_ort = (
        itertools.cycle(range(count)),
        itertools.cycle(range(len(mp_images))),
        itertools.cycle(range(count)),
    )

    def run_torch() -> None:
        i = next(it_torch)
        with torch.no_grad():
            stage(crops[i : i + 1].contiguous(memory_format=torch.channels_last))

    def run_ort() -> None:
        i = next(it_ort)
        session.run(None, {"image": crops[i : i + 1].numpy()})

    repeats, warmup = ctx.pick(4, 16, 32), ctx.pick(1, 2, 4)
    try:
        times = interleave_calls(
            {"torch": run_torch, "ort": run_ort, "mediapipe": lambda: detect(mp_images[next(it_mp)])}, repeats, warmup
        )
    finally:
        close()  # closing at interpreter exit instead raises inside MediaPipe's own __del__
    settings = {
        "backbone": str(cfg.model.backbone),
        "image_size": size,
        "render_size": list(images[0].shape[:2]),
        "images": count,
        "mediapipe_images": len(mp_images),
        "mediapipe": what,
    }
    notes = [
        f"MediaPipe found a hand in {len(hands)} of {count} images and is timed on "
        + ("those (palm detection + landmarks)" if hands else "all of them (palm detection only: it found none)")
        + "; it runs on the whole image, ours on the crop around the known joints (no detector)"
    ]
    mp_side = timed_side(f"MediaPipe {what.split(',')[0]}", times["mediapipe"], "ms/image")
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
