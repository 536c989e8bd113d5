"""STB — Stereo Hand Pose Tracking Benchmark (Zhang et al., ICIP 2017), read from its official files.

Layout (official, from the dataset's README at https://github.com/zhjwustc/icip17_stereo_hand_pose_dataset)::

    STB/
      images/B1Counting/  SK_color_<i>.png  SK_depth_<i>.png  BB_left_<i>.png  BB_right_<i>.png   i = 0..1499
      images/B1Random/ … images/B6Random/                       (12 sequence folders)
      labels/B1Counting_SK.mat  B1Counting_BB.mat  …             (variable ``handPara``, (3, 21, 1500) mm)

Conversions done here (once, when the records are read):

- joint order: raw ``palm, little MCP→tip, ring, middle, index, thumb`` → canonical (``RAW_TO_CANONICAL``);
- frame: ``*_SK.mat`` is in the RealSense *depth* camera; ``X_colour = Rᵀ (X_depth − t)`` with the official rotation
  vector / translation (camera ``sk_color``). ``*_BB.mat`` is in the left Bumblebee camera (``bb_left``); the right
  camera is the left one shifted by the 120.054 mm baseline, ``X_right = X_left − (120.054, 0, 0)`` (``bb_right``;
  rectified pair, so no rotation — as Zimmermann & Brox's ``hand3d`` loader does);
- root: STB annotates the **palm centre**, not the wrist. The wrist is made by ``wrist_rule`` and the palm is kept in
  ``meta["palm_mm"]`` (same camera frame) so the palm-root protocol (Zimmermann & Brox) stays available;
- 2D: ``joints2d`` is the pinhole projection of ``joints3d`` with the chosen camera's ``K`` (STB has no 2D labels).

All hands are left hands, all 21 joints are annotated (no visibility flags).

Splits (the standard protocol of Zhang et al. 2017, as Ge et al. CVPR'19, BiHand (Yang et al. BMVC'20) and
Minimal-Hand (Zhou et al. CVPR'20) use it): ``test`` = B1Counting + B1Random; training data = B2–B6 × {Counting,
Random}. STB has no validation split, so ``val`` is carved from the training sequences, deterministically and
disjoint from ``train``: in every training sequence of ``n`` frames the **last** ``ceil(val_fraction · n)`` frames
(one contiguous block; 150 of 1500 at the default 0.1) are ``val`` and the frames before them ``train``. One block per
sequence, not scattered frames, because neighbouring video frames are nearly identical: a block touches ``train`` at
one frame boundary only. Every background (B2–B6) and both motion types appear in ``val``; ``train ∪ val`` is all of
B2–B6. The block is chosen by frame index in the label file, before any missing image is skipped, so the split does
not depend on which images are present. ``val_fraction=0`` trains on every B2–B6 frame (then ``val`` is an error).

UNVERIFIED choices: ``handPara`` dtype (read as float64 then float32); the SK depth image size (not used); the right
BB camera having no rotation relative to the left one.
"""

from __future__ import annotations

import logging
import math
import os

import numpy as np
import scipy.io
from scipy.spatial.transform import Rotation

from handpose.data.readers import common
from handpose.data.record import DatasetError, HandRecord

logger = logging.getLogger(__name__)

NAME = "stb"
SPLITS: tuple[str, ...] = ("train", "val", "test")
URL = "https://github.com/zhjwustc/icip17_stereo_hand_pose_dataset (Dropbox/BaiduPan links in its README)"
LAYOUT = """\
STB/
  images/
    B1Counting/  SK_color_0.png … SK_color_1499.png  SK_depth_<i>.png  BB_left_<i>.png  BB_right_<i>.png
    B1Random/ … B6Counting/  B6Random/
  labels/
    B1Counting_SK.mat  B1Counting_BB.mat  …  B6Random_SK.mat  B6Random_BB.mat"""

SEQUENCES: tuple[str, ...] = tuple(f"B{b}{kind}" for b in range(1, 7) for kind in ("Counting", "Random"))
TEST_SEQUENCES: tuple[str, ...] = ("B1Counting", "B1Random")
TRAIN_SEQUENCES: tuple[str, ...] = tuple(s for s in SEQUENCES if s not in TEST_SEQUENCES)
#: Share of every training sequence held out (its last frames) as ``val``.
DEFAULT_VAL_FRACTION = 0.1

#: ``canonical[i] = raw[RAW_TO_CANONICAL[i]]``; raw 0 is the palm centre (canonical 0 until the wrist rule runs).
RAW_TO_CANONICAL: tuple[int, ...] = (0, 17, 18, 19, 20, 13, 14, 15, 16, 9, 10, 11, 12, 5, 6, 7, 8, 1, 2, 3, 4)

#: Official intrinsics (README of the STB repository).
K_BB = np.array([[822.79041, 0.0, 318.47345], [0.0, 822.79041, 250.31296], [0.0, 0.0, 1.0]])
K_SK_COLOR = np.array([[607.92271, 0.0, 314.78337], [0.0, 607.88192, 236.42484], [0.0, 0.0, 1.0]])
K_SK_DEPTH = np.array([[475.62768, 0.0, 336.41179], [0.0, 474.77709, 238.77962], [0.0, 0.0, 1.0]])
BB_BASELINE_MM = 120.054
#: Colour → depth camera: X_depth = R · X_colour + t (Rodrigues vector, mm).
SK_ROTVEC = np.array([0.00531, -0.01196, 0.00301])
SK_T_MM = np.array([-24.0381, -0.4563, -1.2326])

CAMERAS = {
    # camera: (label file suffix, image prefix, K)
    "sk_color": ("SK", "SK_color", K_SK_COLOR),
    "bb_left": ("BB", "BB_left", K_BB),
    "bb_right": ("BB", "BB_right", K_BB),
}
WRIST_RULES = ("ring_mcp", "middle_mcp_2.2")


def palm_to_wrist(joints: np.ndarray, rule: str = "ring_mcp") -> np.ndarray:
    """Wrist from STB's palm centre.

    Args:
        joints: ``(..., 21, 3)`` canonical order with the **palm centre** at index 0 (mm).
        rule: ``"ring_mcp"`` — ``2·palm − ring_MCP`` (Zimmermann & Brox with ``use_wrist_coord``, Ge et al., Minimal
            Hand); ``"middle_mcp_2.2"`` — ``middle_MCP + 2.2·(palm − middle_MCP)`` (BiHand).

    Returns:
        ``(..., 3)`` wrist position (mm).
    """
    palm = joints[..., 0, :]
    if rule == "ring_mcp":
        return 2.0 * palm - joints[..., 13, :]
    if rule == "middle_mcp_2.2":
        return joints[..., 9, :] + 2.2 * (palm - joints[..., 9, :])
    raise DatasetError(f"{NAME}: {common.option_key('wrist_rule')} must be one of {WRIST_RULES}, got {rule!r}")


def load_hand_para(path: str) -> np.ndarray:
    """Read ``handPara`` from an STB label file → ``(N, 21, 3)`` float64 mm in raw joint order."""
    if not os.path.isfile(path):
        raise DatasetError(f"{NAME}: label file {path!r} not found; expected one per sequence and camera rig "
                           f"(labels/<sequence>_SK.mat and _BB.mat). Re-extract the labels folder (from {URL}).")
    try:
        mat = scipy.io.loadmat(path)
    except NotImplementedError as e:  # scipy's answer to a MATLAB v7.3 (HDF5) file
        raise DatasetError(f"{NAME}: {path!r} is a MATLAB v7.3 file ({e}); expected the official MATLAB v5 label "
                           f"file with the variable 'handPara' of shape (3, 21, N). Use the labels from {URL}.") from e
    except Exception as e:  # a cut or damaged file: MatReadError, OSError, IndexError, ValueError, zlib.error, ...
        raise common.corrupt_file(
            NAME, path, e, "a MATLAB v5 .mat file with the variable 'handPara' of shape (3, 21, N) in mm", URL
        ) from e
    if "handPara" not in mat:
        keys = sorted(k for k in mat if not k.startswith("__"))
        raise DatasetError(f"{NAME}: {path!r} has no variable 'handPara' (found {keys}); expected the official "
                           "label file with handPara of shape (3, 21, N) in mm.")
    para = np.asarray(mat["handPara"])
    if para.ndim != 3 or para.shape[:2] != (3, 21) or not np.issubdtype(para.dtype, np.number):
        raise DatasetError(f"{NAME}: {path!r}: handPara has shape {para.shape} dtype {para.dtype}; expected "
                           "numeric (3, 21, N) = xyz × joint × frame in mm.")
    para = para.astype(np.float64).transpose(2, 1, 0)
    if not np.isfinite(para).all():
        raise DatasetError(f"{NAME}: {path!r}: handPara contains NaN/Inf; STB labels every joint of every frame.")
    return para


def val_frame_count(n: int, val_fraction: float) -> int:
    """Frames of an ``n``-frame training sequence that go to ``val``: ``ceil(val_fraction · n)`` (0 when 0)."""
    return min(n, math.ceil(val_fraction * n - 1e-9)) if val_fraction > 0 else 0


def _frames(split: str, n: int, val_fraction: float) -> range:
    """Frame indices of one sequence that belong to ``split`` (test sequences are read whole)."""
    if split == "test":
        return range(n)
    n_val = val_frame_count(n, val_fraction)
    return range(n - n_val, n) if split == "val" else range(n - n_val)


def read(
    root: str,
    split: str,
    camera: str = "sk_color",
    wrist_rule: str = "ring_mcp",
    val_fraction: float = DEFAULT_VAL_FRACTION,
    skip_missing_images: bool = False,
) -> list[HandRecord]:
    """Read one STB split as ``HandRecord``s (one per frame, left hands, all 21 joints valid).

    Args:
        root: the STB folder holding ``images/`` and ``labels/``.
        split: ``"train"``, ``"val"`` or ``"test"`` (see the module docstring for the sequences of each).
        camera: ``"sk_color"`` (RealSense colour, 1500 frames per sequence, used by BiHand / Ge et al. / Minimal Hand),
            ``"bb_left"`` or ``"bb_right"`` (Bumblebee stereo images; Zimmermann & Brox evaluate on both).
        wrist_rule: how the wrist is made from the palm centre, see :func:`palm_to_wrist`.
        val_fraction: share of every training sequence (its last frames, one contiguous block) held out as
            ``val``; ``0`` trains on all of B2–B6 and leaves no ``val``. See the module docstring for the rule.
        skip_missing_images: drop frames whose image is missing (logged) instead of raising.

    Returns:
        records with ``joints3d`` ``(21, 3)`` mm in the chosen camera's frame, ``joints2d`` ``(21, 2)`` px in its
        640×480 image, ``K`` of that camera, and ``meta``: ``dataset``, ``sequence``, ``frame`` (int), ``camera``,
        ``wrist_rule``, ``root_original="palm"``, ``palm_mm`` ``(3,)``, ``palm_uv`` ``(2,)``, ``label_file`` and,
        for ``sk_color``, ``depth_path``.
    """
    common.check_split(NAME, split, SPLITS)
    if camera not in CAMERAS:
        raise DatasetError(f"{NAME}: {common.option_key('camera')} must be one of {tuple(CAMERAS)}, got {camera!r}")
    if wrist_rule not in WRIST_RULES:
        raise DatasetError(f"{NAME}: {common.option_key('wrist_rule')} must be one of {WRIST_RULES}, got "
                           f"{wrist_rule!r}")
    val_fraction = common.check_fraction(NAME, "val_fraction", val_fraction)
    if split == "val" and val_fraction == 0:
        raise DatasetError(f"{NAME}: split 'val' is empty because {common.option_key('val_fraction')} is 0 (every "
                           f"B2–B6 frame trains); set it to e.g. {DEFAULT_VAL_FRACTION}, or data.val_split=null to "
                           "train without validation")
    sequences = TEST_SEQUENCES if split == "test" else TRAIN_SEQUENCES
    root = common.resolve_root(NAME, root, ("images", "labels"), LAYOUT, URL, nested=("STB",))

    suffix, prefix, K = CAMERAS[camera]
    R_c2d = Rotation.from_rotvec(SK_ROTVEC).as_matrix()
    check = common.ImageCheck(NAME, skip_missing_images, logger)
    records: list[HandRecord] = []
    for seq in sequences:
        label_file = os.path.join(root, "labels", f"{seq}_{suffix}.mat")
        raw = load_hand_para(label_file)  # (N, 21, 3) raw order, mm
        n = raw.shape[0]
        joints = raw[:, RAW_TO_CANONICAL, :]
        if camera == "sk_color":
            # Row-vector form of X_c = Rᵀ (X_d − t): (X_d − t) @ R.
            joints = (joints - SK_T_MM) @ R_c2d
        elif camera == "bb_right":
            joints = joints - np.array([BB_BASELINE_MM, 0.0, 0.0])
        palm = joints[:, 0, :].copy()
        joints[:, 0, :] = palm_to_wrist(joints, wrist_rule)
        uv = common.project(joints, K)
        palm_uv = common.project(palm, K)

        image_dir = os.path.join(root, "images", seq)
        n_images = common.count_images(image_dir, prefix + "_", (".png",))
        common.check_no_extra_images(NAME, label_file, n, image_dir, n_images, f"{prefix}_*.png images")
        paths = [os.path.join(image_dir, f"{prefix}_{i}.png") for i in range(n)]
        frames = _frames(split, n, float(val_fraction))
        ok = check.present([paths[i] for i in frames],
                           f"{label_file!r} has {n} frames, {image_dir!r} holds {n_images} {prefix} images")
        valid = np.ones(21, dtype=bool)
        for i in (frames[k] for k in np.flatnonzero(ok)):
            meta = {
                "dataset": NAME,
                "sequence": seq,
                "frame": int(i),
                "camera": camera,
                "wrist_rule": wrist_rule,
                "root_original": "palm",
                "palm_mm": palm[i].astype(np.float32),
                "palm_uv": palm_uv[i].astype(np.float32),
                "label_file": label_file,
            }
            if camera == "sk_color":
                meta["depth_path"] = os.path.join(image_dir, f"SK_depth_{i}.png")
            records.append(
                HandRecord(
                    image_path=paths[i],
                    joints2d=uv[i],
                    joints3d=joints[i],
                    valid2d=valid.copy(),
                    valid3d=valid.copy(),
                    K=K.copy(),
                    is_left=True,
                    meta=meta,
                )
            )
    check.report(split)
    return records
