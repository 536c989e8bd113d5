"""MPII+NZSL — CMU "Hands with Manual Keypoint Annotations" (Simon et al., CVPR 2017), ``hand_labels.zip``.

Layout (the CMU hand database page, as the Minimal-Hand-pytorch and mmpose loaders read it)::

    hand_labels/
      manual_train/  <stem>.jpg  <stem>.json     (1 912 hands)
      manual_test/   <stem>.jpg  <stem>.json     (846 hands)

One JSON per hand (``hand_pts`` 21×3 = x, y in full-image pixels and a 1/0 "valid" flag; ``is_left``; ``head_size``
etc.), next to the full original frame with the same stem. The point order is the canonical one (identity map).
2D only: ``joints3d=None``, ``K=None``, ``valid3d`` all False.

Splits: ``test`` = ``manual_test``; ``train``/``val`` are carved from ``manual_train``: a hand goes to ``val`` when a
CRC32 hash of its *image key* is below ``val_fraction``. The key is the stem without the ``_<person>_<l|r>`` suffix
(``000015774_01_l`` → ``000015774``), so both hands and all people of one photo land in the same split, and the split
does not change when files are listed in another order. (NZSL stem pattern UNVERIFIED: a stem that does not end in
``_<digits>_<l|r>`` uses the stem minus a trailing ``_l``/``_r``, else the whole stem.)

``meta["head_size"]`` is the PCKh normaliser in pixels (mmpose PCKh@0.7); UNVERIFIED whether it is the head box
height or its larger side (identical in the samples seen). Files without it get ``None`` (logged).
"""

from __future__ import annotations

import json
import logging
import os
import re

import numpy as np

from handpose.data.readers import common
from handpose.data.record import DatasetError, HandRecord

logger = logging.getLogger(__name__)

NAME = "mpii_nzsl"
SPLITS: tuple[str, ...] = ("train", "val", "test")
URL = "http://domedb.perception.cs.cmu.edu/handdb.html (archive hand_labels.zip)"
LAYOUT = """\
hand_labels/
  manual_train/  000015774_01_l.jpg  000015774_01_l.json  …
  manual_test/   000648952_02_l.jpg  000648952_02_l.json  …"""

_STEM = re.compile(r"^(?P<image>.+?)_(?P<person>\d+)_(?P<side>[lr])$")
OPTIONAL_KEYS = ("head_box", "hand_box_center", "is_mpii", "mpii_image", "mpii_annorect_idx", "mpii_body_pts")


def image_key(stem: str) -> str:
    """The photo a hand comes from: ``"000015774_01_l"`` → ``"000015774"`` (groups hands for the val split)."""
    m = _STEM.match(stem)
    if m:
        return m.group("image")
    return re.sub(r"_[lr]$", "", stem)


def load_hand_json(path: str) -> dict:
    """Load one CMU hand JSON and check ``hand_pts`` ``(21, 3)`` and ``is_left``."""
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except OSError as e:
        raise DatasetError(f"{NAME}: cannot read annotation file {path!r} ({e}); restore it or re-extract "
                           f"hand_labels.zip from {URL}") from e
    except ValueError as e:  # JSONDecodeError, UnicodeDecodeError
        raise common.corrupt_file(NAME, path, e, "a CMU hand_labels JSON object with the keys hand_pts (21x3), "
                                  "is_left and head_size", URL) from e
    if not isinstance(data, dict) or "hand_pts" not in data or "is_left" not in data:
        keys = sorted(data) if isinstance(data, dict) else type(data).__name__
        raise DatasetError(f"{NAME}: {path!r}: expected keys 'hand_pts' (21x3) and 'is_left' (0/1), got {keys}")
    try:
        pts = np.asarray(data["hand_pts"], dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{NAME}: {path!r}: 'hand_pts' is not a numeric 21x3 list ({e})") from e
    if pts.shape != (21, 3):
        raise DatasetError(f"{NAME}: {path!r}: 'hand_pts' has shape {pts.shape}; expected 21 rows of [x, y, valid]")
    if data["is_left"] not in (0, 1):  # True/False compare equal to 1/0
        raise DatasetError(f"{NAME}: {path!r}: 'is_left' is {data['is_left']!r}; expected 0 or 1")
    data["hand_pts"] = pts
    return data


def read(
    root: str,
    split: str,
    val_fraction: float = 0.1,
    skip_missing_images: bool = False,
) -> list[HandRecord]:
    """Read one MPII+NZSL split as 2D-only ``HandRecord``s (one per JSON, in sorted file order).

    Args:
        root: ``hand_labels`` (or its parent).
        split: ``"train"``, ``"val"`` (both from ``manual_train``) or ``"test"`` (``manual_test``).
        val_fraction: expected fraction of training photos held out as ``val`` (hash-based, see module docstring).
        skip_missing_images: drop hands whose ``.jpg`` is missing (logged) instead of raising.

    Returns:
        records with ``joints2d`` ``(21, 2)`` px in the full original image (invalid joints set to 0),
        ``valid2d = hand_pts[:, 2] == 1``, ``joints3d=None``, ``K=None``, and ``meta``: ``dataset``, ``sequence``
        (folder), ``frame`` (stem), ``image_key``, ``head_size`` (px or None), ``source`` (``mpii``/``nzsl``/None),
        ``json_path`` and, when present, ``head_box`` ``(2, 2)``, ``hand_box_center`` ``(2,)``, ``is_mpii``,
        ``mpii_image``, ``mpii_annorect_idx``, ``mpii_body_pts`` ``(16, 3)``.
    """
    common.check_split(NAME, split, SPLITS)
    val_fraction = common.check_fraction(NAME, "val_fraction", val_fraction)
    folder = "manual_test" if split == "test" else "manual_train"
    root = common.resolve_root(NAME, root, (folder,), LAYOUT, URL, nested=("hand_labels",))
    split_dir = os.path.join(root, folder)
    names = common.list_names(split_dir)
    stems = sorted(n[: -len(".json")] for n in names if n.endswith(".json"))
    n_images = sum(1 for n in names if n.lower().endswith(".jpg"))
    n_json = len(stems)
    common.check_no_extra_images(NAME, os.path.join(split_dir, "*.json"), n_json, split_dir, n_images, "JPEGs")
    if not stems:
        raise DatasetError(f"{NAME}: {split_dir!r} holds no .json annotations; expected <stem>.json next to "
                           f"<stem>.jpg (layout:\n{LAYOUT})")
    if split != "test":
        in_val = [common.hash_fraction(image_key(s)) < val_fraction for s in stems]
        stems = [s for s, v in zip(stems, in_val, strict=True) if v == (split == "val")]
        if split == "val" and not stems:
            raise DatasetError(f"{NAME}: split 'val' is empty with val_fraction={val_fraction}; set a larger "
                               f"{common.option_key('val_fraction')}, or data.val_split=null to train without "
                               "validation")

    check = common.ImageCheck(NAME, skip_missing_images, logger)
    paths = [os.path.join(split_dir, s + ".jpg") for s in stems]
    ok = check.present(paths, f"{split_dir!r} holds {n_json} JSONs and {n_images} JPEGs")
    records: list[HandRecord] = []
    no_head = 0
    for k in np.flatnonzero(ok):
        json_path = os.path.join(split_dir, stems[k] + ".json")
        data = load_hand_json(json_path)
        pts = data["hand_pts"]
        valid = pts[:, 2] > 0.5  # the flag is written as 0/1 (sometimes as floats)
        uv = np.where(valid[:, None] & np.isfinite(pts[:, :2]), pts[:, :2], 0.0)
        head = data.get("head_size")
        no_head += head is None
        is_mpii = data.get("is_mpii")
        meta = {
            "dataset": NAME,
            "sequence": folder,
            "frame": stems[k],
            "image_key": image_key(stems[k]),
            "head_size": None if head is None else float(head),
            "source": None if is_mpii is None else ("mpii" if int(is_mpii) else "nzsl"),
            "json_path": json_path,
        }
        for key in OPTIONAL_KEYS:
            if key in data:
                v = data[key]
                meta[key] = np.asarray(v, dtype=np.float32) if isinstance(v, list) else v
        records.append(
            HandRecord(
                image_path=paths[k],
                joints2d=uv,
                joints3d=None,
                valid2d=valid,
                valid3d=np.zeros(21, dtype=bool),
                K=None,
                is_left=bool(int(data["is_left"])),
                meta=meta,
            )
        )
    if no_head:
        logger.warning("%s/%s: %d of %d annotations have no head_size (PCKh cannot use them)",
                       NAME, split, no_head, len(records))
    check.report(split)
    return records
