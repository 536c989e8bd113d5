"""The synthetic dataset: hands rendered from a MANO-format hand model with exact 3D/2D ground truth.

Each sample is a deterministic function of ``(seed, split, index)``: natural pose, shape, uniform global rotation,
distance, position in the image, focal length, side (left hands are the mirrored right mesh), skin tone, lighting and a
cluttered background.

Labels. Two label sets are stored for every sample: the hand model's own joints (``labels="model"``, the control)
and the keypoints a dataset would annotate (``labels="annotated"``, the default; see
:mod:`handpose.data.annotation`). Both are exact for every joint (``valid2d``/``valid3d`` all True); each has its
own visibility from the renderer's depth buffer (:func:`handpose.data.render.point_visibility`: a keypoint hidden
by the hand itself, e.g. a finger behind the palm, is annotated but not visible). Both label sets crop around the
annotated keypoints (``HandRecord.crop2d``), so the network sees the very same crops whichever labels it learns:
cropping around each set's own keypoints would make the control's crops tighter (the annotated wrist lies 10 mm
beyond the model's) and change its images as well as its labels.

Samples are rendered once and cached on disk under ``root/<fingerprint>/<split>/``; the
fingerprint covers everything that changes pixels or labels, so a cache is never silently reused for other settings.
A split cached with fewer samples than asked for is extended (sample ``i`` does not depend on the split size).

Rendering runs in spawned worker processes, or in the calling process when workers cannot start there
(:func:`spawn_blocker`: a main script that calls the reader outside an ``if __name__ == "__main__":`` guard, code
piped to ``python -``, a daemonic process such as a data-loader worker) or die; a one-line warning says so and why.
Every cache file (images, ``annotations.npz``, ``config.json``) is written atomically (a temporary file renamed into
place), and a cache that a killed or older run left unreadable or incomplete is detected and rendered again.
"""

from __future__ import annotations

import ast
import contextlib
import hashlib
import json
import logging
import multiprocessing as mp
import os
import sys
import threading
import tokenize
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import cv2
import numpy as np
import torch
from scipy.spatial.transform import Rotation

from handpose.data.annotation import LABELS, AnnotationConvention, annotate
from handpose.data.record import SPLITS, DatasetError, HandRecord
from handpose.data.render import (
    add_camera_noise,
    point_visibility,
    project_points,
    random_background,
    random_lighting,
    random_skin_tone,
    render_mesh,
)
from handpose.utils.io import atomic_save, atomic_write_bytes, atomic_write_json

log = logging.getLogger(__name__)

#: Bump when the generator changes what a given (seed, split, index) renders.
GENERATOR_VERSION = 3
_SPLIT_ID = {name: i for i, name in enumerate(SPLITS)}
DEFAULT_SIZES = {"train": 3000, "val": 300, "test": 300}


@dataclass(frozen=True)
class SyntheticConfig:
    """What the synthetic renderer draws. All sizes in pixels, distances in mm."""

    image_size: int = 128
    seed: int = 0
    depth_range: tuple[float, float] = (350.0, 700.0)
    focal_range: tuple[float, float] = (300.0, 450.0)  # px at image_size 256, scaled with the image size
    left_fraction: float = 0.5
    beta_std: float = 1.0
    supersample: int = 2
    jpeg_quality: int = 95
    hand_model: str = "embedded"
    # Global orientation: "natural" (yaw/pitch/roll ranges below, around a palm-facing, fingers-up view) or "uniform"
    # over all rotations (much harder to learn).
    viewpoint: str = "natural"
    yaw_deg: tuple[float, float] = (-90.0, 90.0)  # about the image's vertical axis: palm (0) to side (±90) views
    pitch_deg: tuple[float, float] = (-30.0, 30.0)  # fingers tilted toward / away from the camera
    roll_deg: tuple[float, float] = (-60.0, 60.0)  # in-plane rotation from fingers-up
    # The annotation convention of the "annotated" labels (handpose.data.annotation.AnnotationConvention).
    knuckle_fraction: float = 1.0
    tip_inset_mm: float = 4.0
    wrist_proximal_mm: float = 10.0
    bone_scale_std: float = 0.04
    # A keypoint is visible when the visible surface at its pixel is at most this far in front of it: about the
    # half-thickness of the body part around it plus a margin (finger joints; the wrist sits in the ~38 mm thick
    # base of the palm).
    visibility_tolerance_mm: float = 12.0
    wrist_visibility_tolerance_mm: float = 25.0

    def __post_init__(self) -> None:
        """Check every setting up front, naming its config key (instead of an error deep inside the renderer)."""

        def bad(name: str, what: str) -> DatasetError:
            return DatasetError(f"synthetic: data.reader_options.{name} must be {what}, got {getattr(self, name)!r}")

        def number(value: Any) -> bool:
            return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) and bool(
                np.isfinite(value)
            )

        def integer(name: str, lo: int, hi: int | None = None) -> None:
            v = getattr(self, name)
            if not (number(v) and int(v) == v and v >= lo and (hi is None or v <= hi)):
                raise bad(name, f"an integer >= {lo}" + (f" and <= {hi}" if hi is not None else ""))

        integer("image_size", 16)
        integer("seed", 0)
        integer("supersample", 1, 8)
        integer("jpeg_quality", 1, 100)
        for name in ("depth_range", "focal_range", "yaw_deg", "pitch_deg", "roll_deg"):
            v = getattr(self, name)
            positive = name in ("depth_range", "focal_range")
            if not (isinstance(v, (tuple, list)) and len(v) == 2 and all(number(x) for x in v) and v[0] <= v[1]
                    and (not positive or v[0] > 0)):  # fmt: skip
                raise bad(name, "a pair [low, high] of numbers with low <= high" + (", both > 0" if positive else ""))
        if not (number(self.left_fraction) and 0 <= self.left_fraction <= 1):
            raise bad("left_fraction", "a number in [0, 1]")
        for name in ("beta_std", "tip_inset_mm", "wrist_proximal_mm", "bone_scale_std", "visibility_tolerance_mm",
                     "wrist_visibility_tolerance_mm", "knuckle_fraction"):  # fmt: skip
            if not (number(getattr(self, name)) and getattr(self, name) >= 0):
                raise bad(name, "a number >= 0")
        if self.viewpoint not in ("natural", "uniform"):
            raise bad("viewpoint", "'natural' or 'uniform'")

    def convention(self) -> AnnotationConvention:
        return AnnotationConvention(self.knuckle_fraction, self.tip_inset_mm, self.wrist_proximal_mm, self.bone_scale_std)

    def fingerprint(self) -> str:
        blob = json.dumps({"version": GENERATOR_VERSION, **asdict(self)}, sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:10]


class SyntheticGenerator:
    """Renders samples of the synthetic dataset; :meth:`sample` is the pure per-index function."""

    def __init__(self, config: SyntheticConfig) -> None:
        from handpose.hand.embedded import sample_natural_pose
        from handpose.hand.hand_model import HandModel

        if config.hand_model != "embedded":
            raise DatasetError(
                f"synthetic: data.reader_options.hand_model={config.hand_model!r}, but synthetic data is rendered with "
                "the embedded hand model only; remove data.reader_options.hand_model or set it to 'embedded' (the "
                "network's own hand model is the separate hand_model config group, e.g. hand_model=mano)"
            )
        self.config = config
        self.convention = config.convention()
        self.model = HandModel(source="embedded", use_pca=False, flat_hand_mean=True).eval()
        self._sample_pose = sample_natural_pose
        self.faces = self.model.faces.numpy()

    def _orientation(self, rng: np.random.Generator) -> Rotation:
        cfg = self.config
        if cfg.viewpoint == "uniform":
            return Rotation.random(random_state=rng)
        if cfg.viewpoint != "natural":
            raise DatasetError(f"synthetic: data.reader_options.viewpoint must be 'natural' or 'uniform', got "
                               f"{cfg.viewpoint!r}")
        yaw, pitch, roll = (np.deg2rad(rng.uniform(*r)) for r in (cfg.yaw_deg, cfg.pitch_deg, cfg.roll_deg))
        # Camera-frame rotations applied to the palm-facing, fingers-up view (extrinsic: yaw, then pitch, then roll).
        return Rotation.from_euler("yxz", [yaw, pitch, roll]) * _PALM_TO_CAMERA

    def _rng(self, split: str, index: int) -> np.random.Generator:
        return np.random.default_rng([self.config.seed, _SPLIT_ID[split], index, GENERATOR_VERSION])

    def pose_hand(self, hand_pose: np.ndarray, betas: np.ndarray, rotvec: np.ndarray) -> tuple[np.ndarray, ...]:
        """Posed mesh ``(V, 3)``, model joints ``(21, 3)`` and annotated keypoints ``(21, 3)``, mm, model origin.

        ``hand_pose`` (45,) axis-angle (flat-hand mean), ``betas`` (10,), ``rotvec`` (3,) global orientation.
        """
        with torch.no_grad():
            out = self.model(
                torch.tensor(np.asarray(rotvec)[None], dtype=torch.float32),
                torch.tensor(np.asarray(hand_pose)[None], dtype=torch.float32),
                torch.tensor(np.asarray(betas)[None], dtype=torch.float32),
            )
        verts, joints = out.vertices[0].numpy().astype(np.float64), out.joints[0].numpy().astype(np.float64)
        return verts, joints, annotate(joints, verts, betas, self.convention)

    def visibility(self, points: np.ndarray, K: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """``(21,)`` bool: which keypoints ``(21, 3)`` (camera mm) the rendered ``depth`` map leaves visible."""
        tol = np.full(len(points), self.config.visibility_tolerance_mm)
        tol[0] = self.config.wrist_visibility_tolerance_mm
        return point_visibility(points, project_points(points, K), depth, tol)

    def sample(self, split: str, index: int) -> dict[str, Any]:
        """Render sample ``index`` of ``split``: image (H, W, 3) uint8, mask (H, W) bool and its ground truth."""
        cfg, size = self.config, self.config.image_size
        rng = self._rng(split, index)
        scale = size / 256.0
        for _attempt in range(20):
            hand_pose = self._sample_pose(rng, 1)[0]
            betas = np.clip(rng.normal(0.0, cfg.beta_std, 10), -2.5, 2.5)
            rot = self._orientation(rng)
            verts, joints, annotated = self.pose_hand(hand_pose, betas, rot.as_rotvec())
            f = rng.uniform(*cfg.focal_range) * scale
            K = np.array([[f, 0, size / 2 + rng.uniform(-4, 4) * scale], [0, f, size / 2 + rng.uniform(-4, 4) * scale], [0, 0, 1]])
            depth = rng.uniform(*cfg.depth_range)
            target = rng.uniform(0.3, 0.7, 2) * size  # where the hand's centre lands in the image
            centre3d = np.array([(target[0] - K[0, 2]) * depth / f, (target[1] - K[1, 2]) * depth / f, depth])
            shift = centre3d - joints.mean(axis=0)
            verts, joints, annotated = verts + shift, joints + shift, annotated + shift
            is_left = bool(rng.uniform() < cfg.left_fraction)
            faces = self.faces
            if is_left:  # a left hand is the mirror image of a right hand (x → −x; winding flips)
                verts, joints, annotated = verts * [-1, 1, 1], joints * [-1, 1, 1], annotated * [-1, 1, 1]
                faces = faces[:, ::-1]
            uv, uv_annotated = project_points(joints, K), project_points(annotated, K)
            margin = 4.0
            both = np.concatenate([uv, uv_annotated])
            if (both < margin).any() or (both > size - 1 - margin).any() or (joints[:, 2] < 100).any():
                continue
            background = random_background(rng, (size, size))
            result = render_mesh(verts, faces, K, (size, size), background, random_skin_tone(rng), random_lighting(rng), supersample=cfg.supersample)
            if result.mask.sum() < 0.01 * size * size:
                continue
            image = add_camera_noise(rng, result.image)
            return {
                "image": image,
                "mask": result.mask,
                "joints3d": annotated.astype(np.float32),
                "joints2d": uv_annotated.astype(np.float32),
                "visible": self.visibility(annotated, K, result.depth),
                "joints3d_model": joints.astype(np.float32),
                "joints2d_model": uv.astype(np.float32),
                "visible_model": self.visibility(joints, K, result.depth),
                "K": K.astype(np.float32),
                "is_left": is_left,
                "hand_pose": hand_pose.astype(np.float32),
                "betas": betas.astype(np.float32),
                "global_orient": rot.as_rotvec().astype(np.float32),
            }
        raise RuntimeError(f"synthetic sample {split}/{index}: no valid placement in 20 attempts (check depth/focal ranges)")


#: Model frame (fingers +x, palm normal −y, thumb −z) → camera frame (x right, y down, z forward): fingers point up
#: in the image and the palm faces the camera.
_PALM_TO_CAMERA = Rotation.from_matrix(np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))

_ARRAY_KEYS = (
    "joints3d", "joints2d", "visible", "joints3d_model", "joints2d_model", "visible_model",
    "K", "is_left", "hand_pose", "betas", "global_orient",
)  # fmt: skip


def _split_dir(root: str | os.PathLike, config: SyntheticConfig, split: str) -> Path:
    return Path(root).expanduser() / f"synthetic_{config.fingerprint()}" / split


#: Per-sample shapes of the cached arrays (``N`` samples first).
_ARRAY_SHAPES = {
    "joints3d": (21, 3), "joints2d": (21, 2), "visible": (21,), "joints3d_model": (21, 3), "joints2d_model": (21, 2),
    "visible_model": (21,), "K": (3, 3), "is_left": (), "hand_pose": (45,), "betas": (10,), "global_orient": (3,),
}  # fmt: skip


def _image_name(index: int) -> str:
    return f"{index:06d}.jpg"


def _check_annotations(ann: dict[str, np.ndarray]) -> None:
    """Raise ``ValueError`` unless ``ann`` holds every key with one length, the per-sample shapes and finite values."""
    n = len(ann["joints3d"])
    for key, shape in _ARRAY_SHAPES.items():
        arr = ann[key]
        if arr.shape != (n, *shape):
            raise ValueError(f"{key!r} has shape {arr.shape}, expected {(n, *shape)}")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise ValueError(f"{key!r} holds NaN/Inf")


def _load_annotations(split_dir: Path) -> dict[str, np.ndarray]:
    """The cached labels of ``split_dir``, cut to the samples whose image is on disk; ``{}`` when there is no usable
    cache. A cache that cannot be read (a run killed while writing it with an older version, a damaged or foreign
    file) is reported and ignored, so the caller renders it again instead of crashing or using it."""
    path = split_dir / "annotations.npz"
    if not path.is_file():
        return {}
    try:
        with np.load(path, allow_pickle=False) as npz:
            ann = {k: npz[k] for k in _ARRAY_KEYS}
        _check_annotations(ann)
    except Exception as exc:  # truncated zip, bad CRC, missing key, wrong shapes: say so, then rebuild
        log.warning("synthetic cache %s is unreadable or incomplete (%s: %s), e.g. cut short by a killed run; it "
                    "will be re-rendered", path, type(exc).__name__, exc)  # fmt: skip
        return {}
    n = len(ann["joints3d"])
    sizes = _image_sizes(split_dir / "images")
    first_bad = next((i for i in range(n) if not sizes.get(_image_name(i))), n)
    if first_bad < n:
        log.warning("synthetic cache %s: image %s of its %d samples is missing or empty; samples %d.. will be "
                    "re-rendered", split_dir, _image_name(first_bad), n, first_bad)  # fmt: skip
        ann = {k: v[:first_bad] for k, v in ann.items()}
    return ann


def _image_sizes(folder: Path) -> dict[str, int]:
    """``{file name: size in bytes}`` of the files in ``folder`` (one directory scan; empty if it does not exist)."""
    try:
        with os.scandir(folder) as it:
            return {e.name: e.stat().st_size for e in it if e.is_file()}
    except FileNotFoundError:
        return {}


_WORKER: dict[str, Any] = {}

#: Samples per task of the render pool (and per progress update).
_CHUNK = 25


def _render_chunk(split_dir: str, config: SyntheticConfig, split: str, indices: list[int]) -> list[dict[str, np.ndarray]]:
    """Render ``indices`` of ``split`` into ``split_dir/images`` (one process; torch kept to one thread).

    Each JPEG is written atomically (a temporary file renamed into place), so a killed run never leaves a cut image
    under a final name.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny matmuls: threads only add overhead, and several processes render at once
    try:
        key = config.fingerprint()
        if key not in _WORKER:
            _WORKER.clear()
            _WORKER[key] = SyntheticGenerator(config)
        generator = _WORKER[key]
        out = []
        for index in indices:
            sample = generator.sample(split, index)
            bgr = cv2.cvtColor(sample["image"], cv2.COLOR_RGB2BGR)
            ok, jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality])
            if not ok:
                raise RuntimeError(f"synthetic sample {split}/{index}: OpenCV could not encode the JPEG")
            atomic_write_bytes(Path(split_dir) / "images" / _image_name(index), jpeg.tobytes())
            out.append({k: np.asarray(sample[k]) for k in _ARRAY_KEYS})
        return out
    finally:
        torch.set_num_threads(threads)


# ----------------------------------------------------------------------------------------------------------------
# Can this process render in spawned worker processes?
# ----------------------------------------------------------------------------------------------------------------


def _is_main_guard(test: ast.expr) -> bool:
    """``__name__ == "__main__"`` (either way round)."""
    if not (isinstance(test, ast.Compare) and len(test.ops) == 1 and isinstance(test.ops[0], ast.Eq)):
        return False
    sides = (test.left, test.comparators[0])
    return any(isinstance(x, ast.Name) and x.id == "__name__" for x in sides) and any(
        isinstance(x, ast.Constant) and x.value == "__main__" for x in sides
    )


def _main_file_for_spawn() -> str | None:
    """The file a spawned worker re-runs as its ``__mp_main__`` before it can work, or None when it re-runs nothing.

    The same rules as ``multiprocessing.spawn.get_preparation_data``: a main module run by name (``python -m mod``)
    is re-imported by name unless it is a package's ``__main__``; otherwise its ``__file__`` is re-run as a script
    (a main module without a ``__file__``, e.g. ``python -c`` or an interactive session, is not re-run at all).
    """
    main = sys.modules.get("__main__")
    if main is None:
        return None
    name = getattr(getattr(main, "__spec__", None), "name", None)
    if name is not None:
        if name == "__main__" or name.endswith(".__main__"):
            return None
        origin = getattr(main.__spec__, "origin", None)
        return origin if isinstance(origin, str) and origin.endswith(".py") else None
    path = getattr(main, "__file__", None)
    if path is None:
        return None
    if os.path.splitext(os.path.basename(path))[0] == "ipython":
        return None
    base = getattr(mp.process, "ORIGINAL_DIR", None) or os.getcwd()
    return os.path.normpath(os.path.join(base, path))


def _main_module_frames(main_globals: dict[str, Any]) -> list[FrameType]:
    """The module-level frames of ``__main__`` on this thread's stack and on the main thread's."""
    frames: list[FrameType] = []
    starts = [sys._getframe()]
    main_thread = sys._current_frames().get(threading.main_thread().ident)  # type: ignore[arg-type]
    if main_thread is not None:
        starts.append(main_thread)
    for frame in starts:
        f: FrameType | None = frame
        while f is not None:
            if f.f_code.co_name == "<module>" and f.f_globals is main_globals:
                frames.append(f)
            f = f.f_back
    return frames


def spawn_blocker() -> str | None:
    """Why worker processes cannot render for this process (None: they can). Checked before any worker starts.

    A spawned worker first re-runs the parent's main script (as ``__mp_main__``). That works only when the script
    keeps its work under ``if __name__ == "__main__":``; a script without that guard would run again in every worker
    (and fail there with ``BrokenProcessPool`` in the parent), and code read from stdin cannot be re-run at all. A
    daemonic process (a data-loader worker) may not start processes either.
    """
    process = mp.current_process()
    if process.daemon:
        return f"this is a daemonic process ({process.name}, e.g. a data-loader worker), which cannot start workers"
    path = _main_file_for_spawn()
    if path is None:
        return None
    if not os.path.isfile(path):
        return (f"the main module comes from {os.path.basename(path)!r}, not a file a worker process can re-import "
                "(e.g. a script piped to `python -`); save it as a file with an `if __name__ == \"__main__\":` guard "
                "to render in parallel")  # fmt: skip
    try:
        with tokenize.open(path) as fh:
            tree = ast.parse(fh.read(), filename=path)
    except (OSError, SyntaxError, ValueError) as exc:
        return (f"the main script {path} cannot be parsed to check it for an `if __name__ == \"__main__\":` guard "
                f"({exc})")
    guards = [(node.lineno, node.end_lineno or node.lineno) for node in tree.body
              if isinstance(node, ast.If) and _is_main_guard(node.test)]  # fmt: skip
    main = sys.modules["__main__"]
    lines = [f.f_lineno for f in _main_module_frames(vars(main))]
    if lines:  # the script's top-level code is running: is the statement that led here inside a guard?
        unguarded = not all(any(lo <= line <= hi for lo, hi in guards) for line in lines)
    else:
        unguarded = not guards
    if unguarded:
        return (f"the main script {path} calls this outside an `if __name__ == \"__main__\":` guard, so every worker "
                "process would run the script again; put the script's work under that guard to render in parallel")
    return None


# ----------------------------------------------------------------------------------------------------------------
# The cache
# ----------------------------------------------------------------------------------------------------------------


def ensure_rendered(
    root: str | os.PathLike,
    split: str,
    num_samples: int,
    config: SyntheticConfig,
    progress: bool = True,
    workers: int | None = None,
) -> Path:
    """Make sure samples ``0..num_samples-1`` of ``split`` exist in the cache; render what is missing. Returns the dir.

    ``workers`` processes render in parallel (default: the CPU count, at most 8); small requests render in-process,
    and so does everything when worker processes cannot start here (:func:`spawn_blocker`) or die (a one-line
    warning says why). Every cache file is written atomically, and a cache cut short by a killed run is detected
    and rendered again.
    """
    return _ensure(root, split, num_samples, config, progress, workers)[0]


def _ensure(
    root: str | os.PathLike, split: str, num_samples: int, config: SyntheticConfig, progress: bool, workers: int | None
) -> tuple[Path, dict[str, np.ndarray]]:
    if split not in SPLITS:
        raise DatasetError(f"synthetic: unknown split {split!r}; the synthetic dataset has splits {list(SPLITS)}")
    split_dir = _split_dir(root, config, split)
    try:
        (split_dir / "images").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DatasetError(
            f"synthetic: cannot create the render cache {str(split_dir)!r} under data.root={str(root)!r} "
            f"({type(e).__name__}: {e.strerror or e}); data.root is the folder the synthetic renders are cached in "
            "(default ${paths.cache_dir}/synthetic; HANDPOSE_CACHE moves paths.cache_dir): set it to a writable "
            "folder"
        ) from e
    ann = _load_annotations(split_dir)
    have = len(ann.get("joints3d", []))
    if have >= num_samples:
        return split_dir, ann
    from tqdm.auto import tqdm

    todo = list(range(have, num_samples))
    workers = min(os.cpu_count() or 1, 8) if workers is None else max(1, int(workers))
    chunks = [todo[i : i + _CHUNK] for i in range(0, len(todo), _CHUNK)]
    results: list[list[dict[str, np.ndarray]] | None] = [None] * len(chunks)
    bar = tqdm(total=len(todo), desc=f"rendering synthetic {split} (cached for next time)", disable=not progress, unit="img")
    if workers > 1 and len(todo) > 2 * _CHUNK:
        if getattr(mp.current_process(), "_inheriting", False):
            # A worker re-running an unguarded main script got here: stop it at once (its parent then renders in
            # one process) rather than render the whole split again inside the worker.
            raise RuntimeError("handpose: a spawned worker process re-ran its parent's main script up to synthetic "
                               "rendering; the parent renders in one process instead")  # fmt: skip
        reason = spawn_blocker()
        if reason is None:
            _render_parallel(str(split_dir), config, split, chunks, results, workers, bar)
        else:
            log.warning("synthetic %s: rendering %d samples in this one process instead of %d worker processes: %s",
                        split, len(todo), workers, reason)  # fmt: skip
    for i, idx in enumerate(chunks):
        if results[i] is None:
            results[i] = _render_chunk(str(split_dir), config, split, idx)
            bar.update(len(idx))
    bar.close()
    new = {k: np.stack([r[k] for part in results for r in part]) for k in _ARRAY_KEYS}  # type: ignore[union-attr]
    merged = {k: np.concatenate([ann[k], new[k]]) if have else new[k] for k in _ARRAY_KEYS}
    # Atomic (a temporary file renamed into place): an interrupted run leaves the previous annotations intact, and
    # the annotations are written after every image they describe.
    atomic_save(split_dir / "annotations.npz", lambda fh: np.savez(fh, **merged))
    atomic_write_json(split_dir / "config.json", asdict(config))
    return split_dir, merged


def _render_parallel(
    split_dir: str,
    config: SyntheticConfig,
    split: str,
    chunks: list[list[int]],
    results: list[list[dict[str, np.ndarray]] | None],
    workers: int,
    bar: Any,
) -> None:
    """Render ``chunks`` in ``workers`` spawned processes into ``results`` — the pool of the innermost
    :func:`shared_render_pool` block where there is one (kept open for the next split), else a pool of its own;
    when the pool cannot start or a worker dies, warn once and return with the unfinished chunks left ``None`` (the
    caller renders those itself; a broken shared pool is shut and not reused)."""
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    def fall_back(exc: BaseException, what: str) -> None:
        left = sum(len(c) for c, r in zip(chunks, results) if r is None)
        log.warning("synthetic %s: %s (%s: %s); rendering the remaining %d samples in this one process",
                    split, what, type(exc).__name__, str(exc).splitlines()[0] if str(exc) else "", left)  # fmt: skip

    shared = _SHARED_POOLS[-1] if _SHARED_POOLS else None
    pool = shared.get(workers) if shared is not None else None
    if pool is None:
        try:
            pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
        except (OSError, ImportError, NotImplementedError, RuntimeError, AssertionError, ValueError) as exc:
            fall_back(exc, f"{workers} worker processes cannot be created here")
            return
        if shared is not None:
            shared[workers] = pool
    broken = False
    try:
        try:
            futures = {pool.submit(_render_chunk, split_dir, config, split, idx): i for i, idx in enumerate(chunks)}
        except (BrokenProcessPool, OSError, RuntimeError, AssertionError) as exc:
            broken = True
            fall_back(exc, "worker processes cannot start here")
            return
        try:
            for fut in as_completed(futures):
                i = futures[fut]
                results[i] = fut.result()
                bar.update(len(chunks[i]))
        except BrokenProcessPool as exc:
            broken = True
            fall_back(exc, "a worker process died before finishing")
            for fut in futures:
                fut.cancel()
    finally:
        if shared is None or broken:  # a pool of its own, or a shared one that broke: shut it (not reused)
            if shared is not None:
                shared.pop(workers, None)
            pool.shutdown()


#: The innermost :func:`shared_render_pool` block's pools, by worker count (a stack: blocks may nest).
_SHARED_POOLS: list[dict[int, Any]] = []


@contextlib.contextmanager
def shared_render_pool() -> Iterator[None]:
    """Within this block, the parallel renders of one worker count share one pool of worker processes (started on
    first need, shut down when the block ends) instead of each starting its own. Splits rendered one after the
    other — train, val, test, as the data module prepares them — then pay the workers' start-up (a spawned process
    imports torch and builds the generator, several seconds) once instead of once per split."""
    pools: dict[int, Any] = {}
    _SHARED_POOLS.append(pools)
    try:
        yield
    finally:
        _SHARED_POOLS.remove(pools)
        for pool in pools.values():
            pool.shutdown()


def read(
    root: str,
    split: str,
    num_samples: int | None = None,
    progress: bool = True,
    render_workers: int | None = None,
    labels: str = "annotated",
    **options: Any,
) -> list[HandRecord]:
    """Records of the synthetic ``split``, rendered on first use (``render_workers`` processes, default all cores).

    ``num_samples`` defaults to :data:`DEFAULT_SIZES`; ``labels`` is ``"annotated"`` (keypoints as a dataset would
    annotate them, :mod:`handpose.data.annotation`) or ``"model"`` (the hand model's own joints, the control); both
    come from the same renders. ``options`` are :class:`SyntheticConfig` fields.
    """
    if labels not in LABELS:
        raise DatasetError(f"synthetic: data.reader_options.labels must be one of {LABELS}, got {labels!r}")
    valid = set(SyntheticConfig.__dataclass_fields__)
    unknown = set(options) - valid
    if unknown:
        raise DatasetError(f"synthetic: unknown option(s) {sorted(unknown)} in data.reader_options; valid options "
                           f"are {sorted(valid | {'labels', 'render_workers', 'progress'})} (and data.num_samples "
                           "sets the split sizes)")  # fmt: skip
    options = {k: tuple(v) if isinstance(v, list) else v for k, v in options.items()}
    try:
        config = SyntheticConfig(**options)
        config.fingerprint()
    except DatasetError:
        raise
    except (TypeError, ValueError) as e:  # e.g. a value json cannot fingerprint
        raise DatasetError(f"synthetic: data.reader_options {options} cannot configure the renderer ({e})") from e
    n = DEFAULT_SIZES.get(split, 0) if num_samples is None else int(num_samples)
    split_dir, ann = _ensure(root, split, n, config, progress=progress, workers=render_workers)
    suffix = "" if labels == "annotated" else "_model"
    records = []
    for i in range(n):
        records.append(
            HandRecord(
                image_path=str(split_dir / "images" / f"{i:06d}.jpg"),
                joints2d=ann["joints2d" + suffix][i],
                joints3d=ann["joints3d" + suffix][i],
                valid2d=np.ones(21, bool),
                valid3d=np.ones(21, bool),
                K=ann["K"][i],
                is_left=bool(ann["is_left"][i]),
                meta={
                    "dataset": "synthetic",
                    "sequence": split,
                    "frame": i,
                    "hand_pose": ann["hand_pose"][i],
                    "betas": ann["betas"][i],
                    "global_orient": ann["global_orient"][i],
                    "labels": labels,
                },
                visible=ann["visible" + suffix][i],
                # Both conventions crop around the annotated keypoints: the same images, only the labels differ.
                crop2d=ann["joints2d"][i],
            )
        )
    return records
