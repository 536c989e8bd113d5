"""Real-format fixtures through the whole pipeline: training smoke runs on the training sets, evaluation on the
test-only sets, the inspect command, and bad input at the DataModule level."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.helpers import assert_same_samples, compose_train

def _smoke(name: str, root: str, out: Path, extra: list[str] = ()) -> dict:
    from handpose.train import run

    cfg = compose_train([f"data={name}", f"data.root={root}", "+experiment=smoke", "stages=[prior]", "data.num_workers=0", *extra],
                        output_dir=str(out))  # fmt: skip
    return run(cfg)


@pytest.mark.parametrize("name,headline", [("stb", "root_scale"), ("rhd", "root_scale"), ("mpii_nzsl", "pixel2d")])
def test_train_smoke_on_real_format_fixture(name, headline, fixture_roots, tmp_path):
    extra = ["data.reader_options.val_fraction=0.4"] if name in ("rhd", "mpii_nzsl") else []  # the fixtures are tiny
    summary = _smoke(name, fixture_roots[name], tmp_path, extra)
    (row,) = summary["stages"]
    results = json.loads((tmp_path / "prior" / "test_results.json").read_text())
    assert headline in results and row["test_epe"] == pytest.approx(results[headline]["epe_mean"])
    if name == "mpii_nzsl":
        assert set(results) == {"pixel2d"}  # 2D-only data: no 3D protocol is reported
        assert summary["mean_pose_baseline_test_epe"] is None


@pytest.mark.parametrize("name", ["dexter_object", "egodexter"])
def test_evaluation_on_test_only_fixture(name, fixture_roots, tmp_path, cache_dir):
    from handpose.evaluate import main as evaluate

    trained = tmp_path / "train"
    run = _smoke("synthetic", f"{cache_dir}/synthetic", trained)
    ckpt = run["stages"][0]["checkpoint"]
    out = tmp_path / "eval"
    evaluate(["test", "--config", str(trained / "prior" / "eval.yaml"), "--ckpt_path", ckpt, "--dataset", name,
              "--data.root", fixture_roots[name], "--data.num_workers", "0", "--out_dir", str(out)])  # fmt: skip
    results = json.loads((out / "results.json").read_text())
    assert results["dataset"] == name and results["headline_protocol"] == "tips"
    assert set(results["protocols"]) == {"tips", "pixel2d"}
    # every record is evaluated once; frames with < 2 valid tips are counted as skipped
    from handpose.data import read_records

    records = read_records(name, fixture_roots[name], "test")
    tips = results["protocols"]["tips"]
    assert tips["num_samples"] == len(records)
    assert tips["num_skipped"] == sum(int(r.valid3d[[4, 8, 12, 16, 20]].sum() < 2) for r in records)
    assert (out / "samples.png").is_file() and (out / "pck_mm.png").is_file()


def test_inspect_writes_counts_and_grid(fixture_roots, tmp_path):
    from handpose.data.inspect import inspect_dataset

    cfg = compose_train(["data=stb", f"data.root={fixture_roots['stb']}"], output_dir=str(tmp_path))
    counts = inspect_dataset(cfg.data, str(tmp_path / "grid.png"), per_split=2)
    assert counts["test"]["hands"] == 4 and counts["test"]["left"] == 4 and counts["test"]["with_3d"] == 4
    # standard split: val is the last block (ceil(0.1 · 2) = 1 frame) of each of the 10 B2-B6 sequences
    assert counts["val"]["hands"] == 10 and counts["train"]["hands"] == 10
    assert (tmp_path / "grid.png").stat().st_size > 1000


def test_missing_root_fails_before_training_with_the_download_page(tmp_path):
    from handpose.data.record import DatasetError

    with pytest.raises(DatasetError, match="stb"):
        _smoke("stb", str(tmp_path / "no_such_folder"), tmp_path / "out")


def test_unreadable_image_is_named_when_loaded(fixture_roots, tmp_path):
    import shutil

    from handpose.data.datamodule import HandDataModule
    from handpose.data.record import DatasetError

    root = tmp_path / "stb"
    shutil.copytree(fixture_roots["stb"], root)
    broken = root / "images" / "B1Counting" / "SK_color_0.png"
    broken.write_bytes(b"\x89PNG but truncated")
    dm = HandDataModule(name="stb", root=str(root), train_split=None, val_split=None, num_workers=0)
    dm.setup("test")
    with pytest.raises(DatasetError, match="SK_color_0.png.*could not be decoded"):
        dm.datasets["test"][0]


def test_training_on_a_mix_of_datasets(fixture_roots):
    from handpose.data import read_records
    from handpose.data.datamodule import HandDataModule

    dm = HandDataModule(name="stb", root=fixture_roots["stb"], num_workers=0,
                        mix=[{"name": "rhd", "root": fixture_roots["rhd"], "reader_options": {"hands": "both", "val_fraction": 0.4}}])  # fmt: skip
    dm.setup("fit")
    n_stb = len(read_records("stb", fixture_roots["stb"], "train"))
    n_rhd = len(read_records("rhd", fixture_roots["rhd"], "train", hands="both", val_fraction=0.4))
    assert len(dm.datasets["train"]) == n_stb + n_rhd
    assert len(dm.datasets["val"]) == len(read_records("stb", fixture_roots["stb"], "val"))  # validation stays on STB
    sample = dm.datasets["train"][n_stb]  # an RHD sample through the same builder
    assert sample["image"].shape == (3, 128, 128) and bool(sample["has3d"])


def test_batched_fetch_equals_one_sample_at_a_time_across_a_mix(fixture_roots):
    """The DataLoader fetches a batch with ``__getitems__`` (pixels finished at once); its samples equal those of
    one key at a time, for a training mix whose batch spans both datasets and for an evaluation split."""
    from torch.utils.data import default_collate

    from handpose.data.datamodule import HandDataModule
    from handpose.data.sampler import SeededSamples, sample_rng

    dm = HandDataModule(name="stb", root=fixture_roots["stb"], num_workers=0, batch_size=6,
                        mix=[{"name": "rhd", "root": fixture_roots["rhd"], "reader_options": {"hands": "both"}}])  # fmt: skip
    dm.setup("fit")
    train = SeededSamples(dm.datasets["train"], seed=7)
    n, n_stb = len(train), len(dm.datasets["train"].datasets[0])
    assert n > n_stb + 1
    keys = [(n - 1, 0), (0, 3), (n_stb, 1), (1, 0), (n_stb, 1)]  # RHD, STB, RHD, STB, a key twice
    got = train.__getitems__(keys)

    def alone(part, local, rng, index):  # SampleBuilder.__call__ on the record, as written in its documentation
        record = part.records[local]
        return {**part.builder(record, part.load_image(record.image_path), rng), "index": index}

    parts = dm.datasets["train"].datasets
    want = [alone(parts[int(i >= n_stb)], i - n_stb * (i >= n_stb), sample_rng(7, e, i), i) for i, e in keys]
    val = dm.datasets["val"]
    got_val, want_val = val.__getitems__([1, 0]), [alone(val, 1, None, 1), alone(val, 0, None, 0)]
    assert_same_samples(list(got) + list(got_val), want + want_val)
    assert got[1]["index"] == 0 and got[0]["index"] == n - 1
    # the loader itself goes through __getitems__ and gives the collated per-key samples
    loader = dm.train_dataloader()
    loader.sampler.set_epoch(2)
    first_keys = list(iter(loader.sampler))[: loader.batch_size]
    loader.sampler.set_epoch(2)
    batch = next(iter(loader))
    assert_same_samples([batch], [default_collate([loader.dataset[k] for k in first_keys])])


def _training_samples(dm, epochs=2):
    """Every training sample of ``epochs`` epochs, each with its own seeded augmentation (the training loader's)."""
    from handpose.data.sampler import sample_rng

    ds = dm.datasets["train"]
    return [ds.sample(i, sample_rng(7, e, i)) for e in range(epochs) for i in range(len(ds))]


def test_decoded_image_cache_is_filled_at_setup_and_gives_the_same_samples(fixture_roots, tmp_path):
    import shutil

    from handpose.data.datamodule import HandDataModule

    root = tmp_path / "stb"
    shutil.copytree(fixture_roots["stb"], root)
    kw = dict(name="stb", root=str(root), val_split=None, test_split=None, num_workers=0)
    plain = HandDataModule(**kw, image_cache_mb=0)
    cached = HandDataModule(**kw, image_cache_mb=64)
    plain.setup("fit"), cached.setup("fit")
    # setup decoded the whole split (in threads) before any sample was asked for
    cache = cached.datasets["train"].load_image
    paths = {r.image_path for r in cached.datasets["train"].records}
    assert len(paths) > 1 and cache.enabled and set(cache.images) == paths
    assert cache.nbytes == sum(image.nbytes for image in cache.images.values())
    assert all(not image.flags.writeable for image in cache.images.values())
    assert plain.datasets["train"].load_image.images == {}
    reference = _training_samples(plain)
    # With the images gone from disk the cached split still gives every sample, the same bit for bit; the
    # uncached one fails.
    from handpose.data.record import DatasetError

    shutil.rmtree(root / "images")
    got = _training_samples(cached)
    assert len(reference) > 0
    assert_same_samples(got, reference)
    with pytest.raises(DatasetError, match="does not exist"):
        plain.datasets["train"][0]


def test_decoded_image_cache_preload_names_a_corrupt_file_at_setup(fixture_roots, tmp_path):
    import shutil

    from handpose.data.datamodule import HandDataModule
    from handpose.data.record import DatasetError

    root = tmp_path / "stb"
    shutil.copytree(fixture_roots["stb"], root)
    dm = HandDataModule(name="stb", root=str(root), val_split=None, test_split=None, num_workers=0, image_cache_mb=64)
    records = dm._main_records("train")
    bad = records[len(records) // 2].image_path  # not the first image (which decides whether the split fits)
    assert bad != records[0].image_path
    Path(bad).write_bytes(b"not a png")
    # the reader finds the file; decoding it at setup, before any training step, names it
    with pytest.raises(DatasetError, match=re.escape(repr(bad)) + " could not be decoded"):
        dm.setup("fit")


def test_decoded_image_cache_stays_off_when_the_split_does_not_fit(fixture_roots, tmp_path):
    from handpose.data.datamodule import HandDataModule

    budget_mb = 1e-3  # far below one 640 x 480 image
    dm = HandDataModule(name="stb", root=fixture_roots["stb"], val_split=None, test_split=None, num_workers=0,
                        image_cache_mb=budget_mb)  # fmt: skip
    dm.setup("fit")
    dm.datasets["train"][0], dm.datasets["train"][1]
    cache = dm.datasets["train"].load_image
    assert cache.enabled is False and cache.images == {} and cache.nbytes == 0
    with pytest.raises(ValueError, match="data.image_cache_mb must be >= 0"):
        HandDataModule(name="stb", root=fixture_roots["stb"], image_cache_mb=-1)
