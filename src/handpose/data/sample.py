"""The shared sample builder: one ``HandRecord`` + its image → one model-ready sample.

Geometry, in the order it is applied to the original image (all 2×3 affine maps on pixel coordinates):

1. **Mirror** (left hands only; the model sees right hands): ``u → (W − 1) − u``, 3D ``x → −x``, and
   ``K → F·K·diag(−1, 1, 1)`` with ``F`` the image flip, i.e. ``cx → (W − 1) − cx`` with ``fx`` still positive.
2. **Rotate** by θ: a rotation of the camera about its optical axis, ``X ← R_z(θ)·X`` in 3D and ``K·R_z(θ)·K⁻¹``
   in the image (exactly affine for a pinhole K: a rotation about the principal point, also for ``fx ≠ fy``).
   Without K (2D-only data) the image is rotated about the centre of the valid joints' bounding box.
3. **Crop**: a square around the valid 2D joints (or the record's ``crop2d`` points) *after* rotation, centre =
   centre of their bounding box (+ jitter as a fraction of the side), side = max(box w, box h) × ``scale_factor`` ×
   scale jitter, scaled to ``image_size`` pixels.

The composition ``M = A_crop ∘ Rot ∘ Mirror`` is applied once with ``cv2.warpAffine`` so each sample is
interpolated once, and ``K_crop = A_crop · K_mirrored`` projects the (mirrored, rotated) 3D joints onto the crop
2D joints exactly. ``M_inv`` undoes all three maps, so predictions land in the original, unmirrored image.

Pixel convention (the one ``cv2.warpAffine`` uses): pixel centres sit at integer coordinates, so pixel ``i``
covers ``[i − 0.5, i + 0.5)``, an image of width W spans ``[−0.5, W − 0.5)`` and its horizontal mirror is
``u → (W − 1) − u``. The crop square maps onto ``[−0.5, S − 0.5)²`` for ``S = image_size`` and its centre onto
``((S − 1)/2, (S − 1)/2)``. Intrinsics use the same convention (``u = fx·x/z + cx`` gives that pixel centre).

Rotation sign: ``R_z(θ) = [[cos θ, −sin θ, 0], [sin θ, cos θ, 0], [0, 0, 1]]``; with the image y axis pointing
down, a positive θ turns the picture clockwise on screen.

Batches: ``SampleBuilder.batch`` builds a whole batch at once: each sample's random draws from its own generator,
the geometry above for all samples in array operations, one ``cv2.warpAffine`` per image, and the colour
augmentation and normalisation in one vectorised pass over the stacked crops; it returns the collated batch, each
sample bit for bit as ``SampleBuilder.__call__`` (a batch of one) builds it alone. The datasets' ``__getitems__``
hand it to the data loaders as a ``SampleBatch``, which ``collate_samples`` passes on without stacking again.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import cv2
import numpy as np
import torch

from handpose.data.record import HandRecord
from handpose.hand.skeleton import NUM_JOINTS, ROOT

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
BORDERS = {"constant": cv2.BORDER_CONSTANT, "replicate": cv2.BORDER_REPLICATE}

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)


@dataclass
class AugmentConfig:
    """Training-time augmentation; ``AugmentConfig(enabled=False)`` is the deterministic eval path.

    Attributes:
        enabled: master switch; when False every other field is ignored.
        scale_range: ``(low, high)`` uniform multiplier of the crop side (> 1 → the hand looks smaller).
        rotation_deg: in-plane rotation drawn uniformly in ``[−rotation_deg, +rotation_deg]`` degrees.
        translation: crop-centre jitter, uniform in ``[−translation, +translation]`` × side, per axis.
        color_jitter: ``(brightness, contrast, saturation, hue)``; the first three draw a factor in
            ``[max(0, 1 − v), 1 + v]``, hue a shift in ``[−v, v]`` of the full hue circle (v ≤ 0.5), like
            torchvision's ``ColorJitter``.
        blur_prob: probability of a Gaussian blur with σ uniform in ``[0.5, 1.5]`` crop pixels.
        noise_std: standard deviation of additive Gaussian noise in ``[0, 1]`` intensity units (0 = off).
    """

    enabled: bool = True
    scale_range: tuple[float, float] = (0.9, 1.1)
    rotation_deg: float = 30.0
    translation: float = 0.05
    color_jitter: tuple[float, float, float, float] = (0.3, 0.3, 0.3, 0.03)
    blur_prob: float = 0.1
    noise_std: float = 0.0

    def __post_init__(self) -> None:
        lo, hi = self.scale_range
        if not 0 < lo <= hi:
            raise ValueError(f"AugmentConfig.scale_range: expected 0 < low <= high, got {self.scale_range}")
        if len(self.color_jitter) != 4 or min(self.color_jitter) < 0 or self.color_jitter[3] > 0.5:
            raise ValueError(
                "AugmentConfig.color_jitter: expected 4 non-negative values (brightness, contrast, saturation, hue) "
                f"with hue <= 0.5, got {self.color_jitter}"
            )
        if not 0.0 <= self.blur_prob <= 1.0:
            raise ValueError(f"AugmentConfig.blur_prob: expected a probability in [0, 1], got {self.blur_prob}")
        if self.rotation_deg < 0 or self.translation < 0 or self.noise_std < 0:
            raise ValueError(
                "AugmentConfig: rotation_deg, translation and noise_std must be >= 0, got "
                f"{self.rotation_deg}, {self.translation}, {self.noise_std}"
            )


# --------------------------------------------------------------------------------------------------------------
# Pure geometry helpers. Affine maps are (2, 3) float64 arrays acting on (N, 2) pixel coordinates.
# --------------------------------------------------------------------------------------------------------------


def rotation_z(theta: float | np.ndarray) -> np.ndarray:
    """``R_z(θ)``, ``(..., 3, 3)`` float64 for θ of shape ``(...)`` in radians (rotation about the camera's
    optical axis)."""
    theta = np.asarray(theta, dtype=np.float64)
    out = np.zeros(theta.shape + (3, 3))
    c, s = np.cos(theta), np.sin(theta)
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1], out[..., 2, 2] = c, -s, s, c, 1.0
    return out


def _to3x3(m: np.ndarray) -> np.ndarray:
    """``(..., 2, 3)`` affine map(s) → ``(..., 3, 3)`` with the last row ``0 0 1``."""
    out = np.empty(m.shape[:-2] + (3, 3))
    out[..., :2, :] = m
    out[..., 2, :] = (0.0, 0.0, 1.0)
    return out


def compose_affine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a ∘ b``: the ``(..., 2, 3)`` affine that applies ``b`` first, then ``a`` (batched alike)."""
    return (_to3x3(a) @ _to3x3(b))[..., :2, :]


def invert_affine(m: np.ndarray) -> np.ndarray:
    """Inverse of a ``(2, 3)`` affine map, ``(2, 3)`` float64."""
    m = np.asarray(m, dtype=np.float64)
    if abs(m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]) < 1e-12:  # the 2 × 2 determinant, without np.linalg's overhead
        raise ValueError(f"invert_affine: the linear part {m[:, :2].tolist()} is singular")
    return cv2.invertAffineTransform(m)


def apply_affine(m: ArrayT, points: ArrayT) -> ArrayT:
    """Apply affine map(s) to points: ``m (..., 2, 3)``, ``points (..., N, 2)`` → ``(..., N, 2)``.

    Works on numpy arrays and torch tensors alike (batched for evaluation: ``(B, 2, 3)`` with ``(B, 21, 2)``).
    """
    return points @ m[..., :, :2].swapaxes(-1, -2) + m[..., None, :, 2]


def mirror_affine(image_width: int) -> np.ndarray:
    """The horizontal image flip ``u → (W − 1) − u`` as a ``(2, 3)`` affine (pixel centres at integers)."""
    return np.array([[-1.0, 0.0, image_width - 1.0], [0.0, 1.0, 0.0]])


def mirror_intrinsics(K: np.ndarray, image_width: int) -> np.ndarray:
    """Intrinsics of the mirrored camera, ``(3, 3)`` float64: ``F·K·diag(−1, 1, 1)``.

    Projecting ``(−x, y, z)`` with the result gives the flipped pixel ``((W − 1) − u, v)``: ``cx → (W − 1) − cx``,
    ``fx`` and ``fy`` unchanged, a skew term (if any) changes sign.
    """
    return _to3x3(mirror_affine(image_width)) @ np.asarray(K, dtype=np.float64) @ np.diag([-1.0, 1.0, 1.0])


def mirror_record(record: HandRecord, image_width: int) -> HandRecord:
    """The record of the horizontally flipped image: joints, K and ``is_left`` mirrored (an involution).

    ``image_width`` is the original image width in pixels. All joints are mirrored, placeholders included, so
    mirroring twice returns the record exactly. The image itself is flipped by ``mirror_image``.
    """
    joints2d = _mirror_x(record.joints2d, image_width)
    joints3d = None
    if record.joints3d is not None:
        joints3d = record.joints3d * _MIRROR_3D
    K = None if record.K is None else mirror_intrinsics(record.K, image_width).astype(np.float32)
    return dataclasses.replace(
        record,
        joints2d=joints2d,
        joints3d=joints3d,
        valid2d=record.valid2d.copy(),
        valid3d=record.valid3d.copy(),
        visible=None if record.visible is None else record.visible.copy(),
        crop2d=None if record.crop2d is None else _mirror_x(record.crop2d, image_width),
        K=K,
        is_left=not record.is_left,
        meta=dict(record.meta),
    )


#: The mirror of 3D camera coordinates, ``x → −x`` (float32, as records store their joints).
_MIRROR_3D = np.array([-1.0, 1.0, 1.0], dtype=np.float32)


def _mirror_x(points: np.ndarray, image_width: int | np.ndarray) -> np.ndarray:
    """``u → (W − 1) − u`` of ``(..., N, 2)`` points, rounded to float32 as a record stores them; ``image_width``
    a number or one per leading index (``(B,)`` for ``(B, N, 2)``)."""
    out = points.astype(np.float64)
    out[..., 0] = (np.asarray(image_width, dtype=np.float64)[..., None] - 1.0) - out[..., 0]
    return out.astype(np.float32)


def mirror_image(image: np.ndarray) -> np.ndarray:
    """Horizontally flipped copy of an ``(H, W[, C])`` image (matches ``mirror_record``'s ``u → (W − 1) − u``)."""
    return np.ascontiguousarray(image[:, ::-1])


def rotation_about_principal_point(
    K: np.ndarray, theta: float | np.ndarray, names: Sequence[str] | None = None
) -> np.ndarray:
    """Image map of rotating the camera by ``R_z(θ)`` about its optical axis: ``(K·R_z(θ)·K⁻¹)[:2]``, ``(2, 3)``.

    ``K`` is a ``(3, 3)`` pinhole matrix (last row ``0 0 1``), θ in radians; batched alike, ``K (B, 3, 3)`` with
    ``θ (B,)`` → ``(B, 2, 3)``, where ``names`` label the matrices in the error for a wrong last row. For such a K
    the homography is exactly affine and keeps the principal point fixed; with ``fx ≠ fy`` it is a rotation of the
    normalised coordinates.
    """
    K = np.asarray(K, dtype=np.float64)
    last = K[..., 2, :].reshape(-1, 3)  # np.allclose's test, without its overhead on every training batch
    bad = ~((np.abs(last[:, 0]) <= 1e-8) & (np.abs(last[:, 1]) <= 1e-8) & (np.abs(last[:, 2] - 1.0) <= 1e-8 + 1e-5))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        which = f" ({names[i]})" if names is not None else (f" (matrix {i})" if K.ndim > 2 else "")
        raise ValueError(
            f"rotation_about_principal_point: K's last row must be [0, 0, 1], got {last[i].tolist()}{which}"
        )
    return (K @ rotation_z(theta) @ np.linalg.inv(K))[..., :2, :]


def crop_affine(center: np.ndarray | tuple[float, float], side: float | np.ndarray, out_size: int) -> np.ndarray:
    """Scale + translation mapping the square of ``side`` px centred on ``center`` (px) to ``[−0.5, S − 0.5)²``.

    Returns ``(2, 3)`` float64 with ``S = out_size``; ``center`` lands on ``((S − 1)/2, (S − 1)/2)``, the centre of
    the output image under the integer-pixel-centre convention. Batched alike: ``center (B, 2)``, ``side (B,)`` →
    ``(B, 2, 3)``.
    """
    side = np.asarray(side, dtype=np.float64)
    if (side <= 0).any():
        raise ValueError(f"crop_affine: side must be > 0 px, got {side.tolist()}")
    zoom = out_size / side
    out = np.zeros(side.shape + (2, 3))
    out[..., 0, 0] = out[..., 1, 1] = zoom
    out[..., :, 2] = (out_size - 1) / 2.0 - zoom[..., None] * np.asarray(center, dtype=np.float64)
    return out


def to_original_image(points_crop: ArrayT, m_inv: ArrayT) -> ArrayT:
    """Crop pixels ``(..., N, 2)`` → original, unmirrored image pixels ``(..., N, 2)`` using the sample's ``M_inv``.

    ``M_inv`` inverts the whole warp (crop, rotation and mirroring), so this is one affine map.
    """
    return apply_affine(m_inv, points_crop)


def joints3d_to_camera(joints3d_crop_frame: ArrayT, rotation: ArrayT, is_left: Any) -> ArrayT:
    """Undo rotation and mirroring: ``(..., N, 3)`` mm in the crop camera frame → original camera frame.

    ``rotation`` is the sample's ``(..., 3, 3)`` ``R_z(θ)``; ``is_left`` a bool or ``(...,)`` bool tensor/array
    (the record's side). Both maps are linear, so root-relative joints stay root-relative.
    """
    unrotated = joints3d_crop_frame @ rotation  # rows: (Rᵀ X)ᵀ = Xᵀ R
    if isinstance(unrotated, torch.Tensor):
        left = torch.as_tensor(is_left, dtype=torch.bool, device=unrotated.device)
        sign_x = torch.where(left, -1.0, 1.0).to(unrotated.dtype)[..., None]
        sign = torch.stack([sign_x, torch.ones_like(sign_x), torch.ones_like(sign_x)], dim=-1)
    else:
        sign_x = np.where(np.asarray(is_left, dtype=bool), -1.0, 1.0)[..., None]
        sign = np.stack([sign_x, np.ones_like(sign_x), np.ones_like(sign_x)], axis=-1).astype(unrotated.dtype)
    return unrotated * sign


def normalize_image(
    rgb: np.ndarray, mean: tuple[float, ...] = IMAGENET_MEAN, std: tuple[float, ...] = IMAGENET_STD
) -> torch.Tensor:
    """``(H, W, 3)`` RGB (uint8, or float in [0, 1]) → ``(3, H, W)`` float32 tensor, ``(x − mean) / std``."""
    return normalize_images(rgb[None], mean, std)[0]


def normalize_images(
    rgb: np.ndarray, mean: tuple[float, ...] = IMAGENET_MEAN, std: tuple[float, ...] = IMAGENET_STD
) -> torch.Tensor:
    """:func:`normalize_image` of a stack: ``(B, H, W, 3)`` → ``(B, 3, H, W)``, each image as it would be alone
    (elementwise float32 operations).

    The channel order is changed first and the per-channel constants applied to whole planes: numpy broadcasts a
    length-3 last axis one pixel at a time, which made this 5–12× slower on a batch of 64 px crops, for the same
    float32 operations and so the same values bit for bit."""
    planes = rgb.transpose(0, 3, 1, 2)
    if rgb.dtype == np.uint8:
        x = np.ascontiguousarray(planes).astype(np.float32)
        x /= np.float32(255.0)
    else:
        x = np.ascontiguousarray(planes, dtype=np.float32)  # a new array: ours
    x -= np.asarray(mean, dtype=np.float32).reshape(1, 3, 1, 1)
    x /= np.asarray(std, dtype=np.float32).reshape(1, 3, 1, 1)
    return torch.from_numpy(x)


def denormalize_image(
    chw: torch.Tensor | np.ndarray, mean: tuple[float, ...] = IMAGENET_MEAN, std: tuple[float, ...] = IMAGENET_STD
) -> np.ndarray:
    """Inverse of ``normalize_image`` for visualisation: ``(3, H, W)`` normalised → ``(H, W, 3)`` uint8 RGB."""
    x = chw.detach().cpu().float().numpy() if isinstance(chw, torch.Tensor) else np.asarray(chw, dtype=np.float32)
    if x.ndim != 3 or x.shape[0] != 3:
        raise ValueError(f"denormalize_image: expected a (3, H, W) image, got shape {x.shape}")
    x = x.transpose(1, 2, 0) * np.asarray(std, dtype=np.float32) + np.asarray(mean, dtype=np.float32)
    return np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------------------------
# Colour augmentation on the uint8 crop (float32 in [0, 1] internally; clipped after each step like torchvision).
# --------------------------------------------------------------------------------------------------------------


def _factor(rng: np.random.Generator, v: float) -> float:
    return float(rng.uniform(max(0.0, 1.0 - v), 1.0 + v))


@dataclass(frozen=True)
class ColorDraws:
    """One sample's colour-augmentation draws (:func:`draw_color`): brightness, contrast and saturation factors,
    the hue shift as a fraction of the circle, whether to blur and with which σ, and the additive noise (or None)."""

    brightness: float
    contrast: float
    saturation: float
    hue: float
    blur: bool
    sigma: float
    noise: np.ndarray | None


def draw_color(cfg: AugmentConfig, rng: np.random.Generator, shape: tuple[int, ...]) -> ColorDraws:
    """The colour draws of one ``shape`` = ``(H, W, 3)`` crop, made in a fixed order whatever the values, so a given
    ``rng`` state gives one outcome."""
    b, c, s, h = cfg.color_jitter
    fb, fc, fs, dh = _factor(rng, b), _factor(rng, c), _factor(rng, s), float(rng.uniform(-h, h))
    blur = rng.random() < cfg.blur_prob
    sigma = float(rng.uniform(0.5, 1.5))
    noise = rng.normal(0.0, cfg.noise_std, shape).astype(np.float32) if cfg.noise_std > 0 else None
    return ColorDraws(fb, fc, fs, dh, bool(blur), sigma, noise)


def _per_image(values: list[float]) -> np.ndarray:
    """Per-image float32 factors shaped to broadcast over ``(B, H, W, C)``; a Python float in an expression with a
    float32 array is rounded to float32 the same way, so ``x *= f`` and ``x *= _per_image([f])`` agree bit for bit."""
    return np.asarray(values, dtype=np.float32).reshape(-1, 1, 1, 1)


def _cvt(x: np.ndarray, code: int) -> np.ndarray:
    """``cv2.cvtColor`` of a ``(B, H, W, 3)`` stack as one ``(B·H, W, 3)`` image: the conversions are per pixel, so
    each image comes out as it would alone."""
    n, h, w = x.shape[:3]
    out = cv2.cvtColor(x.reshape(n * h, w, x.shape[3]), code)
    return out.reshape(n, h, w, *out.shape[2:])


def color_augment(rgb: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast, saturation, hue jitter, optional blur and noise: ``(H, W, 3)`` uint8 → float32 [0, 1].

    The draws are made in a fixed order whatever the values, so a given ``rng`` state gives one outcome.
    """
    return color_augment_images(rgb[None], [draw_color(cfg, rng, rgb.shape)])[0]


def color_augment_images(rgb: np.ndarray, draws: list[ColorDraws]) -> np.ndarray:
    """:func:`color_augment` of a ``(B, H, W, 3)`` uint8 stack with each image's own draws, in one vectorised pass
    per step (float32 [0, 1] out). Each image comes out bit for bit as it would alone: the steps are elementwise
    float32 operations with per-image factors, per-pixel colour conversions, and per-image means and blurs."""
    # In place on this function's own float32 copy, in the same order of float32 operations as the plain
    # expressions (``np.clip(fc * x + (1 - fc) * m, 0, 1)``...), so the values are the same bit for bit; the hue
    # shift is at most ±180° and wraps with one addition or subtraction, which equals np.mod's result exactly.
    # Nothing is broadcast along the length-3 colour axis (numpy would loop one pixel at a time there): the grey
    # image is expanded to three channels by OpenCV, the hue wraps with masked ufuncs instead of boolean indexing,
    # and the per-image means come from one reduction (row by row, the same pairwise sums as each image's own).
    n = len(draws)
    x = rgb.astype(np.float32)
    x /= np.float32(255.0)
    x *= _per_image([d.brightness for d in draws])
    x.clip(0.0, 1.0, out=x)
    means = _cvt(x, cv2.COLOR_RGB2GRAY).reshape(n, -1).mean(axis=1)
    x *= _per_image([d.contrast for d in draws])
    x += _per_image([(1.0 - d.contrast) * float(m) for d, m in zip(draws, means)])
    x.clip(0.0, 1.0, out=x)
    grey = _cvt(x, cv2.COLOR_RGB2GRAY)
    grey *= _per_image([1.0 - d.saturation for d in draws])[..., 0]
    x *= _per_image([d.saturation for d in draws])
    x += cv2.cvtColor(grey.reshape(-1, grey.shape[2]), cv2.COLOR_GRAY2RGB).reshape(x.shape)
    x.clip(0.0, 1.0, out=x)
    shifted = [i for i, d in enumerate(draws) if d.hue != 0.0]
    if shifted:
        whole = len(shifted) == len(draws)
        part = x if whole else x[shifted]
        hsv = _cvt(part, cv2.COLOR_RGB2HSV)  # float input: H in [0, 360)
        hue = hsv[..., 0]
        hue += _per_image([360.0 * draws[i].hue for i in shifted])[..., 0]
        below, above = hue < 0.0, hue >= 360.0  # both masks first, as np.mod: -1e-6 wraps to 360.0 and stays
        np.add(hue, np.float32(360.0), out=hue, where=below)
        np.subtract(hue, np.float32(360.0), out=hue, where=above)
        part = _cvt(hsv, cv2.COLOR_HSV2RGB)
        part.clip(0.0, 1.0, out=part)
        if whole:
            x = part
        else:
            x[shifted] = part
    for i, d in enumerate(draws):
        if d.blur:
            x[i] = cv2.GaussianBlur(x[i], (0, 0), sigmaX=d.sigma)
        if d.noise is not None:
            x[i] += d.noise
            x[i].clip(0.0, 1.0, out=x[i])
    return x


# --------------------------------------------------------------------------------------------------------------
# The builder.
# --------------------------------------------------------------------------------------------------------------


def _as_rgb(image: np.ndarray, where: str) -> np.ndarray:
    """Grey ``(H, W)``/``(H, W, 1)`` → stacked RGB, RGBA → RGB; anything else that is not uint8 RGB is an error."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"{where}: expected a uint8 image, got dtype {image.dtype}; decode it to 8-bit RGB first")
    if image.ndim == 2:
        image = image[..., None]
    if image.ndim != 3 or image.shape[2] not in (1, 3, 4):
        raise ValueError(f"{where}: expected an (H, W), (H, W, 1), (H, W, 3) or (H, W, 4) image, got {image.shape}")
    if image.shape[2] == 1:
        return np.repeat(image, 3, axis=2)
    return np.ascontiguousarray(image[..., :3])  # RGBA: alpha dropped (the caller decodes as RGB[A], not BGR)


class SampleBuilder:
    """Turn a ``HandRecord`` and its decoded image into a model-ready sample (see the module docstring).

    Args:
        image_size: side ``S`` of the square crop in pixels.
        scale_factor: crop side / max side of the valid joints' bounding box (2.2 as in Boukhayma's crop.py).
        augment: training augmentation; ``None`` or ``AugmentConfig(enabled=False)`` is the deterministic path.
        mean, std: per-channel RGB normalisation in [0, 1] units (ImageNet by default).
        border: ``"constant"`` (black) or ``"replicate"`` for pixels that fall outside the original image.
    """

    def __init__(
        self,
        image_size: int = 128,
        scale_factor: float = 2.2,
        augment: AugmentConfig | None = None,
        mean: tuple[float, float, float] = IMAGENET_MEAN,
        std: tuple[float, float, float] = IMAGENET_STD,
        border: str = "constant",
    ) -> None:
        if image_size < 1:
            raise ValueError(f"SampleBuilder: image_size must be a positive pixel count, got {image_size}")
        if scale_factor <= 0:
            raise ValueError(f"SampleBuilder: scale_factor must be > 0, got {scale_factor}")
        if border not in BORDERS:
            raise ValueError(f"SampleBuilder: border must be one of {sorted(BORDERS)}, got {border!r}")
        self.image_size = int(image_size)
        self.scale_factor = float(scale_factor)
        self.augment = augment if augment is not None else AugmentConfig(enabled=False)
        self.mean = tuple(float(v) for v in mean)
        self.std = tuple(float(v) for v in std)
        self.border = border

    def __call__(self, record: HandRecord, image: np.ndarray, rng: np.random.Generator | None = None) -> dict[str, Any]:
        """Build one sample: the one sample of :meth:`batch` of one.

        Args:
            record: the hand, in original-image coordinates.
            image: its decoded image, ``(H, W, 3)`` uint8 RGB (grey and RGBA are converted).
            rng: randomness for augmentation; ``None`` draws fresh OS entropy, which keeps DataLoader workers
                independent (numpy's global state would be duplicated by fork).

        Returns:
            ``image (3, S, S)`` float32 normalised; ``joints2d (21, 2)`` crop px; ``joints3d (21, 3)`` mm
            root-relative in the (mirrored, rotated) crop camera frame; ``root3d (3,)`` mm absolute (the wrist);
            ``valid2d``, ``inside2d``, ``valid3d`` ``(21,)`` bool (annotated joints); ``visible`` ``(21,)`` bool (the
            record's visibility, all True where the dataset gives none); ``has_visible``, ``has3d``, ``has_root3d``,
            ``has_K``, ``is_left`` bool; ``K_crop (3, 3)``; ``M``, ``M_inv (2, 3)`` original px ↔ crop px;
            ``rotation (3, 3)`` = R_z(θ); ``orig_size (2,)`` int64 ``(H, W)``; ``image_path`` str. Invalid joints are set to 0; without 3D or K
            the corresponding tensors are zeros.
        """
        return SampleBatch(self.batch([record], [image], [rng]))[0]

    def batch(
        self,
        records: Sequence[HandRecord],
        images: Sequence[np.ndarray],
        rngs: Sequence[np.random.Generator | None],
    ) -> dict[str, Any]:
        """The collated batch of ``records`` with their decoded images: every field of :meth:`__call__` stacked
        along a first axis of ``len(records)`` (the flags as bool tensors, ``image_path`` a list), as
        ``default_collate`` of the samples one at a time gives it, bit for bit.

        Each sample's random draws come from its own generator in a fixed order (rotation, scale, shift, then its
        colour draws), so a sample does not depend on its neighbours; the geometry is computed for the whole batch
        in array operations, each image is warped once (``cv2.warpAffine``), and the crops' colour augmentation and
        normalisation run as one vectorised pass over the stack (:func:`color_augment_images`,
        :func:`normalize_images`).
        """
        n = len(records)
        if not n or len(images) != n or len(rngs) != n:
            raise ValueError(
                f"SampleBuilder.batch: expected as many images and generators as records (at least one), got "
                f"{n} records, {len(images)} images, {len(rngs)} generators"
            )
        s = self.image_size
        aug = self.augment if self.augment.enabled else None
        rgbs = [_as_rgb(image, f"SampleBuilder({r.image_path!r})") for r, image in zip(records, images)]
        sizes = np.array([rgb.shape[:2] for rgb in rgbs], dtype=np.int64)  # (B, 2) = (H, W)
        valid2d = np.stack([r.valid2d for r in records])
        joints2d_orig = np.stack([r.joints2d for r in records])
        _check_placeable(records, joints2d_orig, valid2d, sizes)

        # Each sample's draws from its own generator, geometric first and always in the same order, so colour
        # settings never change the geometry.
        thetas, scales, shifts, draws = np.zeros(n), np.ones(n), np.zeros((n, 2)), []
        if aug is not None:
            for i, rng in enumerate(rngs):
                rng = np.random.default_rng() if rng is None else rng
                thetas[i] = math.radians(float(rng.uniform(-aug.rotation_deg, aug.rotation_deg)))
                scales[i] = float(rng.uniform(*aug.scale_range))
                shifts[i] = rng.uniform(-aug.translation, aug.translation, size=2)
                draws.append(draw_color(aug, rng, (s, s, 3)))

        # 1. Mirror (left hands only): u → (W − 1) − u, rounded to float32 as a mirrored record stores it.
        left = np.array([bool(r.is_left) for r in records])
        pts = joints2d_orig.astype(np.float64)
        pts[left] = _mirror_x(joints2d_orig[left], sizes[left, 1])
        mirror = np.zeros((n, 2, 3))
        mirror[:, 0, 0], mirror[:, 1, 1] = np.where(left, -1.0, 1.0), 1.0
        mirror[left, 0, 2] = sizes[left, 1] - 1.0
        has_k = np.array([r.K is not None for r in records])
        intrinsics = np.zeros((n, 3, 3))
        for i in np.flatnonzero(has_k):
            k = records[i].K
            intrinsics[i] = mirror_intrinsics(k, int(sizes[i, 1])).astype(np.float32) if left[i] else k

        # 2. Rotate: about the principal point if K is known, else about the valid joints' box centre (2D only;
        #    there the pivot only shifts the rotated joints, which the crop below re-centres).
        pivots = intrinsics.copy()
        if not has_k.all():
            lo, hi = _valid_box(pts, valid2d)
            centre = 0.5 * (lo + hi)
            plain = ~has_k
            pivots[plain] = np.eye(3)
            pivots[plain, :2, 2] = centre[plain]
        rot = rotation_about_principal_point(pivots, thetas, [f"sample {r.image_path!r}" for r in records])
        pts = apply_affine(rot, pts)

        # 3. Square crop around the rotated valid joints (or the record's own crop points, HandRecord.crop2d).
        lo, hi = _valid_box(pts, valid2d)
        for i in (i for i, r in enumerate(records) if r.crop2d is not None):
            crop2d = _mirror_x(records[i].crop2d, int(sizes[i, 1])) if left[i] else records[i].crop2d
            box = apply_affine(rot[i], crop2d.astype(np.float64))
            lo[i], hi[i] = box.min(axis=0), box.max(axis=0)
        # A 1-px floor keeps the crop defined when the valid joints coincide.
        side = np.maximum((hi - lo).max(axis=1), 1.0) * self.scale_factor * scales
        centre = 0.5 * (lo + hi) + shifts * side[:, None]
        a_crop = crop_affine(centre, side, s)
        joints2d = apply_affine(a_crop, pts)

        # 4. One warp of each original image.
        m = compose_affine(a_crop, compose_affine(rot, mirror))
        crops = np.empty((n, s, s, 3), dtype=np.uint8)
        for i, rgb in enumerate(rgbs):
            cv2.warpAffine(rgb, m[i], (s, s), dst=crops[i], flags=cv2.INTER_LINEAR,
                           borderMode=BORDERS[self.border], borderValue=(0, 0, 0))  # fmt: skip
        m_inv = np.stack([invert_affine(mi) for mi in m])

        # 5./7. 3D targets (root-relative, in the rotated camera frame) and crop intrinsics.
        valid3d = np.stack([r.valid3d for r in records])
        given3d = np.array([r.joints3d is not None for r in records])
        joints3d_cam = np.zeros((n, NUM_JOINTS, 3))
        for i in np.flatnonzero(given3d):
            j = records[i].joints3d
            joints3d_cam[i] = j * _MIRROR_3D if left[i] else j
        rotation = rotation_z(thetas)
        rotated = joints3d_cam @ rotation.swapaxes(-1, -2)
        root3d = np.where(given3d[:, None], rotated[:, ROOT], 0.0)
        joints3d = np.where(given3d[:, None, None] & valid3d[..., None], rotated - root3d[:, None], 0.0)
        k_crop = np.where(has_k[:, None, None], _to3x3(a_crop) @ intrinsics, 0.0)
        has3d = given3d & valid3d.any(axis=1)

        inside2d = valid2d & np.all((joints2d >= -0.5) & (joints2d < s - 0.5), axis=2)
        joints2d = np.where(valid2d[..., None], joints2d, 0.0)

        # 6. Colour augmentation and normalisation of the crops, the whole stack at once.
        pixels = color_augment_images(crops, draws) if aug is not None else crops
        return {
            "image": normalize_images(pixels, self.mean, self.std),
            "joints2d": _f32(joints2d),
            "joints3d": _f32(joints3d),
            "root3d": _f32(root3d),
            "valid2d": torch.from_numpy(valid2d),
            "inside2d": torch.from_numpy(inside2d),
            "valid3d": torch.from_numpy(valid3d),
            # Visibility is reported, never applied to the targets: losses use every annotated joint.
            "visible": torch.from_numpy(np.stack([r.visible_or_all for r in records])),
            "has_visible": torch.tensor([r.visible is not None for r in records]),
            "has3d": torch.from_numpy(has3d),
            "has_root3d": torch.from_numpy(has3d & valid3d[:, ROOT]),
            "K_crop": _f32(k_crop),
            "has_K": torch.from_numpy(has_k),
            "M": _f32(m),
            "M_inv": _f32(m_inv),
            "rotation": _f32(rotation),
            "is_left": torch.from_numpy(left),
            "orig_size": torch.from_numpy(sizes),
            "image_path": [str(r.image_path) for r in records],
        }


class SampleBatch(Sequence):
    """A collated batch (:meth:`SampleBuilder.batch`) seen as the sequence of its samples: ``batch[i]`` is sample
    ``i`` as :meth:`SampleBuilder.__call__` gives it (tensors are views of the batch's; a field with one value per
    sample, a flag or the ``index``, a Python scalar, as ``default_collate`` stacks such scalars), and
    :attr:`collated` the batch itself, which :func:`collate_samples` hands on without stacking anything again. The
    datasets' ``__getitems__`` return it, so a DataLoader with PyTorch's default collation still gets a list-like of
    samples."""

    def __init__(self, collated: dict[str, Any]) -> None:
        self.collated = collated
        self._len = len(collated["image_path"])

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, i: int) -> dict[str, Any]:  # type: ignore[override]
        if not -self._len <= i < self._len:
            raise IndexError(f"SampleBatch: sample {i} of a batch of {self._len}")
        out: dict[str, Any] = {}
        for key, value in self.collated.items():
            scalar = isinstance(value, torch.Tensor) and value.ndim == 1
            out[key] = value[i].item() if scalar else value[i]
        return out


def collate_samples(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The data loaders' collation: a :class:`SampleBatch` is already collated; anything else goes through
    ``torch.utils.data.default_collate``."""
    if isinstance(samples, SampleBatch):
        return samples.collated
    return torch.utils.data.default_collate(samples)


def _valid_box(points: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample bounding box ``(lo, hi)``, each ``(B, 2)``, of the ``valid`` ``(B, N)`` points of ``(B, N, 2)``."""
    mask = valid[..., None]
    return np.where(mask, points, np.inf).min(axis=1), np.where(mask, points, -np.inf).max(axis=1)


def _f32(a: np.ndarray) -> torch.Tensor:
    """A float32 tensor of its own (``torch.from_numpy`` of a float32 copy: a third of ``torch.as_tensor``'s cost
    for these small arrays, the same rounding)."""
    return torch.from_numpy(np.array(a, dtype=np.float32))


def _check_placeable(
    records: Sequence[HandRecord], joints2d: np.ndarray, valid2d: np.ndarray, sizes: np.ndarray
) -> None:
    """Reject a record whose crop cannot be placed: fewer than 2 valid 2D joints, or an image that cannot be the
    record's (the valid joints' box misses the ``(H, W)`` image of ``sizes`` entirely)."""
    counts = valid2d.sum(axis=1)
    if (counts < 2).any():
        i = int(np.argmax(counts < 2))
        raise ValueError(
            f"SampleBuilder({records[i].image_path!r}): needs at least 2 valid 2D joints to place the crop, got "
            f"{int(counts[i])}; drop such records in the dataset reader"
        )
    lo, hi = _valid_box(joints2d.astype(np.float64), valid2d)
    height, width = sizes[:, 0], sizes[:, 1]
    outside = (hi[:, 0] < -0.5) | (hi[:, 1] < -0.5) | (lo[:, 0] > width - 0.5) | (lo[:, 1] > height - 0.5)
    if outside.any():
        i = int(np.argmax(outside))
        raise ValueError(
            f"SampleBuilder({records[i].image_path!r}): the valid 2D joints span x [{lo[i, 0]:.1f}, {hi[i, 0]:.1f}], "
            f"y [{lo[i, 1]:.1f}, {hi[i, 1]:.1f}] px, entirely outside the {width[i]}x{height[i]} image; the image "
            "does not match the record (wrong file, or a reader that rescaled the image or the joints)"
        )
