"""Check a dataset download: ``python -m handpose.data.inspect data=rhd data.root=/data/RHD_published_v2``.

Reads every split the data config enables (and the extra training sets of ``data.mix``), prints the record counts
(hands, left/right, annotated 2D/3D joints), and writes into its own folder, ``outputs/inspect/<dataset>/<time>/``
(``paths.log_dir``/inspect/...):

* ``inspect_<dataset>.png``: random samples per split with the ground-truth skeleton drawn over the original image
  and over the model's input crop, so a wrong joint order, side or camera shows up at a glance;
* ``counts.json``: the counts per split, the dataset, its root and the resolved data config.

Arguments are Hydra overrides of ``train.yaml`` (``data=NAME``, ``data.root=...``, ``data.reader_options.camera=...``).
``+out=PATH.png`` writes the PNG there and the counts next to it (``PATH.json``) instead of the run folder;
``+per_split=N`` sets the number of samples per split (default 6). Nothing is written when reading fails: a missing
root, a broken annotation file or an unknown option is reported as one ``error: ...`` line (exit status 2;
``HANDPOSE_VERBOSE=1`` shows the traceback).
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Mapping
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from handpose.data.image_io import load_image
from handpose.data.record import DatasetError
from handpose.data.registry import read_records
from handpose.data.sample import AugmentConfig, SampleBuilder, denormalize_image
from handpose.errors import ConfigError
from handpose.utils.config import register_resolvers

log = logging.getLogger("handpose.data.inspect")
register_resolvers()


def _plain(data_cfg: Any) -> dict[str, Any]:
    """A data config (DictConfig or mapping) as plain, resolved Python containers (json-serialisable options)."""
    from omegaconf import DictConfig, OmegaConf

    if isinstance(data_cfg, DictConfig):
        return OmegaConf.to_container(data_cfg, resolve=True)  # type: ignore[return-value]
    if isinstance(data_cfg, Mapping):
        return dict(data_cfg)
    raise TypeError(f"inspect_dataset: data_cfg must be a data config mapping, got {type(data_cfg).__name__}")


def _sources(data: dict[str, Any]) -> list[tuple[str, str, str, str, dict[str, Any]]]:
    """``(label, dataset, root, split, reader options)`` of every split to read: the data config's own splits, then
    each ``mix`` entry (labelled ``mix:<name>/<split>``)."""
    out = []
    for split in [s for s in (data.get("train_split"), data.get("val_split"), data.get("test_split")) if s]:
        options = dict(data.get("reader_options") or {})
        options.update((data.get("split_reader_options") or {}).get(split) or {})
        if data["name"] == "synthetic" and (data.get("num_samples") or {}).get(split):
            options.setdefault("num_samples", int(data["num_samples"][split]))
        out.append((split, data["name"], str(data["root"]), split, options))
    for extra in data.get("mix") or []:
        missing = [k for k in ("name", "root") if k not in extra]
        if missing:
            raise DatasetError(f"data.mix entry {extra} lacks {missing}; expected {{name: ..., root: ..., split: ...}}")
        split = extra.get("split", "train")
        options = dict(extra.get("reader_options") or {})
        out.append((f"mix:{extra['name']}/{split}", extra["name"], str(extra["root"]), split, options))
    return out


def inspect_dataset(data_cfg: Any, out: str | Path, per_split: int = 6, seed: int = 0) -> dict[str, dict[str, int]]:
    """Counts per split and a PNG grid of annotated samples written to ``out``; returns the counts.

    ``data_cfg`` is a data config (``cfg.data`` of ``train.yaml``, a DictConfig, or the same as a dict).
    """
    import cv2

    from handpose.utils.io import atomic_write_bytes
    from handpose.viz import draw_skeleton, sample_grid

    data = _plain(data_cfg)
    no_augment = AugmentConfig(enabled=False)
    builder = SampleBuilder(image_size=128, scale_factor=float(data["scale_factor"]), augment=no_augment)
    rng = np.random.default_rng(seed)
    counts: dict[str, dict[str, int]] = {}
    tiles, titles = [], []
    problems: list[str] = []
    for label, name, root, split, options in _sources(data):
        try:
            records = read_records(name, root, split, **options)
        except DatasetError as e:  # reported per split: one unusable split does not hide the others
            if not Path(root).exists():  # the whole dataset is missing: say so once
                raise
            counts[label] = {"hands": 0, "error": str(e)}
            problems.append(f"{label}: {e}")
            continue
        counts[label] = {
            "hands": len(records),
            "left": sum(bool(r.is_left) for r in records),
            "with_3d": sum(r.joints3d is not None and bool(r.valid3d.any()) for r in records),
            "mean_valid_2d_joints": int(round(float(np.mean([r.valid2d.sum() for r in records])))) if records else 0,
        }
        for i in rng.choice(len(records), size=min(per_split, len(records)), replace=False):
            record = records[int(i)]
            image = load_image(record.image_path)
            sample = builder(record, image)
            full = draw_skeleton(image, record.joints2d, record.valid2d)
            crop = denormalize_image(sample["image"])
            crop = draw_skeleton(crop, sample["joints2d"].numpy(), sample["valid2d"].numpy())
            h = crop.shape[0]
            full = cv2.resize(full, (max(1, int(round(full.shape[1] * h / full.shape[0]))), h))
            tiles.append(np.concatenate([full, crop], axis=1))
            titles.append(f"{label} {Path(record.image_path).name} {'L' if record.is_left else 'R'}")
    if not tiles:
        detail = "; ".join(problems) if problems else "all splits are empty"
        raise DatasetError(f"{data['name']} at {data['root']!r}: no samples to draw ({detail})")
    width = max(t.shape[1] for t in tiles)
    tiles = [np.pad(t, ((0, 0), (0, width - t.shape[1]), (0, 0))) for t in tiles]
    grid = sample_grid(tiles, titles, ncols=3)
    atomic_write_bytes(out, cv2.imencode(".png", cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))[1].tobytes())
    return counts


def compose_config(overrides: list[str]) -> Any:
    """``train.yaml`` composed with Hydra ``overrides`` (no Hydra run folder); a bad override: :class:`ConfigError`."""
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf import open_dict

    from handpose.utils.config import CONFIG_DIR

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        try:
            cfg = compose("train", overrides=overrides)
        except HydraException as exc:
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise ConfigError(f"inspect: cannot apply the overrides {overrides}: {first}") from exc
    with open_dict(cfg):
        cfg.paths.output_dir = "."  # no Hydra run: the inspect folder is chosen below
    return cfg


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Inspect the data config given by Hydra overrides ``argv`` (default ``sys.argv[1:]``); returns what
    ``counts.json`` holds (with the written files under ``png``, ``json``)."""
    from omegaconf import OmegaConf

    from handpose.utils.io import atomic_write_json

    args = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help") for a in args):
        print(__doc__)
        return {}
    cfg = compose_config(args)
    data = OmegaConf.to_container(cfg.data, resolve=True)
    data.pop("_target_", None)
    name = str(data["name"])
    if cfg.get("out"):
        png = Path(str(cfg.out)).expanduser()
        report = png.with_suffix(".json")
    else:
        folder = Path(str(cfg.paths.log_dir)) / "inspect" / name / datetime.now().strftime("%Y-%m-%d_%H-%M-%S_%f")
        png, report = folder / f"inspect_{name}.png", folder / "counts.json"
    counts = inspect_dataset(data, png, per_split=int(cfg.get("per_split") or 6), seed=int(cfg.seed))
    result = {"dataset": name, "root": str(data["root"]), "splits": counts, "png": str(png.resolve()),
              "json": str(report.resolve()), "data": data}  # fmt: skip
    atomic_write_json(report, result)
    print(f"{name} at {data['root']}")
    for split, c in counts.items():
        if "error" in c:
            print(f"  {split:5s}: problem: {c['error']}")
            continue
        print(f"  {split:5s}: {c['hands']:7d} hands ({c['left']} left), {c['with_3d']} with 3D, "
              f"{c['mean_valid_2d_joints']} valid 2D joints per hand on average")  # fmt: skip
    print(f"wrote {result['png']} and {result['json']}")
    return result


if __name__ == "__main__":
    from handpose.utils.cli import run_cli

    logging.basicConfig(level=logging.INFO, format="[%(name)s] %(message)s")
    run_cli(main)
