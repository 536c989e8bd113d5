"""EgoDexter (Mueller et al., ICCV 2017): a test-only egocentric set of left hands with fingertip labels.

Layout (from the Minimal-Hand / Chernytska loaders)::

    EgoDexter/
      data/
        Desk/     color/  depth/  color_on_depth/  annotation.txt  annotation.txt_3D.txt
        Fruits/   Kitchen/   Rotunda/                 (same structure)

``annotation.txt_3D.txt``: one line per frame, five ``x, y, z`` fields (mm; thumb, index, middle, ring, little)
each followed by ``;`` — so every line ends with a trailing ``;``. ``annotation.txt``: the same with ``u, v`` in the
depth / ``color_on_depth`` image (kept in ``meta``). Missing markers: an empty field, ``-1`` (2D) or zeros (3D)
(both public loaders map these to NaN) → invalid. A 3D tip counts as valid when its field is present and ``z > 0``
(a point in front of the camera; this rejects the zero and ``-1`` markers).

Frames are paired with annotation lines by **sorted file order** of ``color/`` (the file names are UNVERIFIED, as
in both public loaders). Hence the number of colour images must equal the number of annotation lines, otherwise a
``DatasetError`` names the file and both counts: a missing image would silently shift every later label, so
``skip_missing_images`` cannot skip anything here and is accepted only for a uniform interface.

Frame of the 3D labels (``labels_frame``): UNVERIFIED. ``"depth"`` (default) applies the depth → colour extrinsic
``X_colour = R · X + t`` (``EXTRINSIC_DEPTH_TO_COLOR``, t in mm) before projecting with ``K_COLOR``, as both public
loaders do; ``"color"`` takes the values as colour-camera coordinates (what minimal-hand#76's text claims). The
extrinsic is near identity plus ~2 cm, so this hardly matters after the centroid alignment used for evaluation.
No sign flip (unlike Dexter+Object). ``joints2d`` = projection of the colour-frame tips (640×480).

Frames with fewer than ``min_valid_tips`` valid tips are dropped (default 1; EgoDexter labels about half its frames).
"""

from __future__ import annotations

import logging
import os

import numpy as np

from handpose.data.readers import common
from handpose.data.record import DatasetError, HandRecord

logger = logging.getLogger(__name__)

NAME = "egodexter"
SPLITS: tuple[str, ...] = ("test",)
URL = "http://handtracker.mpi-inf.mpg.de/projects/OccludedHands/EgoDexter.htm"
LAYOUT = """\
EgoDexter/
  data/
    Desk/     color/  depth/  color_on_depth/  annotation.txt  annotation.txt_3D.txt
    Fruits/   Kitchen/   Rotunda/   (same structure)"""

SEQUENCES: tuple[str, ...] = ("Desk", "Fruits", "Kitchen", "Rotunda")
K_COLOR = np.array([[617.173, 0.0, 315.453], [0.0, 617.173, 242.259], [0.0, 0.0, 1.0]])
#: X_colour = R · X_depth + t, t in mm (as published, rounded).
EXTRINSIC_DEPTH_TO_COLOR = np.array(
    [[1.0000, 0.00090442, -0.0074, 20.2365], [-0.00071933, 0.9997, 0.0248, 1.2846], [0.0075, -0.0248, 0.9997, 5.7360]]
)
LABELS_FRAMES = ("depth", "color")


def _sorted_images(folder: str) -> list[str]:
    return sorted(n for n in common.list_names(folder) if n.lower().endswith(common.IMAGE_SUFFIXES))


def read(
    root: str,
    split: str,
    labels_frame: str = "depth",
    min_valid_tips: int = 1,
    label_prefix: str = "",
    skip_missing_images: bool = False,
) -> list[HandRecord]:
    """Read EgoDexter (``split="test"`` only) as fingertip-only ``HandRecord``s of left hands.

    Args:
        root: the ``EgoDexter`` folder (holding ``data/``) or its parent.
        split: must be ``"test"``.
        labels_frame: ``"depth"`` or ``"color"``, the camera the 3D labels are taken to be in (module docstring).
        min_valid_tips: drop frames with fewer valid fingertips.
        label_prefix: ``"my_"`` reads Minimal Hand's cleaned ``my_annotation.txt_3D.txt`` (not official).
        skip_missing_images: no effect (frames are paired by sorted order; any mismatch raises).

    Returns:
        records with ``joints3d`` ``(21, 3)`` mm in the colour camera (tips only), ``joints2d`` ``(21, 2)`` px,
        ``valid2d == valid3d``, ``K = K_COLOR``, ``is_left=True``, ``meta``: ``dataset``, ``sequence``, ``frame``
        (0-based line index), ``image_name``, ``label_file``, ``labels_frame``, ``tips_raw_mm`` ``(5, 3)`` (as in the
        file, 0 where invalid), ``tips_valid``, ``tips_uv_depth`` / ``tips_uv_depth_valid`` (from
        ``annotation.txt`` if present), ``depth_path`` and ``color_on_depth_path`` (same sorted position, or None).
    """
    common.check_split(NAME, split, SPLITS)
    if labels_frame not in LABELS_FRAMES:
        raise DatasetError(f"{NAME}: {common.option_key('labels_frame')} must be one of {LABELS_FRAMES}, "
                           f"got {labels_frame!r}")
    root = common.resolve_root(NAME, root, ("data",), LAYOUT, URL, nested=("EgoDexter",))
    if labels_frame == "depth":
        R, t = EXTRINSIC_DEPTH_TO_COLOR[:, :3], EXTRINSIC_DEPTH_TO_COLOR[:, 3]
    else:
        R, t = np.eye(3), np.zeros(3)
    records: list[HandRecord] = []
    for seq in SEQUENCES:
        seq_dir = os.path.join(root, "data", seq)
        label_file = os.path.join(seq_dir, f"{label_prefix}annotation.txt_3D.txt")
        if not os.path.isfile(label_file):
            prefix = f" (label_prefix={label_prefix!r}, {common.option_key('label_prefix')})" if label_prefix else ""
            raise DatasetError(f"{NAME}: label file {label_file!r} not found{prefix}; expected data/<Seq>/"
                               f"{label_prefix}annotation.txt_3D.txt for every sequence {SEQUENCES} "
                               f"(layout:\n{LAYOUT}). Re-extract the dataset from {URL}.")
        raw = common.parse_point_lines(label_file, dims=3, dataset=NAME, url=URL)  # (N, 5, 3)
        n = raw.shape[0]
        tips_valid = np.isfinite(raw).all(-1) & (raw[..., 2] > 0)  # z > 0 rejects the 0 and -1 markers
        tips_raw = np.where(tips_valid[..., None], raw, 0.0)
        joints3d, joints2d, valid = common.tips_to_joints(tips_raw @ R.T + t, tips_valid, K_COLOR)

        uv_file = os.path.join(seq_dir, "annotation.txt")
        uv_depth, uv_valid = common.read_tip_uv(
            uv_file, n, label_file, NAME, missing=lambda uv: (uv == -1).any(-1), url=URL
        )

        color_dir = os.path.join(seq_dir, "color")
        names = _sorted_images(color_dir)
        if len(names) != n:
            raise DatasetError(
                f"{NAME}: annotation count and image count differ: {label_file!r} has {n} lines but {color_dir!r} "
                f"holds {len(names)} images. Frames are paired with lines by sorted file order, so every frame "
                "must be present (skip_missing_images cannot help here); re-extract the sequence."
            )
        depth_names = _sorted_images(os.path.join(seq_dir, "depth"))
        cod_names = _sorted_images(os.path.join(seq_dir, "color_on_depth"))
        for i in np.flatnonzero(tips_valid.sum(1) >= min_valid_tips):
            meta = {
                "dataset": NAME,
                "sequence": seq,
                "frame": int(i),
                "image_name": names[i],
                "label_file": label_file,
                "labels_frame": labels_frame,
                "tips_raw_mm": tips_raw[i].astype(np.float32),
                "tips_valid": tips_valid[i].copy(),
                "tips_uv_depth": uv_depth[i].astype(np.float32),
                "tips_uv_depth_valid": uv_valid[i].copy(),
                "depth_path": os.path.join(seq_dir, "depth", depth_names[i]) if len(depth_names) == n else None,
                "color_on_depth_path": (
                    os.path.join(seq_dir, "color_on_depth", cod_names[i]) if len(cod_names) == n else None
                ),
            }
            records.append(
                HandRecord(
                    image_path=os.path.join(color_dir, names[i]),
                    joints2d=joints2d[i],
                    joints3d=joints3d[i],
                    valid2d=valid[i],
                    valid3d=valid[i].copy(),
                    K=K_COLOR.copy(),
                    is_left=True,
                    meta=meta,
                )
            )
    return records
