"""Unlabelled images for prediction: ``read_records("images", FOLDER, "test", boxes=None)``.

Every ``.jpg/.jpeg/.png/.bmp`` in the folder becomes one hand record. Without ``boxes`` the whole picture is the
model's crop (a square of its longer side, centred): right only for pictures framed like a training crop, the hand in
the middle and about 1/``scale_factor`` of the side; with ``boxes`` (a json file ``{"<file name>": [[x0, y0, x1, y1],
...]}``, or entries ``{"box": [x0, y0, x1, y1], "is_left": true}``) each box is one hand, a tight hand box in pixels,
and an image without an entry gives no hand. The sample builder crops around valid 2D joints, so a box is stored as
two pseudo-joints (0 and 1) placed such that the crop (the data module's ``scale_factor`` × their extent) is the box
enlarged by ``scale_factor`` — exactly how the model saw its training hands, cropped around their joints — or, for a
whole image, exactly the image (``crop_scale`` must then equal ``scale_factor``; the evaluation CLI sets it).

Boxes matter. A model is trained on hands cropped around their joints; a whole picture shows the hand smaller and
elsewhere than it ever saw, and the error grows accordingly. On the 300 synthetic test renders (128 px) the default
run's stage I has a mean 2D error of 7.9 px with boxes (the tight box of the ground-truth joints: the test protocol's
own crops, whose ``pixel2d`` error is the same 7.9 px) and 28.6 px on whole pictures (26.5 px with the true sides);
stage III 7.4 vs 28.0 px. Give boxes from a hand detector whenever the hand does not fill the picture.

Files that cannot be used — undecodable, truncated (OpenCV would decode a cut JPEG with grey rows and only a
warning), empty — are skipped, not fatal: :func:`scan` returns them with the reason, ``read`` logs them and
``predict`` lists them in ``predictions.json`` (``skipped``). The records carry no ground truth: use them with
``predict`` only. Reader options: ``boxes``, ``is_left`` (the side of hands without one of their own),
``crop_scale``; any other option is an error (another dataset's ``reader_options`` do not apply here).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from handpose.data.image_io import image_problem
from handpose.data.record import DatasetError, HandRecord

log = logging.getLogger(__name__)

EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp")
SPLITS = ("test",)
OPTIONS = ("boxes", "is_left", "crop_scale")

# (path, size, mtime) → image_problem(path): predict scans the folder when reading and again for its report.
_PROBLEMS: dict[tuple[str, int, int], str | None] = {}


def _problem(path: Path) -> str | None:
    try:
        stat = path.stat()
    except OSError:
        return "missing"
    key = (str(path), stat.st_size, stat.st_mtime_ns)
    if key not in _PROBLEMS:
        _PROBLEMS[key] = image_problem(str(path))
    return _PROBLEMS[key]


def _folder(root: str) -> Path:
    folder = Path(root).expanduser()
    if not folder.is_dir():
        raise DatasetError(f"images: {str(folder)!r} is not a folder; pass --data.root FOLDER_WITH_IMAGES")
    return folder


def scan(root: str) -> tuple[list[Path], list[dict[str, str]]]:
    """The usable image files of folder ``root`` (sorted) and the skipped ones, ``[{"image_path", "reason"}]``."""
    folder = _folder(root)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in EXTENSIONS and p.is_file())
    if not files:
        raise DatasetError(f"images: no {'/'.join(EXTENSIONS)} files in {str(folder)!r}")
    good, skipped = [], []
    for path in files:
        problem = _problem(path)
        if problem is None:
            good.append(path)
        else:
            skipped.append({"image_path": str(path), "reason": problem})
    return good, skipped


def _record(path: Path, box: list[float], is_left: bool, crop_scale: float, whole: bool) -> HandRecord:
    x0, y0, x1, y1 = (float(v) for v in box[:4])
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    half = max(x1 - x0, y1 - y0) / 2 / (crop_scale if whole else 1.0)
    joints2d = np.zeros((21, 2), np.float32)
    joints2d[0], joints2d[1] = (cx - half, cy - half), (cx + half, cy + half)
    valid2d = np.zeros(21, bool)
    valid2d[:2] = True
    return HandRecord(str(path), joints2d, None, valid2d, np.zeros(21, bool), None, is_left,
                      {"dataset": "images", "sequence": path.parent.name, "frame": path.name, "box": [x0, y0, x1, y1]})  # fmt: skip


def read(
    root: str,
    split: str = "test",
    boxes: str | None = None,
    is_left: bool = False,
    crop_scale: float = 2.2,
    **unknown: Any,
) -> list[HandRecord]:
    """One record per usable image (or per box of ``boxes``); unusable images are skipped with a warning."""
    if unknown:
        raise DatasetError(
            f"images: unknown reader option(s) {sorted(unknown)} in data.reader_options; the images reader takes "
            f"{list(OPTIONS)} only (another dataset's reader options do not apply to an image folder)"
        )
    if split not in SPLITS:
        raise DatasetError(f"images: unlabelled folders only have a 'test' split (for predict), got {split!r}")
    if not float(crop_scale) > 0:
        raise DatasetError(f"images: reader option crop_scale must be > 0, got {crop_scale!r}")
    files, skipped = scan(root)
    if skipped:
        log.warning("images: skipping %d unusable file(s) in %s: %s", len(skipped), root,
                    "; ".join(f"{Path(s['image_path']).name} ({s['reason']})" for s in skipped))  # fmt: skip
    if not files:
        listed = "; ".join(f"{Path(s['image_path']).name}: {s['reason']}" for s in skipped[:5])
        raise DatasetError(f"images: none of the {len(skipped)} image files in {root!r} can be decoded ({listed})")
    table: dict[str, Any] = {}
    if boxes:
        expected = "expected json {file name: [[x0, y0, x1, y1], ...]}"
        try:
            table = json.loads(Path(boxes).expanduser().read_text())
        except (OSError, ValueError) as exc:
            raise DatasetError(f"images: could not read boxes file {boxes!r} ({exc}); {expected}") from exc
        if not isinstance(table, dict):
            raise DatasetError(f"images: boxes file {boxes!r} holds a {type(table).__name__}; {expected}")
        names = {p.name for p in files} | {Path(s["image_path"]).name for s in skipped}
        unknown_names = sorted(set(table) - names)
        if unknown_names:
            log.warning("images: %d file name(s) of boxes file %s are not in %s, e.g. %s", len(unknown_names), boxes,
                        root, unknown_names[:3])  # fmt: skip
    records = []
    for path in files:
        if boxes:
            for entry in table.get(path.name, []):
                box, left = (entry["box"], bool(entry.get("is_left", is_left))) if isinstance(entry, dict) else (entry, is_left)
                if len(box) < 4 or box[2] <= box[0] or box[3] <= box[1]:
                    raise DatasetError(f"images: box {box} for {path.name} in {boxes!r} is not [x0, y0, x1, y1] with x1>x0, y1>y0")
                records.append(_record(path, box, left, float(crop_scale), whole=False))
        else:
            with Image.open(path) as im:
                width, height = im.size
            records.append(_record(path, [0, 0, width - 1, height - 1], is_left, float(crop_scale), whole=True))
    return records


def skipped_images(root: str) -> list[dict[str, str]]:
    """The files of folder ``root`` that ``read`` skips, ``[{"image_path", "reason"}]`` (cached from ``read``)."""
    if not os.path.isdir(Path(root).expanduser()):
        return []
    return scan(root)[1]
