"""``HandRecord``: one annotated hand in original-image coordinates (the data contract every reader returns)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from handpose.errors import HandposeError
from handpose.hand.skeleton import NUM_JOINTS, ROOT

SPLITS = ("train", "val", "test")


class DatasetError(HandposeError, ValueError):
    """A dataset on disk is missing, incomplete or not in the expected format (the message says what to do)."""


@dataclass
class HandRecord:
    """One hand, as a dataset reader returns it.

    Attributes:
        image_path: the colour image.
        joints2d: ``(21, 2)`` float32 pixels in the original image, canonical joint order.
        joints3d: ``(21, 3)`` float32 mm in the colour-camera frame, or ``None`` for 2D-only data.
        valid2d, valid3d: ``(21,)`` bool, which joints are **annotated** (a label exists, seen or not).
        K: ``(3, 3)`` float32 colour-camera intrinsics of the original image, or ``None``.
        is_left: side of the hand as annotated.
        meta: dataset, sequence, frame, original root, anything else (plain Python / numpy values).
        visible: ``(21,)`` bool, which joints are **visible** in the image (RHD's ``uv_vis`` flag, the synthetic
            renderer's depth test), or ``None`` where the dataset does not say. Visibility never removes an
            annotation: losses use every annotated joint; an evaluation protocol may count only visible ones.
        crop2d: ``(N, 2)`` float32 pixels in the original image whose bounding box places the crop, or ``None``
            (the default): the valid 2D joints place it. The synthetic data sets it so that both of its label
            conventions see the very same crops (only the labels differ between them).
    """

    image_path: str
    joints2d: np.ndarray
    joints3d: np.ndarray | None
    valid2d: np.ndarray
    valid3d: np.ndarray
    K: np.ndarray | None
    is_left: bool
    meta: dict[str, Any] = field(default_factory=dict)
    visible: np.ndarray | None = None
    crop2d: np.ndarray | None = None

    @property
    def visible_or_all(self) -> np.ndarray:
        """``(21,)`` bool: :attr:`visible`, or all True where the dataset gives no visibility."""
        return np.ones(NUM_JOINTS, dtype=bool) if self.visible is None else self.visible

    def root_relative_right(self) -> np.ndarray:
        """``(21, 3)`` float64 mm: the 3D labels as an un-augmented sample holds them (the model sees right hands):
        mirrored (x → −x) for a left hand, minus the root joint. Only for records with :attr:`joints3d`."""
        j = self.joints3d.astype(np.float64)
        if self.is_left:
            j[:, 0] *= -1.0
        return j - j[ROOT]

    def __post_init__(self) -> None:
        where = f"HandRecord({self.image_path!r})"
        self.joints2d = _as(self.joints2d, (NUM_JOINTS, 2), np.float32, f"{where}.joints2d")
        if self.joints3d is not None:
            self.joints3d = _as(self.joints3d, (NUM_JOINTS, 3), np.float32, f"{where}.joints3d")
        self.valid2d = _as(self.valid2d, (NUM_JOINTS,), bool, f"{where}.valid2d")
        self.valid3d = _as(self.valid3d, (NUM_JOINTS,), bool, f"{where}.valid3d")
        if self.joints3d is None and self.valid3d.any():
            raise DatasetError(f"{where}: valid3d marks joints as annotated but joints3d is None")
        if self.visible is not None:
            self.visible = _as(self.visible, (NUM_JOINTS,), bool, f"{where}.visible")
        if self.K is not None:
            self.K = _as(self.K, (3, 3), np.float32, f"{where}.K")
        if self.crop2d is not None:
            crop = np.asarray(self.crop2d)
            if crop.ndim != 2 or crop.shape[1] != 2 or crop.shape[0] < 2:
                raise DatasetError(f"{where}.crop2d: expected shape (N, 2) with N >= 2 points, got {crop.shape}")
            self.crop2d = _as(crop, crop.shape, np.float32, f"{where}.crop2d")
        self.is_left = bool(self.is_left)


def _as(value: Any, shape: tuple[int, ...], dtype: Any, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=dtype)
    if arr.shape != shape:
        raise DatasetError(f"{name}: expected shape {shape}, got {arr.shape}")
    if arr.dtype != np.bool_ and not np.isfinite(arr).all():
        # Missing joints must be flagged in valid2d/valid3d and stored as finite placeholders (0), not NaN.
        raise DatasetError(f"{name}: contains NaN/Inf; mark missing joints invalid and store 0 instead")
    return arr
