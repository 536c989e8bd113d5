"""``read_records(name, root, split)``: the one entry point from a dataset on disk to :class:`HandRecord`s."""

from __future__ import annotations

from typing import Any

from handpose.data.record import SPLITS, DatasetError, HandRecord

DATASETS = ("synthetic", "stb", "rhd", "mpii_nzsl", "dexter_object", "egodexter", "images")


def read_records(name: str, root: str, split: str, **options: Any) -> list[HandRecord]:
    """Read ``split`` of dataset ``name`` stored under ``root``.

    Args:
        name: one of :data:`DATASETS`.
        root: the dataset's folder as downloaded (for ``synthetic``: the render cache folder).
        split: ``train``, ``val`` or ``test`` (a dataset without that split raises :class:`DatasetError`).
        options: reader-specific options (see each reader's docstring), e.g. STB's ``camera``.
    """
    if split not in SPLITS:
        raise DatasetError(
            f"split must be one of {list(SPLITS)}, got {split!r}: set the config key that asked for it "
            "(data.train_split / data.val_split / data.test_split, or a data.mix entry's split) to one of those, "
            "or to null to disable that loader"
        )
    if name == "synthetic":
        from handpose.data import synthetic

        return synthetic.read(root, split, **options)
    if name == "images":  # unlabelled pictures for prediction
        from handpose.data import folder

        return folder.read(root, split, **options)
    if name not in DATASETS:
        raise DatasetError(f"unknown dataset data.name={name!r}; available: {list(DATASETS)} (pick one with "
                           "data=<name>, e.g. data=stb, or set data.name)")
    from handpose.data.readers import READERS

    reader = READERS[name]
    if split not in reader.SPLITS:
        raise DatasetError(
            f"dataset {name!r} has no {split!r} split; it has {list(reader.SPLITS)}. Set the config key that asked "
            f"for {split!r} (data.train_split / data.val_split / data.test_split) to one of those, or to null to "
            "disable that loader"
        )
    _check_options(name, reader.read, options)
    return reader.read(root, split, **options)


def _check_options(name: str, read: Any, options: dict[str, Any]) -> None:
    """Raise naming ``data.reader_options`` when an option is not a parameter of the reader (instead of a
    ``TypeError`` traceback from the call)."""
    import inspect

    params = inspect.signature(read).parameters
    if any(p.kind is p.VAR_KEYWORD for p in params.values()):
        return
    valid = [p for p in params if p not in ("root", "split")]
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise DatasetError(
            f"{name}: unknown reader option(s) {unknown} in data.reader_options (or data.split_reader_options); "
            f"the {name} reader takes {valid}. Remove or rename them (another dataset's options do not apply)."
        )
