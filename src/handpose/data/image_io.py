"""Decoding images with a clear error when a file is missing or unreadable.

:func:`load_image` is what every reader's samples go through: a missing or undecodable file raises
:class:`~handpose.data.record.DatasetError` naming it, so training stops on a broken dataset. :func:`image_problem`
is the stricter check ``predict`` uses to skip pictures instead: it also finds *truncated* files, which OpenCV
decodes with only a warning (the missing rows come out grey).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from handpose.data.record import DatasetError


def load_image(path: str) -> np.ndarray:
    """Read ``path`` as RGB uint8 ``(H, W, 3)``; grey and RGBA images are converted. Raises :class:`DatasetError`."""
    if not os.path.isfile(path):
        raise DatasetError(f"image file {path!r} does not exist (restore the file, or skip such samples with ++data.reader_options.skip_missing_images=true)")
    image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if image is None or image.size == 0:
        raise DatasetError(f"image file {path!r} could not be decoded (corrupt or not an image); re-download it")
    if image.dtype != np.uint8:
        image = cv2.convertScaleAbs(image, alpha=255.0 / max(float(image.max()), 1.0))
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def image_problem(path: str) -> str | None:
    """Why ``path`` cannot be used as a picture, or None when it decodes completely.

    The file is decoded in full with Pillow, which raises on a truncated JPEG or PNG (a JPEG cut anywhere, even
    just its end-of-image marker FF D9, leaves the decoder short of data), with truncated images *not* tolerated
    whatever ``PIL.ImageFile.LOAD_TRUNCATED_IMAGES`` says elsewhere; then OpenCV, which reads the pixels later,
    must decode it too. Returns a short reason: ``"missing"``, ``"empty file"``, ``"truncated (...)"``,
    ``"not an image (...)"`` or ``"OpenCV cannot decode it"``.
    """
    from PIL import Image, ImageFile, UnidentifiedImageError

    if not os.path.isfile(path):
        return "missing"
    if os.path.getsize(path) == 0:
        return "empty file"
    tolerant = ImageFile.LOAD_TRUNCATED_IMAGES
    ImageFile.LOAD_TRUNCATED_IMAGES = False
    try:
        with Image.open(path) as im:
            im.load()
    except UnidentifiedImageError:
        return "not an image (unknown format or corrupt header)"
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        text = str(exc).strip() or type(exc).__name__
        if "truncated" in text.lower() or isinstance(exc, EOFError):
            detail = text.replace("image file is truncated", "").strip(" ()")
            return f"truncated ({detail})" if detail else "truncated"
        return f"not an image ({text})"
    finally:
        ImageFile.LOAD_TRUNCATED_IMAGES = tolerant
    image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if image is None or image.size == 0:
        return "OpenCV cannot decode it"
    return None


class DecodedImages:
    """Decoded images of one dataset split kept in memory, when the whole split fits in ``budget_bytes``.

    With ``num_workers=0`` decoding runs inside the training step; for the synthetic default's 128 px PNGs it is a
    small part of a sample (the cache took 1–5 ms off the 32–43 ms a 32-sample step waited for data on a 2-core
    CPU), more for large images. All or nothing: the first image decoded sets the estimate (its size × the number
    of distinct paths); a split whose estimate exceeds the budget is read from disk every time, as without a cache
    (a partial cache on randomly ordered reads would hold memory for few hits). Kept images are read-only: a
    pipeline that wrote into its input would raise instead of changing later epochs. The budget is per process: each
    data-loader worker fills its own copy, except that workers forked after :meth:`preload` share the parent's.

    :meth:`preload` decodes the whole split at once, in threads (OpenCV releases the GIL while it decodes), before
    training starts (:class:`~handpose.data.datamodule.HandDataModule` calls it in ``setup``): every training step
    then finds its images decoded, the first epoch's included, and a missing or corrupt file stops the run before
    its first step instead of part-way through an epoch.
    """

    def __init__(self, paths: list[str], budget_bytes: int) -> None:
        self.paths = list(dict.fromkeys(paths))  # distinct, in order
        self.budget = int(budget_bytes)
        self.enabled: bool | None = None if self.budget > 0 else False  # None: decided at the first read
        self.images: dict[str, np.ndarray] = {}
        self.nbytes = 0

    def __call__(self, path: str) -> np.ndarray:
        image = self.images.get(path)
        if image is not None:
            return image
        return self._keep(path, load_image(path))

    def _keep(self, path: str, image: np.ndarray) -> np.ndarray:
        """``image`` (decoded from ``path``), kept read-only in the cache when it is on and there is room."""
        if self.enabled is None:
            self.enabled = image.nbytes * len(self.paths) <= self.budget
        if self.enabled and self.nbytes + image.nbytes <= self.budget:
            image.flags.writeable = False
            self.images[path] = image
            self.nbytes += image.nbytes
        return image

    def preload(self, threads: int = 1) -> bool:
        """Decode every image of the split into the cache now, ``threads`` at a time, when the split fits the budget
        (the same estimate as a first read); returns whether the cache now holds them all. A file that cannot be
        read raises :class:`~handpose.data.record.DatasetError` naming it, as a read in a training step would."""
        todo = [p for p in self.paths if p not in self.images]
        if todo and self.enabled is not False:
            self(todo[0])  # decides ``enabled`` from the first image's size
        if todo and self.enabled:
            with ThreadPoolExecutor(max_workers=max(1, int(threads))) as pool:  # threads decode, this one keeps
                for path, image in zip(todo[1:], pool.map(load_image, todo[1:])):
                    self._keep(path, image)
        return bool(self.enabled) and all(p in self.images for p in self.paths)

    def __getstate__(self) -> dict:
        # A copy sent to a spawned worker (or pickled with the dataset) starts empty; fork shares the parent's.
        return {**self.__dict__, "images": {}, "nbytes": 0}
