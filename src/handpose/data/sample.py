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

Batches: ``SampleBuilder.build`` makes everything of a sample but its final pixels (every random draw included) and
``SampleBuilder.finish`` applies the colour augmentation and the normalisation to a list of them at once, one
vectorised pass per step over the stacked crops; each sample comes out bit for bit as ``SampleBuilder.__call__``
(a batch of one) builds it alone. The data loaders fetch through it (``__getitems__``).
"""

from __future__ import annotations

import dataclasses
import math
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


def rotation_z(theta: float) -> np.ndarray:
    """``R_z(θ)``, ``(3, 3)`` float64, θ in radians (rotation about the camera's optical axis)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _to3x3(m: np.ndarray) -> np.ndarray:
    out = np.empty((3, 3))  # filled, not np.vstack'ed: this runs several times per training sample
    out[:2] = m
    out[2] = (0.0, 0.0, 1.0)
    return out


def compose_affine(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a ∘ b``: the ``(2, 3)`` affine that applies ``b`` first, then ``a``."""
    return (_to3x3(a) @ _to3x3(b))[:2]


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
        joints3d = record.joints3d * np.array([-1.0, 1.0, 1.0], dtype=np.float32)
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


def _mirror_x(points: np.ndarray, image_width: int) -> np.ndarray:
    out = points.astype(np.float64)
    out[:, 0] = (image_width - 1.0) - out[:, 0]
    return out.astype(np.float32)


def mirror_image(image: np.ndarray) -> np.ndarray:
    """Horizontally flipped copy of an ``(H, W[, C])`` image (matches ``mirror_record``'s ``u → (W − 1) − u``)."""
    return np.ascontiguousarray(image[:, ::-1])


def rotation_about_principal_point(K: np.ndarray, theta: float) -> np.ndarray:
    """Image map of rotating the camera by ``R_z(θ)`` about its optical axis: ``(K·R_z(θ)·K⁻¹)[:2]``, ``(2, 3)``.

    ``K`` is a ``(3, 3)`` pinhole matrix (last row ``0 0 1``), θ in radians. For such a K the homography is exactly
    affine and keeps the principal point fixed; with ``fx ≠ fy`` it is a rotation of the normalised coordinates.
    """
    K = np.asarray(K, dtype=np.float64)
    k20, k21, k22 = (float(v) for v in K[2])  # np.allclose's test, without its cost on every training sample
    if not (abs(k20) <= 1e-8 and abs(k21) <= 1e-8 and abs(k22 - 1.0) <= 1e-8 + 1e-5):
        raise ValueError(f"rotation_about_principal_point: K's last row must be [0, 0, 1], got {K[2].tolist()}")
    return (K @ rotation_z(theta) @ np.linalg.inv(K))[:2]


def crop_affine(center: np.ndarray | tuple[float, float], side: float, out_size: int) -> np.ndarray:
    """Scale + translation mapping the square of ``side`` px centred on ``center`` (px) to ``[−0.5, S − 0.5)²``.

    Returns ``(2, 3)`` float64 with ``S = out_size``; ``center`` lands on ``((S − 1)/2, (S − 1)/2)``, the centre of
    the output image under the integer-pixel-centre convention.
    """
    if side <= 0:
        raise ValueError(f"crop_affine: side must be > 0 px, got {side}")
    s = out_size / side
    cx, cy = (float(v) for v in center)
    half = (out_size - 1) / 2.0
    return np.array([[s, 0.0, half - s * cx], [0.0, s, half - s * cy]])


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

    def __call__(
        self, record: HandRecord, image: np.ndarray, rng: np.random.Generator | None = None
    ) -> dict[str, Any]:
        """Build one sample: :meth:`finish` of a one-element list of :meth:`build`.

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
        return self.finish([self.build(record, image, rng)])[0]

    def build(
        self, record: HandRecord, image: np.ndarray, rng: np.random.Generator | None = None
    ) -> PendingSample:
        """Everything of one sample but its pixels' colour and normalisation, which :meth:`finish` applies to a whole
        batch at once; every random draw is made here, in the order :meth:`__call__` has always made them."""
        where = f"SampleBuilder({record.image_path!r})"
        rgb = _as_rgb(image, where)
        height, width = rgb.shape[:2]
        n_valid = int(record.valid2d.sum())
        if n_valid < 2:
            raise ValueError(
                f"{where}: needs at least 2 valid 2D joints to place the crop, got {n_valid}; "
                "drop such records in the dataset reader"
            )
        _check_overlap(record, width, height, where)

        aug = self.augment if self.augment.enabled else None
        if aug is not None and rng is None:
            rng = np.random.default_rng()
        # Geometric draws first and always in the same order, so colour settings never change the geometry.
        theta = math.radians(float(rng.uniform(-aug.rotation_deg, aug.rotation_deg))) if aug else 0.0
        scale = float(rng.uniform(*aug.scale_range)) if aug else 1.0
        shift = rng.uniform(-aug.translation, aug.translation, size=2) if aug else np.zeros(2)

        # 1. Mirror (left hands only).
        rec = mirror_record(record, width) if record.is_left else record
        mirror = mirror_affine(width) if record.is_left else np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
        valid2d = rec.valid2d
        pts = rec.joints2d.astype(np.float64)

        # 2. Rotate: about the principal point if K is known, else about the joints' box centre (2D only; there
        #    the pivot only shifts the rotated joints, which the crop below re-centres, so any pivot gives one M).
        if rec.K is not None:
            rot = rotation_about_principal_point(rec.K, theta)
        else:
            lo, hi = pts[valid2d].min(axis=0), pts[valid2d].max(axis=0)
            pivot = 0.5 * (lo + hi)
            rot = rotation_about_principal_point(np.array([[1, 0, pivot[0]], [0, 1, pivot[1]], [0, 0, 1]]), theta)
        pts = apply_affine(rot, pts)

        # 3. Square crop around the rotated valid joints (or the record's own crop points, HandRecord.crop2d).
        box = pts[valid2d] if rec.crop2d is None else apply_affine(rot, rec.crop2d.astype(np.float64))
        lo, hi = box.min(axis=0), box.max(axis=0)
        # A 1-px floor keeps the crop defined when the valid joints coincide.
        side = max(float((hi - lo).max()), 1.0) * self.scale_factor * scale
        center = 0.5 * (lo + hi) + shift * side
        a_crop = crop_affine(center, side, self.image_size)
        joints2d = apply_affine(a_crop, pts)

        # 4. One warp of the original image.
        m = compose_affine(a_crop, compose_affine(rot, mirror))
        crop = cv2.warpAffine(
            rgb,
            m,
            (self.image_size, self.image_size),
            flags=cv2.INTER_LINEAR,
            borderMode=BORDERS[self.border],
            borderValue=(0, 0, 0),
        )

        # 6. Colour augmentation of the crop: drawn here, applied with the rest of the batch in finish(), as is the
        #    normalisation.
        draws = draw_color(aug, rng, crop.shape) if aug else None

        # 5./7. 3D targets and crop intrinsics.
        rotation = rotation_z(theta)
        has3d = rec.joints3d is not None and bool(rec.valid3d.any())
        joints3d = np.zeros((NUM_JOINTS, 3))
        root3d = np.zeros(3)
        if rec.joints3d is not None:
            rotated = rec.joints3d.astype(np.float64) @ rotation.T
            root3d = rotated[ROOT]
            joints3d = np.where(rec.valid3d[:, None], rotated - root3d, 0.0)
        k_crop = _to3x3(a_crop) @ rec.K.astype(np.float64) if rec.K is not None else np.zeros((3, 3))

        s = self.image_size
        inside2d = valid2d & np.all((joints2d >= -0.5) & (joints2d < s - 0.5), axis=1)
        joints2d = np.where(valid2d[:, None], joints2d, 0.0)

        fields = {
            "joints2d": _f32(joints2d),
            "joints3d": _f32(joints3d),
            "root3d": _f32(root3d),
            "valid2d": torch.from_numpy(valid2d.copy()),
            "inside2d": torch.from_numpy(inside2d),
            "valid3d": torch.from_numpy(rec.valid3d.copy()),
            # Visibility is reported, never applied to the targets: losses use every annotated joint.
            "visible": torch.from_numpy(rec.visible_or_all.copy()),
            "has_visible": rec.visible is not None,
            "has3d": has3d,
            "has_root3d": has3d and bool(rec.valid3d[ROOT]),
            "K_crop": _f32(k_crop),
            "has_K": rec.K is not None,
            "M": _f32(m),
            "M_inv": _f32(invert_affine(m)),
            "rotation": _f32(rotation),
            "is_left": bool(record.is_left),
            "orig_size": torch.from_numpy(np.array([height, width], dtype=np.int64)),
            "image_path": str(record.image_path),
        }
        return PendingSample(crop, draws, fields)

    def finish(self, pending: list[PendingSample]) -> list[dict[str, Any]]:
        """The samples of :meth:`build` results with their ``image``: the crops' colour augmentation and
        normalisation in one vectorised pass over the stack (:func:`color_augment_images`,
        :func:`normalize_images`), each sample bit for bit as :meth:`__call__` builds it alone."""
        if not pending:
            return []
        crops = np.stack([p.crop for p in pending])
        draws = [p.draws for p in pending]
        if all(d is not None for d in draws):
            crops = color_augment_images(crops, draws)  # type: ignore[arg-type]
        elif any(d is not None for d in draws):
            raise ValueError("SampleBuilder.finish: a batch mixes augmented and plain samples; finish them apart")
        images = normalize_images(crops, self.mean, self.std)
        return [{"image": image, **p.fields} for image, p in zip(images, pending)]


@dataclass
class PendingSample:
    """A sample from :meth:`SampleBuilder.build`: its ``(S, S, 3)`` uint8 crop, its colour draws (None without
    augmentation) and every other field of the sample."""

    crop: np.ndarray
    draws: ColorDraws | None
    fields: dict[str, Any]


def _f32(a: np.ndarray) -> torch.Tensor:
    """A float32 tensor of its own (``torch.from_numpy`` of a float32 copy: a third of ``torch.as_tensor``'s cost
    for these small arrays, the same rounding)."""
    return torch.from_numpy(np.array(a, dtype=np.float32))


def _check_overlap(record: HandRecord, width: int, height: int, where: str) -> None:
    """Reject an image that cannot be the record's: the valid joints' box misses the image entirely."""
    pts = record.joints2d[record.valid2d]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if hi[0] < -0.5 or hi[1] < -0.5 or lo[0] > width - 0.5 or lo[1] > height - 0.5:
        raise ValueError(
            f"{where}: the valid 2D joints span x [{lo[0]:.1f}, {hi[0]:.1f}], y [{lo[1]:.1f}, {hi[1]:.1f}] px, "
            f"entirely outside the {width}x{height} image; the image does not match the record "
            "(wrong file, or a reader that rescaled the image or the joints)"
        )
