"""Dexter+Object (Sridhar et al., ECCV 2016): a test-only set of left hands with fingertip labels.

Layout (from the Minimal-Hand / Chernytska loaders)::

    dexter+object/
      data/
        Grasp1/  color/Color_0001.bmp …  depth/…  annotations/Grasp12D.txt  Grasp13D.txt
        Grasp2/  Occlusion/  Rigid/  Pinch/  Rotate/

``<Seq>3D.txt`` has one line per colour frame, ``;``-separated fields of which the first five are the fingertips
``x, y, z`` (mm) in the order thumb, index, middle, ring, little; further fields are ignored. Line *i* (0-based,
blank lines skipped) belongs to ``color/Color_%04d.bmp`` with number *i* + 1.

Conversions (done once here):

1. **Sign convention** (``flip_xy=True``): the raw 3D values have x and y negated relative to the image-aligned
   pinhole frame (x right, y down, z forward). Minimal Hand negates x and y before projecting; Chernytska mirrors
   the projected points instead — the two agree, but neither the dataset nor its authors document it (INFERRED).
   So ``X_depth = (−x, −y, z)``.
2. **Depth → colour extrinsic**: the labels are in the depth camera (minimal-hand#76);
   ``X_colour = R · X_depth + t`` with ``[R | t]`` = ``EXTRINSIC_DEPTH_TO_COLOR`` (t in mm; the numbers the public
   loaders use, presumably from the dataset's ``calibration/`` folder — UNVERIFIED). The Minimal-Hand evaluation
   compares tips in the depth frame after alignment; that frame is kept in ``meta["tips_depth_mm"]``.
3. ``joints2d`` = projection of the colour-frame tips with ``K_COLOR`` (640×480).

Missing tips: ``z = 32001`` (the sensor's "no value"; what x, y hold then is UNVERIFIED), an empty field, or
``z <= 0`` → invalid. Only fingertips (canonical 4, 8, 12, 16, 20) can ever be valid. Frames with fewer than
``min_valid_tips`` valid tips are dropped (default 1: frames with no label at all).

UNVERIFIED: depth image names (``meta["depth_path"]`` is the *i*-th sorted file of ``depth/`` when the counts agree,
else None); whether more than five fields follow; how the 3 145 colour frames relate to the 3 014 quoted elsewhere
(this reader requires one annotation line per colour frame).
"""

from __future__ import annotations

import logging
import os

import numpy as np

from handpose.data.readers import common
from handpose.data.record import DatasetError, HandRecord

logger = logging.getLogger(__name__)

NAME = "dexter_object"
SPLITS: tuple[str, ...] = ("test",)
URL = "https://handtracker.mpi-inf.mpg.de/projects/RealtimeHO/dexter+object.htm"
LAYOUT = """\
dexter+object/
  data/
    Grasp1/  color/Color_0001.bmp …  depth/  annotations/Grasp12D.txt  annotations/Grasp13D.txt
    Grasp2/  Occlusion/  Rigid/  Pinch/  Rotate/   (same structure)"""

SEQUENCES: tuple[str, ...] = ("Grasp1", "Grasp2", "Occlusion", "Rigid", "Pinch", "Rotate")
K_COLOR = np.array([[587.45209, 0.0, 325.0], [0.0, 600.67456, 249.0], [0.0, 0.0, 1.0]])
K_DEPTH = np.array([[224.502, 0.0, 160.0], [0.0, 230.494, 120.0], [0.0, 0.0, 1.0]])  # 320×240 depth image
#: X_colour = R · X_depth + t, t in mm (as published, R is rounded to 4 digits and not exactly orthonormal).
EXTRINSIC_DEPTH_TO_COLOR = np.array(
    [[0.9999, 0.0034, 0.0161, 19.0473], [-0.0033, 1.0000, -0.0079, -1.8514], [-0.0162, 0.0079, 0.9998, -4.7501]]
)
MISSING_Z = 32001.0
COLOR_NAME = "Color_{:04d}.bmp"  # 1-based frame numbers


def read(
    root: str,
    split: str,
    flip_xy: bool = True,
    min_valid_tips: int = 1,
    label_prefix: str = "",
    skip_missing_images: bool = False,
) -> list[HandRecord]:
    """Read Dexter+Object (``split="test"`` only) as fingertip-only ``HandRecord``s of left hands.

    Args:
        root: the ``dexter+object`` folder (holding ``data/``) or its parent.
        split: must be ``"test"``.
        flip_xy: negate the raw x and y (the inferred sign convention, see module docstring); ``False`` reads the
            raw values as camera coordinates.
        min_valid_tips: drop frames with fewer valid fingertips.
        label_prefix: prefix of the 3D label file name; ``"my_"`` reads Minimal Hand's cleaned ``my_<Seq>3D.txt``
            (not part of the official data).
        skip_missing_images: drop frames whose ``Color_%04d.bmp`` is missing (logged) instead of raising.

    Returns:
        records with ``joints3d`` ``(21, 3)`` mm in the colour camera (tips only), ``joints2d`` ``(21, 2)`` px in the
        640×480 colour image, ``valid2d == valid3d`` (valid tips), ``K = K_COLOR``, ``is_left=True``, ``meta``:
        ``dataset``, ``sequence``, ``frame`` (0-based line index), ``label_file``, ``flip_xy``,
        ``tips_depth_mm`` ``(5, 3)`` (depth frame after the flip; 0 where invalid), ``tips_valid`` ``(5,)``,
        ``tips_uv_depth`` ``(5, 2)`` / ``tips_uv_depth_valid`` (from ``<Seq>2D.txt`` if present, depth-image px)
        and ``depth_path``.
    """
    common.check_split(NAME, split, SPLITS)
    root = common.resolve_root(NAME, root, ("data",), LAYOUT, URL, nested=("dexter+object", "Dexter+Object"))
    R, t = EXTRINSIC_DEPTH_TO_COLOR[:, :3], EXTRINSIC_DEPTH_TO_COLOR[:, 3]
    check = common.ImageCheck(NAME, skip_missing_images, logger)
    records: list[HandRecord] = []
    for seq in SEQUENCES:
        seq_dir = os.path.join(root, "data", seq)
        label_file = os.path.join(seq_dir, "annotations", f"{label_prefix}{seq}3D.txt")
        if not os.path.isfile(label_file):
            prefix = f" (label_prefix={label_prefix!r}, {common.option_key('label_prefix')})" if label_prefix else ""
            raise DatasetError(f"{NAME}: label file {label_file!r} not found{prefix}; expected data/<Seq>/annotations/"
                               f"{label_prefix}<Seq>3D.txt for every sequence {SEQUENCES} (layout:\n{LAYOUT}). "
                               f"Re-extract the dataset from {URL}.")
        raw = common.parse_point_lines(label_file, dims=3, dataset=NAME, url=URL)  # (N, 5, 3)
        n = raw.shape[0]
        tips_valid = np.isfinite(raw).all(-1) & (raw[..., 2] != MISSING_Z) & (raw[..., 2] > 0)
        tips_depth = raw * (np.array([-1.0, -1.0, 1.0]) if flip_xy else 1.0)
        tips_depth = np.where(tips_valid[..., None], tips_depth, 0.0)
        tips_color = tips_depth @ R.T + t
        joints3d, joints2d, valid = common.tips_to_joints(tips_color, tips_valid, K_COLOR)

        uv_file = os.path.join(seq_dir, "annotations", f"{seq}2D.txt")
        uv_depth, uv_valid = common.read_tip_uv(
            uv_file, n, label_file, NAME, missing=lambda uv: (uv < 0).any(-1), url=URL
        )

        color_dir = os.path.join(seq_dir, "color")
        n_images = common.count_images(color_dir, "Color_", (".bmp",))
        common.check_no_extra_images(NAME, label_file, n, color_dir, n_images, "Color_*.bmp frames")
        paths = [os.path.join(color_dir, COLOR_NAME.format(i + 1)) for i in range(n)]
        ok = check.present(paths, f"{label_file!r} has {n} lines, {color_dir!r} holds {n_images} colour frames")
        depth_dir = os.path.join(seq_dir, "depth")
        depth_names = sorted(common.list_names(depth_dir))
        for i in np.flatnonzero(ok & (tips_valid.sum(1) >= min_valid_tips)):
            meta = {
                "dataset": NAME,
                "sequence": seq,
                "frame": int(i),
                "label_file": label_file,
                "flip_xy": bool(flip_xy),
                "tips_depth_mm": tips_depth[i].astype(np.float32),
                "tips_valid": tips_valid[i].copy(),
                "tips_uv_depth": uv_depth[i].astype(np.float32),
                "tips_uv_depth_valid": uv_valid[i].copy(),
                "depth_path": os.path.join(depth_dir, depth_names[i]) if len(depth_names) == n else None,
            }
            records.append(
                HandRecord(
                    image_path=paths[i],
                    joints2d=joints2d[i],
                    joints3d=joints3d[i],
                    valid2d=valid[i],
                    valid3d=valid[i].copy(),
                    K=K_COLOR.copy(),
                    is_left=True,
                    meta=meta,
                )
            )
    check.report(split)
    return records
