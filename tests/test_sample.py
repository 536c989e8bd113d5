"""Tests of the shared sample builder (``handpose.data.sample``): geometry invariants and known answers."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import default_collate

from handpose.data.record import HandRecord
from handpose.data.sample import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    AugmentConfig,
    SampleBatch,
    SampleBuilder,
    apply_affine,
    color_augment,
    compose_affine,
    crop_affine,
    denormalize_image,
    invert_affine,
    joints3d_to_camera,
    mirror_image,
    mirror_record,
    normalize_image,
    normalize_images,
    rotation_about_principal_point,
    to_original_image,
)
from tests.helpers import assert_same_samples

H, W = 240, 320
K_SQUARE = np.array([[500.0, 0.0, 150.0], [0.0, 500.0, 110.0], [0.0, 0.0, 1.0]])  # cx, cy off-centre
K_ANISO = np.array([[520.0, 0.0, 170.0], [0.0, 470.0, 130.0], [0.0, 0.0, 1.0]])  # fx != fy
STRONG = AugmentConfig(scale_range=(0.8, 1.25), rotation_deg=180.0, translation=0.1)


def project(points3d: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection written out per coordinate (independent of the module's matrix code)."""
    x, y, z = points3d[:, 0], points3d[:, 1], points3d[:, 2]
    u = K[0, 0] * x / z + K[0, 1] * y / z + K[0, 2]
    v = K[1, 1] * y / z + K[1, 2]
    return np.stack([u, v], axis=1)


def make_record(K: np.ndarray = K_SQUARE, is_left: bool = False, seed: int = 0, with3d: bool = True) -> HandRecord:
    """A hand-ish cloud of 21 joints ~60 px across, 2D = exact projection of 3D."""
    rng = np.random.default_rng(seed)
    wrist = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(450, 550)])
    joints3d = wrist + np.vstack([np.zeros(3), rng.normal(0.0, 25.0, size=(20, 3))])
    joints2d = project(joints3d, K)
    return HandRecord(
        image_path=f"synthetic/{seed:03d}.png",
        joints2d=joints2d,
        joints3d=joints3d if with3d else None,
        valid2d=np.ones(21, bool),
        valid3d=np.full(21, with3d),
        K=K if with3d else None,
        is_left=is_left,
        meta={"dataset": "test"},
    )


def dot_image(center: np.ndarray, radius: int = 4) -> np.ndarray:
    """Black RGB image with one white anti-aliased disc at a sub-pixel centre (cv2 fixed-point ``shift``)."""
    img = np.zeros((H, W, 3), np.uint8)
    shift = 4
    c = tuple(int(round(v * (1 << shift))) for v in center)
    cv2.circle(img, c, radius << shift, (255, 255, 255), thickness=-1, lineType=cv2.LINE_AA, shift=shift)
    return img


def bright_centroid(rgb: np.ndarray) -> np.ndarray:
    """Intensity-weighted centroid (x, y) of the pixels brighter than halfway between background and peak."""
    grey = rgb.astype(np.float64).mean(axis=2)
    lo, hi = np.median(grey), grey.max()
    w = np.clip(grey - 0.5 * (lo + hi), 0.0, None)
    ys, xs = np.mgrid[: grey.shape[0], : grey.shape[1]]
    return np.array([(w * xs).sum(), (w * ys).sum()]) / w.sum()


# ---------------------------------------------------------------------------------------------------- helpers


def test_crop_affine_known_answer() -> None:
    # Square of side 64 centred on (100, 50) → 32 px: scale 0.5, pixel-area edges map onto [-0.5, 31.5).
    m = crop_affine((100.0, 50.0), 64.0, 32)
    got = apply_affine(m, np.array([[100.0, 50.0], [68.0, 18.0], [132.0, 82.0]]))
    np.testing.assert_allclose(got, [[15.5, 15.5], [-0.5, -0.5], [31.5, 31.5]], atol=1e-12)


def test_rotation_about_principal_point_known_answer_and_projection() -> None:
    # 90°: R_z maps x → y, so an offset (+10, 0) from the principal point goes to (0, +10); the pp is fixed.
    m = rotation_about_principal_point(K_SQUARE, math.pi / 2)
    c = K_SQUARE[:2, 2]
    np.testing.assert_allclose(apply_affine(m, np.array([c, c + [10.0, 0.0]])), [c, c + [0.0, 10.0]], atol=1e-9)
    # fx != fy: the affine map equals projecting the rotated 3D points.
    theta = 0.7
    rz = np.array([[math.cos(theta), -math.sin(theta), 0], [math.sin(theta), math.cos(theta), 0], [0, 0, 1]])
    pts = make_record(K_ANISO).joints3d.astype(np.float64)
    np.testing.assert_allclose(
        apply_affine(rotation_about_principal_point(K_ANISO, theta), project(pts, K_ANISO)),
        project(pts @ rz.T, K_ANISO),
        atol=1e-9,
    )


def test_compose_invert_apply() -> None:
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(2, 3)), rng.normal(size=(2, 3))
    p = rng.normal(size=(7, 2)) * 100
    np.testing.assert_allclose(apply_affine(compose_affine(a, b), p), apply_affine(a, apply_affine(b, p)), atol=1e-9)
    np.testing.assert_allclose(apply_affine(invert_affine(a), apply_affine(a, p)), p, atol=1e-9)
    # Cross-check apply_affine against homogeneous matrix products, batched and in torch.
    hom = np.concatenate([p, np.ones((7, 1))], axis=1) @ a.T
    batched = apply_affine(torch.tensor(np.stack([a, b])), torch.tensor(np.stack([p, p])))
    np.testing.assert_allclose(batched[0].numpy(), hom, atol=1e-9)
    with pytest.raises(ValueError, match="singular"):
        invert_affine(np.zeros((2, 3)))


# --------------------------------------------------------------------------------------------------- mirroring


@pytest.mark.parametrize("K", [K_SQUARE, K_ANISO, np.array([[500.0, 3.0, 140.0], [0, 480.0, 100.0], [0, 0, 1]])])
def test_mirror_consistency_and_involution(K: np.ndarray) -> None:
    rec = make_record(K, seed=3)
    mir = mirror_record(rec, W)
    assert mir.is_left is True and rec.is_left is False
    np.testing.assert_allclose(mir.joints2d[:, 0], (W - 1) - rec.joints2d[:, 0], atol=1e-4)
    np.testing.assert_allclose(mir.joints3d[:, 0], -rec.joints3d[:, 0])
    assert mir.K[0, 0] > 0 and mir.K[0, 2] == pytest.approx((W - 1) - K[0, 2])
    np.testing.assert_allclose(project(mir.joints3d.astype(np.float64), mir.K), mir.joints2d, atol=1e-3)
    back = mirror_record(mir, W)
    np.testing.assert_allclose(back.joints2d, rec.joints2d, atol=1e-4)
    np.testing.assert_array_equal(back.joints3d, rec.joints3d)
    np.testing.assert_allclose(back.K, rec.K, atol=1e-5)
    assert back.is_left == rec.is_left and back.meta == rec.meta


@pytest.mark.parametrize("with_crop_points", [False, True], ids=["joints' box", "crop2d"])
def test_a_left_hand_is_built_as_the_mirrored_right_hand(with_crop_points: bool) -> None:
    """The builder mirrors left hands inside its batched geometry; that must agree with mirroring first
    (``mirror_record`` + ``mirror_image``, the reference) and building the right hand it gives: the same labels,
    intrinsics and crop, the warp differing only by the flip it no longer applies, the pixels within interpolation
    rounding."""
    rec = make_record(K_ANISO, is_left=True, seed=21)
    if with_crop_points:
        lo, hi = rec.joints2d.min(axis=0), rec.joints2d.max(axis=0)
        rec = dataclasses.replace(rec, crop2d=np.array([lo - 12.0, hi + [25.0, 4.0]], dtype=np.float32))
    img = np.random.default_rng(4).integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    img = cv2.GaussianBlur(img, (0, 0), 3.0)  # smooth, so interpolation rounding stays below a level or two
    builder = SampleBuilder(image_size=64, augment=STRONG)
    left = builder(rec, img, np.random.default_rng(9))
    right = builder(mirror_record(rec, W), mirror_image(img), np.random.default_rng(9))
    assert left["is_left"] and not right["is_left"]
    for key in ("joints2d", "joints3d", "K_crop", "rotation", "valid2d", "inside2d", "valid3d"):
        np.testing.assert_allclose(left[key].double().numpy(), right[key].double().numpy(), atol=1e-3, err_msg=key)
    flip = np.array([[-1.0, 0.0, W - 1.0], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose(left["M"].double().numpy(), compose_affine(right["M"].double().numpy(), flip), atol=1e-3)
    diff = np.abs(denormalize_image(left["image"]).astype(int) - denormalize_image(right["image"]).astype(int))
    assert diff.mean() < 0.5 and diff.max() <= 3


def test_mirror_image_involution_and_pixel_convention() -> None:
    img = np.random.default_rng(0).integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    np.testing.assert_array_equal(mirror_image(mirror_image(img)), img)
    # Column u of the original is column (W - 1) - u of the mirror, as mirror_record assumes.
    np.testing.assert_array_equal(mirror_image(img)[:, W - 1 - 17], img[:, 17])


# ------------------------------------------------------------------------------------------------ the builder


@pytest.mark.parametrize("K", [K_SQUARE, K_ANISO], ids=["fx=fy", "fx!=fy"])
@pytest.mark.parametrize("is_left", [False, True], ids=["right", "left"])
def test_projection_and_mapping_back_under_augmentation(K: np.ndarray, is_left: bool) -> None:
    builder = SampleBuilder(image_size=64, augment=STRONG)
    for seed in range(4):
        rec = make_record(K, is_left=is_left, seed=seed)
        s = builder(rec, np.zeros((H, W, 3), np.uint8), np.random.default_rng(seed))
        k_crop = s["K_crop"].double().numpy()
        j3 = (s["joints3d"] + s["root3d"]).double().numpy()
        j2 = s["joints2d"].double().numpy()
        np.testing.assert_allclose(project(j3, k_crop), j2, atol=1e-3)
        np.testing.assert_allclose(to_original_image(s["joints2d"], s["M_inv"]).numpy(), rec.joints2d, atol=1e-3)
        rel = rec.joints3d - rec.joints3d[0]
        np.testing.assert_allclose(joints3d_to_camera(s["joints3d"], s["rotation"], s["is_left"]), rel, atol=1e-3)
        assert s["is_left"] is is_left and s["has3d"] and s["has_K"]
        assert s["orig_size"].tolist() == [H, W]


@pytest.mark.parametrize("is_left", [False, True], ids=["right", "left"])
def test_bright_dot_follows_the_warp(is_left: bool) -> None:
    # Colour jitter on as well: it must not move the dot.
    builder = SampleBuilder(image_size=128, augment=dataclasses.replace(STRONG, blur_prob=0.5))
    for seed in range(3):
        rec = make_record(K_SQUARE, is_left=is_left, seed=10 + seed)
        joint = 8
        s = builder(rec, dot_image(rec.joints2d[joint]), np.random.default_rng(seed))
        found = bright_centroid(denormalize_image(s["image"]))
        assert np.linalg.norm(found - s["joints2d"][joint].numpy()) < 0.5  # measured <= 0.13 px


def test_eval_path_is_deterministic_and_crop_has_margin() -> None:
    rec = make_record(K_ANISO, is_left=True, seed=5)
    img = np.random.default_rng(0).integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    builder = SampleBuilder(image_size=128, scale_factor=2.2, augment=AugmentConfig(enabled=False))
    a, b = builder(rec, img, np.random.default_rng(1)), builder(rec, img, np.random.default_rng(2))
    for key in ("image", "joints2d", "M", "K_crop"):
        assert torch.equal(a[key], b[key]), key
    assert torch.equal(a["rotation"], torch.eye(3))
    # Box of the joints: centred on the crop centre, longer side = S / 2.2, so the margin is S (1 - 1/2.2) / 2.
    j2 = a["joints2d"].numpy()
    lo, hi = j2.min(axis=0), j2.max(axis=0)
    np.testing.assert_allclose(0.5 * (lo + hi), [63.5, 63.5], atol=1e-3)
    assert (hi - lo).max() == pytest.approx(128 / 2.2, abs=1e-3)
    margin = 128 * (1 - 1 / 2.2) / 2
    assert np.min(np.concatenate([lo + 0.5, 127.5 - hi])) == pytest.approx(margin, abs=1e-3)
    assert a["inside2d"].all()


def test_color_augmentation_changes_pixels_not_geometry() -> None:
    rec = make_record(K_SQUARE, seed=7)
    img = np.random.default_rng(0).integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    colour_only = AugmentConfig(scale_range=(1.0, 1.0), rotation_deg=0.0, translation=0.0, blur_prob=0.0)
    plain = SampleBuilder(augment=AugmentConfig(enabled=False))(rec, img)
    jittered = SampleBuilder(augment=colour_only)(rec, img, np.random.default_rng(3))
    for key in ("joints2d", "joints3d", "M", "K_crop"):
        torch.testing.assert_close(jittered[key], plain[key], atol=1e-6, rtol=0)
    diff = np.abs(denormalize_image(jittered["image"]).astype(int) - denormalize_image(plain["image"]).astype(int))
    assert diff.mean() > 5.0


def _reference_colour(rgb: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """The colour augmentation written as plain expressions (np.clip, np.mod), same draws in the same order."""
    b, c, s, h = cfg.color_jitter
    fb, fc, fs = (float(rng.uniform(max(0.0, 1.0 - v), 1.0 + v)) for v in (b, c, s))
    dh = float(rng.uniform(-h, h))
    blur, sigma = rng.random() < cfg.blur_prob, float(rng.uniform(0.5, 1.5))
    x = np.clip(rgb.astype(np.float32) / 255.0 * fb, 0.0, 1.0)
    x = np.clip(fc * x + (1.0 - fc) * float(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).mean()), 0.0, 1.0)
    x = np.clip(fs * x + (1.0 - fs) * cv2.cvtColor(x, cv2.COLOR_RGB2GRAY)[..., None], 0.0, 1.0)
    if dh != 0.0:
        hsv = cv2.cvtColor(x, cv2.COLOR_RGB2HSV)
        hsv[..., 0] = np.mod(hsv[..., 0] + 360.0 * dh, 360.0)
        x = np.clip(cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB), 0.0, 1.0)
    if blur:
        x = cv2.GaussianBlur(x, (0, 0), sigmaX=sigma)
    if cfg.noise_std > 0:
        x = np.clip(x + rng.normal(0.0, cfg.noise_std, x.shape).astype(np.float32), 0.0, 1.0)
    return x


@pytest.mark.parametrize(
    "cfg",
    [
        AugmentConfig(),  # the default jitter
        AugmentConfig(color_jitter=(0.6, 0.6, 0.6, 0.5), blur_prob=0.5, noise_std=0.05),  # every branch, full hue
    ],
)
def test_color_augment_equals_the_plain_formulas_bit_for_bit(cfg: AugmentConfig) -> None:
    """The in-place implementation changes no value: equal to the plain expressions on every seed, hue wrap included
    (saturated primaries put hues at 0 / 120 / 240 degrees, where a shift crosses 0 and 360)."""
    gen = np.random.default_rng(0)
    images = [gen.integers(0, 256, size=(32, 32, 3), dtype=np.uint8) for _ in range(4)]
    primaries = np.zeros((32, 32, 3), np.uint8)
    primaries[:, :11, 0], primaries[:, 11:22, 1], primaries[:, 22:, 2] = 255, 200, 230
    primaries[::2, :11, 2] = 3  # hues just below 360 / just above 0
    images.append(primaries)
    for seed in range(200):
        rgb = images[seed % len(images)]
        got = color_augment(rgb, cfg, np.random.default_rng(seed))
        want = _reference_colour(rgb, cfg, np.random.default_rng(seed))
        assert got.dtype == np.float32 and got.shape == rgb.shape
        np.testing.assert_array_equal(got, want, err_msg=f"seed {seed}")


@pytest.mark.parametrize(
    "cfg",
    [
        AugmentConfig(enabled=False),
        AugmentConfig(),  # the default jitter
        dataclasses.replace(STRONG, color_jitter=(0.6, 0.6, 0.6, 0.5), blur_prob=0.5, noise_std=0.05),
    ],
)
def test_a_batch_gives_each_sample_as_built_alone(cfg: AugmentConfig) -> None:
    """The training loader builds a batch at once (``SampleBuilder.batch``: the geometry in array operations, the
    pixels finished as one stack); every sample of it equals the one ``SampleBuilder.__call__`` builds alone from
    the same draws, bit for bit, whatever its neighbours (left and right hands, with and without 3D and K, own crop
    points, different images and colour draws), and the batch is ``default_collate`` of those samples."""
    builder = SampleBuilder(image_size=48, augment=cfg)
    gen = np.random.default_rng(5)
    records = [make_record(K_SQUARE if i % 3 else K_ANISO, is_left=i % 2 == 1, seed=i, with3d=i != 4) for i in range(7)]
    records[5] = dataclasses.replace(records[5], K=None)  # 2D only: rotated about its joints' box
    records[6] = dataclasses.replace(records[6], crop2d=records[6].joints2d[:5] + 3.0)  # its own crop points
    records[3] = dataclasses.replace(records[3], valid2d=np.arange(21) % 4 != 1)  # some joints not annotated
    images = [gen.integers(0, 256, size=(H, W, 3), dtype=np.uint8) for _ in records]
    images[2][:, :, 1:] = 0  # saturated reds: hues near 0 / 360, where a shift wraps
    rng = (lambda i: np.random.default_rng(100 + i)) if cfg.enabled else (lambda i: None)
    alone = [builder(r, im, rng(i)) for i, (r, im) in enumerate(zip(records, images))]
    together = builder.batch(records, images, [rng(i) for i in range(len(records))])
    assert_same_samples(list(SampleBatch(together)), alone)
    assert_same_samples([together], [default_collate(alone)])
    # and a batch in another order gives the same samples in that order
    order = [3, 0, 6, 1, 5]
    assert_same_samples(list(SampleBatch(builder.batch([records[i] for i in order], [images[i] for i in order],
                                                       [rng(i) for i in order]))),
                        [alone[i] for i in order])  # fmt: skip


def test_a_batch_names_the_sample_it_cannot_build() -> None:
    """A record the builder cannot place stops the batch with an error that names that record's image."""
    builder = SampleBuilder(image_size=32)
    good, img = make_record(), np.zeros((H, W, 3), np.uint8)
    lone = dataclasses.replace(make_record(), image_path="lone.png", valid2d=np.arange(21) == 0)
    with pytest.raises(ValueError, match=r"lone\.png.*at least 2 valid 2D joints"):
        builder.batch([good, lone], [img, img], [None, None])
    away = dataclasses.replace(make_record(), image_path="away.png", joints2d=make_record().joints2d + 10 * W)
    with pytest.raises(ValueError, match=r"away\.png.*entirely outside"):
        builder.batch([away, good], [img, img], [None, None])
    tilted = dataclasses.replace(
        make_record(), image_path="tilted.png", K=K_SQUARE + np.array([[0, 0, 0], [0, 0, 0], [0.1, 0, 0]])
    )
    with pytest.raises(ValueError, match=r"last row must be \[0, 0, 1\].*tilted\.png"):
        builder.batch([good, tilted], [img, img], [None, None])
    with pytest.raises(ValueError, match="as many images and generators as records"):
        builder.batch([good], [img, img], [None])


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_normalisation_equals_the_plain_formula_bit_for_bit(dtype) -> None:
    """``normalize_images`` (channel planes first, constants per plane) equals ``(x / 255 - mean) / std`` written
    per pixel in the image's own layout, then made channels-first: the same float32 values, for a batch and alone."""
    gen = np.random.default_rng(3)
    batch = gen.integers(0, 256, size=(5, 24, 40, 3), dtype=np.uint8)
    if dtype == np.float32:
        batch = (batch / 255.0).astype(np.float32) * np.float32(1.01)  # a colour-augmented crop: float, any value
    mean, std = np.asarray(IMAGENET_MEAN, np.float32), np.asarray(IMAGENET_STD, np.float32)
    x = batch.astype(np.float32) / 255.0 if dtype == np.uint8 else batch.astype(np.float32)
    want = ((x - mean) / std).transpose(0, 3, 1, 2)
    got = normalize_images(batch)
    assert got.dtype == torch.float32 and got.shape == (5, 3, 24, 40) and got.is_contiguous()
    np.testing.assert_array_equal(got.numpy(), want)
    np.testing.assert_array_equal(normalize_image(batch[2]).numpy(), want[2])


def test_normalisation_round_trip_and_warp_matches_cv2() -> None:
    img = np.random.default_rng(0).integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    np.testing.assert_array_equal(denormalize_image(normalize_image(img)), img)
    rec = make_record(K_SQUARE, is_left=True, seed=2)
    s = SampleBuilder(image_size=96)(rec, img)
    assert s["image"].shape == (3, 96, 96) and s["image"].dtype == torch.float32
    # Recompute the crop with cv2 from the returned M: the image content agrees with the geometry it reports.
    expected = cv2.warpAffine(img, s["M"].double().numpy(), (96, 96), flags=cv2.INTER_LINEAR)
    diff = np.abs(denormalize_image(s["image"]).astype(int) - expected.astype(int))
    assert diff.max() <= 2 and diff.mean() < 0.2


def test_grey_and_rgba_images_match_rgb() -> None:
    rec = make_record(seed=4)
    grey = np.random.default_rng(0).integers(0, 256, size=(H, W), dtype=np.uint8)
    rgb = np.repeat(grey[..., None], 3, axis=2)
    rgba = np.concatenate([rgb, np.full((H, W, 1), 7, np.uint8)], axis=2)
    builder = SampleBuilder(image_size=48)
    ref = builder(rec, rgb)["image"]
    for img in (grey, grey[..., None], rgba):
        assert torch.equal(builder(rec, img)["image"], ref)
    with pytest.raises(ValueError, match="uint8"):
        builder(rec, rgb.astype(np.float32))


def test_joints_leaving_the_crop_stay_valid() -> None:
    rec = make_record(seed=6)
    s = SampleBuilder(image_size=64, scale_factor=0.6)(rec, np.zeros((H, W, 3), np.uint8))
    j2 = s["joints2d"].numpy()
    expected_inside = np.all((j2 >= -0.5) & (j2 < 63.5), axis=1)
    assert s["valid2d"].all() and s["valid3d"].all()
    assert not expected_inside.all() and expected_inside.any()
    np.testing.assert_array_equal(s["inside2d"].numpy(), expected_inside)


def test_two_d_only_record() -> None:
    rec = make_record(seed=8, with3d=False, is_left=True)
    s = SampleBuilder(image_size=64, augment=STRONG)(rec, np.zeros((H, W, 3), np.uint8), np.random.default_rng(0))
    assert s["has3d"] is False and s["has_K"] is False
    assert not s["valid3d"].any() and not s["K_crop"].any() and not s["joints3d"].any()
    np.testing.assert_allclose(to_original_image(s["joints2d"], s["M_inv"]).numpy(), rec.joints2d, atol=1e-3)
    # The rotation's linear part in the crop is scale · R_z(θ)[:2, :2] composed with the mirror.
    lin = s["M"][:, :2].double().numpy() @ np.diag([-1.0, 1.0])
    rz = s["rotation"][:2, :2].double().numpy()
    np.testing.assert_allclose(lin / np.sqrt(abs(np.linalg.det(lin))), rz, atol=1e-5)
    batch = default_collate([s, s])
    assert batch["joints2d"].shape == (2, 21, 2) and batch["has3d"].tolist() == [False, False]


@pytest.mark.parametrize("is_left", [False, True], ids=["right", "left"])
def test_crop_points_place_the_crop_instead_of_the_joints(is_left: bool) -> None:
    """``HandRecord.crop2d`` places the crop: its box is centred with its longer side S / 2.2, the labels follow."""
    rec = make_record(K_SQUARE, is_left=is_left, seed=12)
    lo, hi = rec.joints2d.min(axis=0), rec.joints2d.max(axis=0)
    wide = np.array([lo - 10.0, hi + [30.0, 5.0]], dtype=np.float32)  # a box wider than the joints', off-centre
    own = dataclasses.replace(rec, crop2d=wide)
    img = np.random.default_rng(0).integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    builder = SampleBuilder(image_size=128, scale_factor=2.2, augment=AugmentConfig(enabled=False))
    s = builder(own, img)
    corners = apply_affine(s["M"].double().numpy(), wide.astype(np.float64))  # M maps original-image pixels
    box_lo, box_hi = corners.min(axis=0), corners.max(axis=0)
    np.testing.assert_allclose(0.5 * (box_lo + box_hi), [63.5, 63.5], atol=1e-3)
    assert (box_hi - box_lo).max() == pytest.approx(128 / 2.2, abs=1e-3)
    # The labels are mapped by the same M as always; 3D is untouched by where the crop lies.
    np.testing.assert_allclose(to_original_image(s["joints2d"], s["M_inv"]).numpy(), rec.joints2d, atol=1e-3)
    assert torch.equal(s["joints3d"], builder(rec, img)["joints3d"])
    # crop2d equal to the joints gives the sample without crop2d, bit for bit; augmentation draws are unchanged.
    same = dataclasses.replace(rec, crop2d=rec.joints2d.copy())
    for augment in (AugmentConfig(enabled=False), STRONG):
        b = SampleBuilder(image_size=64, augment=augment)
        assert_same_samples([b(same, img, np.random.default_rng(3))], [b(rec, img, np.random.default_rng(3))])
    # Mirroring twice returns the crop points.
    np.testing.assert_allclose(mirror_record(mirror_record(own, W), W).crop2d, wide, atol=1e-4)
    with pytest.raises(ValueError, match=r"crop2d: expected shape \(N, 2\)"):
        dataclasses.replace(rec, crop2d=np.zeros((1, 2)))


def test_too_few_valid_joints_and_mismatched_image_raise() -> None:
    rec = make_record(seed=9)
    rec.valid2d[:] = False
    rec.valid2d[3] = True
    with pytest.raises(ValueError, match=r"synthetic/009\.png.*at least 2 valid 2D joints"):
        SampleBuilder()(rec, np.zeros((H, W, 3), np.uint8))
    far = make_record(seed=9)
    far.joints2d += 5000.0
    with pytest.raises(ValueError, match=r"synthetic/009\.png.*outside the 320x240 image"):
        SampleBuilder()(far, np.zeros((H, W, 3), np.uint8))
