"""RHD — Rendered Hand Pose Dataset v1.1 (Zimmermann & Brox, ICCV 2017), read from its official files.

Layout (the dataset's README and Zimmermann & Brox's ``hand3d`` loader)::

    RHD_published_v2/
      training/    color/00000.png … 41257.png   depth/   mask/   anno_training.pickle
      evaluation/  color/00000.png … 02727.png   depth/   mask/   anno_evaluation.pickle

``anno_<split>.pickle`` is a dict ``{sample_id: {"xyz": (42, 3) m, "uv_vis": (42, 3), "K": (3, 3)}}``; rows 0–20 are
the left hand, 21–41 the right, each ``wrist, thumb tip→MCP, index tip→MCP, middle, ring, little``. Conversions:
metres → mm, per-hand order → canonical (``RAW_TO_CANONICAL``). ``xyz`` is already in the colour camera (the README
says "world", but ``uv = proj(K·xyz)`` holds, so the camera frame is what the file contains). ``joints2d`` is the
file's ``uv`` (it equals the projection up to the renderer's rounding).

Hands (``hands``):

- ``"dominant"`` (default; the evaluation protocol of Zimmermann & Brox, Ge et al., BiHand): one record per image,
  the hand with more mask pixels (left ids 2–17, right ids 18–33); left only if **strictly** larger. This reads each
  mask PNG — the only image decoding these readers do (≈1 s for the 2 728 evaluation masks; training masks take
  proportionally longer, so prefer ``"both"`` for training).
- ``"both"``: one record per hand with at least ``min_visible`` visible keypoints (training; no mask decoding).

Annotation and visibility: RHD is rendered, so all 21 keypoints of a hand carry exact 3D and 2D labels whether or
not they are seen; ``uv_vis[:, 2]`` says whether a keypoint is *visible*. So ``valid2d = valid3d`` = all True and
``visible = uv_vis[:, 2] == 1``. Zimmermann & Brox's evaluation counts only the visible keypoints of every dominant
test hand, aligned with the ground-truth root: the data config selects that with ``eval_count: visible``; losses
use every annotated keypoint.

Splits: ``test`` = ``evaluation`` (2 728 images); ``train``/``val`` are carved from ``training``: ``val`` is the last
``val_fraction`` of the sorted training ids (a contiguous block rather than random ids, so neighbouring renders of
the same clip do not leak across), ``train`` the rest. RHD itself defines no validation split (UNVERIFIED whether
ids are ordered by character/action).

UNVERIFIED: array dtypes and pickle protocol (read with ``encoding="latin1"`` so Python-2 pickles of numpy arrays
load too); the README's "world frame" wording (treated as the camera frame, see above).
"""

from __future__ import annotations

import logging
import os
import pickle

import numpy as np

from handpose.data.readers import common
from handpose.data.record import DatasetError, HandRecord

logger = logging.getLogger(__name__)

NAME = "rhd"
SPLITS: tuple[str, ...] = ("train", "val", "test")
URL = "https://lmb.informatik.uni-freiburg.de/resources/datasets/RenderedHandposeDataset.en.html"
LAYOUT = """\
RHD_published_v2/
  training/    color/00000.png …  depth/  mask/  anno_training.pickle
  evaluation/  color/00000.png …  depth/  mask/  anno_evaluation.pickle"""

#: ``canonical[i] = raw_hand[RAW_TO_CANONICAL[i]]`` for one hand's 21 rows (right hand: rows + 21).
RAW_TO_CANONICAL: tuple[int, ...] = (0, 4, 3, 2, 1, 8, 7, 6, 5, 12, 11, 10, 9, 16, 15, 14, 13, 20, 19, 18, 17)
LEFT_MASK_IDS = range(2, 18)
RIGHT_MASK_IDS = range(18, 34)
HANDS = ("dominant", "both")


def load_annotations(path: str) -> dict[int, dict[str, np.ndarray]]:
    """Load and validate ``anno_<split>.pickle`` → ``{id: {"xyz": (42, 3), "uv_vis": (42, 3), "K": (3, 3)}}``."""
    if not os.path.isfile(path):
        raise DatasetError(f"{NAME}: annotation file {path!r} not found; re-extract RHD_v1-1.zip from {URL} (each "
                           "split folder holds anno_<split>.pickle next to color/, depth/, mask/).")
    try:
        with open(path, "rb") as f:
            anno = pickle.load(f, encoding="latin1")
    except Exception as e:  # unpickling errors come in many types (UnpicklingError, EOFError, ValueError, ...)
        raise common.corrupt_file(NAME, path, e, "the official pickled dict {sample_id: {'xyz', 'uv_vis', 'K'}}",
                                  URL) from e
    if not isinstance(anno, dict) or not anno:
        raise DatasetError(f"{NAME}: {path!r} holds a {type(anno).__name__}; expected a non-empty dict "
                           "{sample_id: {'xyz': (42,3), 'uv_vis': (42,3), 'K': (3,3)}}.")
    shapes = {"xyz": (42, 3), "uv_vis": (42, 3), "K": (3, 3)}
    out: dict[int, dict[str, np.ndarray]] = {}
    for key, value in anno.items():
        if not isinstance(value, dict) or any(k not in value for k in shapes):
            got = sorted(value) if isinstance(value, dict) else type(value).__name__
            raise DatasetError(f"{NAME}: {path!r} sample {key!r}: expected a dict with keys {sorted(shapes)}, "
                               f"got {got}")
        entry = {}
        for k, shape in shapes.items():
            try:
                arr = np.asarray(value[k], dtype=np.float64)
            except (TypeError, ValueError) as e:
                raise DatasetError(f"{NAME}: {path!r} sample {key!r} key {k!r}: not numeric ({e})") from e
            if arr.shape != shape or not np.isfinite(arr).all():
                raise DatasetError(f"{NAME}: {path!r} sample {key!r} key {k!r}: expected finite {shape}, got "
                                   f"shape {arr.shape}")
            entry[k] = arr
        try:
            out[int(key)] = entry
        except (TypeError, ValueError) as e:
            raise DatasetError(f"{NAME}: {path!r}: sample id {key!r} is not an integer") from e
    return out


def mask_areas(mask_path: str) -> tuple[int, int]:
    """Pixel counts ``(left, right)`` of the two hands in an RHD mask PNG (ids 2–17 left, 18–33 right)."""
    import cv2  # local: only the dominant-hand rule decodes images

    mask = cv2.imread(mask_path, cv2.IMREAD_UNCHANGED)
    if mask is None:
        raise DatasetError(f"{NAME}: mask {mask_path!r} cannot be decoded; expected an 8-bit PNG of class ids")
    if mask.ndim == 3:  # some copies store the ids in all three channels
        mask = mask[..., 0]
    counts = np.bincount(mask.ravel().astype(np.int64), minlength=34)
    return int(counts[LEFT_MASK_IDS.start : LEFT_MASK_IDS.stop].sum()), int(
        counts[RIGHT_MASK_IDS.start : RIGHT_MASK_IDS.stop].sum()
    )


def read(
    root: str,
    split: str,
    hands: str = "dominant",
    val_fraction: float = 0.05,
    min_visible: int = 1,
    skip_missing_images: bool = False,
) -> list[HandRecord]:
    """Read one RHD split as ``HandRecord``s.

    Args:
        root: ``RHD_published_v2`` (or its parent).
        split: ``"train"``, ``"val"`` (both from ``training/``) or ``"test"`` (``evaluation/``).
        hands: ``"dominant"`` (one hand per image, by mask area) or ``"both"`` (see module docstring).
        val_fraction: fraction of training ids (the last ones) held out as ``val``.
        min_visible: with ``hands="both"``, drop hands with fewer visible keypoints (hands outside the view).
        skip_missing_images: drop samples whose colour image (or, for ``"dominant"``, mask) is missing.

    Returns:
        records with ``joints3d`` ``(21, 3)`` mm (camera frame), ``joints2d`` ``(21, 2)`` px in the 320×320 image,
        all joints annotated, ``visible`` ``(21,)`` from ``uv_vis``, the per-sample ``K``, and ``meta``:
        ``dataset``, ``sequence`` (``training``/``evaluation``), ``frame``
        (sample id), ``hand``, ``root_original="wrist"``, ``palm_mm`` ``(3,)`` = ½(wrist + middle MCP) (the palm
        root of Zimmermann & Brox), ``palm_uv``, ``mask_path``, ``depth_path`` and, for
        ``"dominant"``, ``mask_area`` = (left, right) pixels.
    """
    common.check_split(NAME, split, SPLITS)
    if hands not in HANDS:
        raise DatasetError(f"{NAME}: {common.option_key('hands')} (or data.split_reader_options.{split}.hands) must "
                           f"be one of {HANDS}, got {hands!r}")
    val_fraction = common.check_fraction(NAME, "val_fraction", val_fraction)
    folder = "evaluation" if split == "test" else "training"
    root = common.resolve_root(NAME, root, (folder,), LAYOUT, URL, nested=("RHD_published_v2",))
    split_dir = os.path.join(root, folder)
    anno_file = os.path.join(split_dir, f"anno_{folder}.pickle")
    anno = load_annotations(anno_file)
    color_dir = os.path.join(split_dir, "color")
    n_images = common.count_images(color_dir, "", (".png",))
    common.check_no_extra_images(NAME, anno_file, len(anno), color_dir, n_images, "colour PNGs")

    ids = sorted(anno)
    if split != "test":
        n_val = int(round(val_fraction * len(ids)))
        if split == "val" and n_val == 0:
            raise DatasetError(f"{NAME}: split 'val' is empty (val_fraction={val_fraction} of {len(ids)} training "
                               f"ids); set a larger {common.option_key('val_fraction')}, or data.val_split=null to "
                               "train without validation")
        ids = ids[len(ids) - n_val :] if split == "val" else ids[: len(ids) - n_val]

    check = common.ImageCheck(NAME, skip_missing_images, logger)
    image_paths = [os.path.join(color_dir, f"{i:05d}.png") for i in ids]
    mask_paths = [os.path.join(split_dir, "mask", f"{i:05d}.png") for i in ids]
    context = f"{anno_file!r} has {len(anno)} samples, {color_dir!r} holds {n_images} colour PNGs"
    # The dominant-hand rule needs each sample's mask as much as its image.
    ok = check.present(image_paths, context, extra=(mask_paths,) if hands == "dominant" else ())

    records: list[HandRecord] = []
    for k in np.flatnonzero(ok):
        sid = ids[k]
        entry = anno[sid]
        areas = None
        if hands == "dominant":
            areas = mask_areas(mask_paths[k])
            sides = [areas[0] > areas[1]]  # left only if strictly larger (Zimmermann & Brox)
        else:
            sides = [True, False]
        for is_left in sides:
            rows = np.asarray(RAW_TO_CANONICAL) + (0 if is_left else 21)
            xyz = entry["xyz"][rows] * 1000.0
            uv = entry["uv_vis"][rows, :2]
            visible = entry["uv_vis"][rows, 2] == 1
            if hands == "both" and visible.sum() < min_visible:
                continue
            annotated = np.ones(21, dtype=bool)
            palm = 0.5 * (xyz[0] + xyz[9])
            meta = {
                "dataset": NAME,
                "sequence": folder,
                "frame": int(sid),
                "hand": "left" if is_left else "right",
                "root_original": "wrist",
                "palm_mm": palm.astype(np.float32),
                "palm_uv": common.project(palm, entry["K"]).astype(np.float32),
                "mask_path": mask_paths[k],
                "depth_path": os.path.join(split_dir, "depth", f"{sid:05d}.png"),
            }
            if areas is not None:
                meta["mask_area"] = areas
            records.append(
                HandRecord(
                    image_path=image_paths[k],
                    joints2d=uv,
                    joints3d=xyz,
                    valid2d=annotated,
                    valid3d=annotated.copy(),
                    K=entry["K"],
                    is_left=is_left,
                    meta=meta,
                    visible=visible,
                )
            )
    check.report(split)
    return records
