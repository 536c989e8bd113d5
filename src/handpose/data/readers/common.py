"""Helpers shared by the dataset readers: split checks, root checks, image presence, projection, text parsing.

Every failure here is a :class:`~handpose.data.record.DatasetError` whose message names the dataset, the file and
what was expected, so a user with a half-extracted archive knows what to fix without reading a traceback.
"""

from __future__ import annotations

import logging
import os
import zlib
from collections.abc import Callable, Sequence

import numpy as np

from handpose.data.record import DatasetError

#: Image suffixes counted when a reader has to list a folder of frames.
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


#: The config keys that pick the split a data module reads for each stage (``null`` disables that loader).
SPLIT_KEYS = "data.train_split / data.val_split / data.test_split"


def option_key(option: str, value: object | None = None) -> str:
    """How a user sets reader option ``option``: its config key and, with ``value``, the command-line override.

    ``++`` adds the key when the data config does not list it and overrides it when it does (plain ``key=value``
    fails for a key the config lacks, e.g. ``skip_missing_images``).
    """
    key = f"data.reader_options.{option}"
    if value is None:
        return key
    return f"{key}={value} (on the command line: ++{key}={value})"


def check_split(dataset: str, split: str, splits: Sequence[str]) -> None:
    """Raise ``DatasetError`` unless ``split`` is one of ``splits``."""
    if split not in splits:
        raise DatasetError(
            f"{dataset}: split {split!r} does not exist; this dataset has the splits {tuple(splits)}. "
            f"Set the config key that asked for {split!r} ({SPLIT_KEYS}) to one of those, or to null to disable "
            "that loader (D+O and EgoDexter are test sets only: their data configs set train_split and val_split "
            "to null)."
        )


def corrupt_file(dataset: str, path: str, error: BaseException, expected: str, url: str) -> DatasetError:
    """The error for an annotation file that exists but cannot be parsed: truncated (an interrupted download or
    extraction) or damaged. Names the file, the low-level error, what was expected and how to get it again."""
    return DatasetError(
        f"{dataset}: annotation file {path!r} looks truncated or corrupt ({type(error).__name__}: {error}); "
        f"expected {expected}. An interrupted download or extraction leaves such a file: re-download the dataset "
        f"from {url} and extract it again (or restore this one file)."
    )


def resolve_root(
    dataset: str,
    root: str,
    required: Sequence[str],
    layout: str,
    url: str,
    nested: Sequence[str] = (),
) -> str:
    """Return the dataset root that holds every path in ``required``.

    ``nested`` lists sub-folder names tried under ``root`` too (e.g. the archive's top folder
    ``RHD_published_v2``), so both the folder itself and its parent are accepted.

    Raises:
        DatasetError: naming the dataset, the expected layout (a small tree) and the official download page.
    """
    root = os.path.expanduser(str(root))
    for candidate in (root, *(os.path.join(root, n) for n in nested)):
        if all(os.path.exists(os.path.join(candidate, r)) for r in required):
            return candidate
    missing = [r for r in required if not os.path.exists(os.path.join(root, r))]
    what = "does not exist" if not os.path.isdir(root) else f"lacks {', '.join(missing)}"
    raise DatasetError(
        f"{dataset}: dataset root data.root={root!r} {what}. The folder should hold this layout (the archive's top "
        f"folder or its parent):\n{layout.rstrip()}\n"
        f"Download the dataset from its official page {url}, extract it and set data.root to the extracted folder "
        f"(command line: data.root=/path/to/it; the default is under paths.data_dir)."
    )


def list_names(folder: str) -> set[str]:
    """File names in ``folder`` (empty if the folder does not exist); one ``listdir`` instead of N ``exists``."""
    try:
        return set(os.listdir(folder))
    except FileNotFoundError:
        return set()


def count_images(folder: str, prefix: str = "", suffixes: Sequence[str] = IMAGE_SUFFIXES) -> int:
    """Number of files in ``folder`` whose name starts with ``prefix`` and ends with one of ``suffixes``."""
    return sum(1 for n in list_names(folder) if n.startswith(prefix) and n.lower().endswith(tuple(suffixes)))


def check_no_extra_images(
    dataset: str, annotation_file: str, n_annotations: int, image_dir: str, n_images: int, what: str = "images"
) -> None:
    """Raise when a folder holds more frames than the annotation file describes.

    More images than labels means the annotation file is truncated or belongs to another version of the dataset;
    fewer images is the "missing image" case that :class:`ImageCheck` reports (or skips) file by file.
    """
    if n_images > n_annotations:
        raise DatasetError(
            f"{dataset}: annotation count and image count differ: {annotation_file!r} has {n_annotations} "
            f"annotations but {image_dir!r} holds {n_images} {what}. The annotation file may be truncated (an "
            "interrupted download or extraction) or belong to another version: re-extract the annotations and "
            "images of the same dataset version."
        )


class ImageCheck:
    """Checks that image files exist (one ``listdir`` per folder) and either raises or skips, then reports once.

    Args:
        dataset: dataset name for messages.
        skip_missing: ``False``: the first missing image raises ``DatasetError`` naming it; ``True``: samples
            whose image is missing are dropped and :meth:`report` logs how many.
        logger: the reader module's logger (so the warning carries the reader's name).
    """

    def __init__(self, dataset: str, skip_missing: bool, logger: logging.Logger) -> None:
        self.dataset = dataset
        self.skip_missing = bool(skip_missing)
        self.logger = logger
        self.n_checked = 0
        self.n_skipped = 0
        self.first_missing: str | None = None
        self._listings: dict[str, set[str]] = {}

    def present(self, paths: Sequence[str], context: str = "", extra: Sequence[Sequence[str]] = ()) -> np.ndarray:
        """``(N,)`` bool: which samples have ``paths[i]`` (and every ``extra[j][i]``) on disk.

        Raises on the first missing file unless skipping; ``context`` is appended to the error (e.g. the annotation
        file and both counts).
        """
        ok = np.ones(len(paths), dtype=bool)
        first: str | None = None
        for plist in (paths, *extra):
            have = np.array([self._exists(p) for p in plist], dtype=bool)
            if first is None and not have.all():
                first = plist[int(np.flatnonzero(~have)[0])]
            ok &= have
        self.n_checked += len(paths)
        n_missing = int((~ok).sum())
        if n_missing:
            if not self.skip_missing:
                raise DatasetError(
                    f"{self.dataset}: image file {first!r} not found ({n_missing} of {len(paths)} annotated "
                    f"samples here lack a file{'; ' + context if context else ''}). Restore the missing files "
                    f"or skip those samples with {option_key('skip_missing_images', 'true')}."
                )
            self.n_skipped += n_missing
            self.first_missing = self.first_missing or first
        return ok

    def _exists(self, path: str) -> bool:
        folder, name = os.path.split(path)
        if folder not in self._listings:
            self._listings[folder] = list_names(folder)
        return name in self._listings[folder]

    def report(self, split: str) -> None:
        """Log (warning) how many samples were skipped for missing images, if any."""
        if self.n_skipped:
            self.logger.warning(
                "%s/%s: skipped %d of %d annotated samples whose image is missing (first: %s)",
                self.dataset,
                split,
                self.n_skipped,
                self.n_checked,
                self.first_missing,
            )


def project(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection ``uv = (K X)[:2] / (K X)[2]``.

    Args:
        points: ``(..., 3)`` camera-frame points (any unit; z must be non-zero where the result is used).
        K: ``(3, 3)`` intrinsics.

    Returns:
        ``(..., 2)`` pixels (float64). Points with z == 0 give 0 instead of inf so invalid placeholders stay finite.
    """
    p = np.asarray(points, dtype=np.float64) @ np.asarray(K, dtype=np.float64).T
    z = p[..., 2:3]
    safe = np.where(np.abs(z) > 1e-9, z, 1.0)
    return np.where(np.abs(z) > 1e-9, p[..., :2] / safe, 0.0)


def hash_fraction(key: str) -> float:
    """A stable number in [0, 1) from a string (CRC32), for deterministic splits that survive re-listing."""
    return zlib.crc32(key.encode("utf-8")) / 2**32


def check_fraction(dataset: str, name: str, value: float) -> float:
    """Validate a split fraction argument in [0, 1)."""
    try:
        value = float(value)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{dataset}: {option_key(name)} must be a number in [0, 1), got {value!r}") from e
    if not 0.0 <= value < 1.0:
        raise DatasetError(f"{dataset}: {option_key(name)} must be in [0, 1), got {value}")
    return value


def parse_point_lines(path: str, dims: int, n_fields: int = 5, dataset: str = "", url: str = "") -> np.ndarray:
    """Parse a ``;``-separated text file of points, one line per frame (D+O and EgoDexter annotations).

    Each line holds at least ``n_fields`` fields ``"a, b[, c]"`` separated by ``;`` (a trailing ``;`` is allowed,
    further fields are ignored). An empty field is a missing point. Blank lines are skipped, as the public
    loaders' ``pandas.read_table`` does.

    Returns:
        ``(N, n_fields, dims)`` float64 with NaN for empty fields (raw values; the caller applies the dataset's
        own missing-value markers).

    Raises:
        DatasetError: the file is missing or a line does not have the expected fields/numbers (a short last line
            is reported as a truncated file; ``url`` is where to download the dataset again).
    """
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            lines = f.read().splitlines()
    except OSError as e:
        raise DatasetError(f"{dataset}: cannot read annotation file {path!r}: {e}") from e
    expected = "; ".join(", ".join("xyz"[:dims] if dims == 3 else "uv") for _ in range(n_fields)) + ";"
    last = max((i for i, line in enumerate(lines, start=1) if line.strip()), default=0)
    where = f"from {url} " if url else ""

    def bad(lineno: int, problem: str) -> DatasetError:
        state = ("it is the file's last line, so the file looks truncated" if lineno == last
                 else "the file looks corrupt")  # fmt: skip
        return DatasetError(
            f"{dataset}: annotation file {path!r} line {lineno} of {last}: {problem}; {state} (an interrupted "
            f"download or extraction). Re-download the dataset {where}and extract it again."
        )

    rows = []
    for lineno, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        fields = line.split(";")
        if len(fields) < n_fields:
            raise bad(lineno, f"expected at least {n_fields} ';'-separated fields like {expected!r}, got "
                              f"{len(fields)} in {line[:80]!r}")  # fmt: skip
        row = np.full((n_fields, dims), np.nan)
        for k, field in enumerate(fields[:n_fields]):
            field = field.strip()
            if not field:
                continue
            parts = [p.strip() for p in field.split(",")]
            try:
                values = [float(p) for p in parts]
            except ValueError:
                values = []
            if len(values) != dims:
                raise bad(lineno, f"field {k + 1}: expected {dims} comma-separated numbers (format {expected!r}), "
                                  f"got {field[:40]!r}")  # fmt: skip
            row[k] = values
        rows.append(row)
    if not rows:
        raise DatasetError(
            f"{dataset}: annotation file {path!r} is empty; expected one line per frame like {expected!r}. "
            f"Re-download the dataset {where}and extract it again."
        )
    return np.stack(rows)


def tips_to_joints(
    tips_mm: np.ndarray, tips_valid: np.ndarray, K: np.ndarray, tip_joints: Sequence[int] = (4, 8, 12, 16, 20)
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Place fingertip-only labels (D+O, EgoDexter) into 21-joint canonical arrays.

    Args:
        tips_mm: ``(N, 5, 3)`` colour-camera fingertips (thumb, index, middle, ring, little), mm; invalid rows ignored.
        tips_valid: ``(N, 5)`` bool.
        K: ``(3, 3)`` colour intrinsics.
        tip_joints: canonical indices of the five tips.

    Returns:
        ``joints3d`` ``(N, 21, 3)`` mm, ``joints2d`` ``(N, 21, 2)`` px = projection of the tips, ``valid`` ``(N, 21)``
        bool; non-tip and invalid entries are 0 / False.
    """
    n = tips_mm.shape[0]
    idx = list(tip_joints)
    joints3d = np.zeros((n, 21, 3))
    valid = np.zeros((n, 21), dtype=bool)
    joints3d[:, idx] = np.where(tips_valid[..., None], tips_mm, 0.0)
    valid[:, idx] = tips_valid
    joints2d = np.where(valid[..., None], project(joints3d, K), 0.0)
    return joints3d, joints2d, valid


def read_tip_uv(
    uv_file: str, n: int, label_file: str, dataset: str, missing: Callable[[np.ndarray], np.ndarray], url: str = ""
) -> tuple[np.ndarray, np.ndarray]:
    """Optional 2D fingertip labels ``(n, 5, 2)`` and their validity ``(n, 5)`` (zeros/False when the file is absent).

    ``missing`` maps the raw ``(n, 5, 2)`` values to a mask of missing markers (the datasets use different ones).
    """
    if not os.path.isfile(uv_file):
        return np.zeros((n, 5, 2)), np.zeros((n, 5), dtype=bool)
    uv_raw = parse_point_lines(uv_file, dims=2, dataset=dataset, url=url)
    if uv_raw.shape[0] != n:
        raise DatasetError(f"{dataset}: {uv_file!r} has {uv_raw.shape[0]} lines but {label_file!r} has {n}; "
                           "the 2D and 3D label files must describe the same frames (one of them may be truncated: "
                           f"re-download the dataset{' from ' + url if url else ''} and extract it again)")  # fmt: skip
    valid = np.isfinite(uv_raw).all(-1) & ~missing(uv_raw)
    return np.where(valid[..., None], uv_raw, 0.0), valid
