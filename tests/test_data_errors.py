"""The data layer's failure modes: rendering from any caller, caches a killed run cut short, and user-facing errors.

Every error here is a :class:`~handpose.errors.HandposeError` whose message names the file or config key, what was
expected and what to do; the tests assert that content, and that no numpy / pickle / scipy exception escapes instead.
"""

from __future__ import annotations

import ast
import inspect
import logging
import os
import pickle
import re
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import numpy as np
import pytest

from handpose.data import DATASETS, read_records, synthetic
from handpose.data.datamodule import HandDataModule
from handpose.data.readers import READERS
from handpose.data.record import DatasetError
from handpose.errors import HandposeError
from handpose.hand.mano_io import REQUIRED_KEYS, HandModelFileError, load_mano_file
from tests.fixtures import real_formats
from tests.test_hand_model import fake_mano_arrays

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "src" / "handpose"
WRITERS = {
    "stb": real_formats.write_stb,
    "rhd": real_formats.write_rhd,
    "mpii_nzsl": real_formats.write_mpii_nzsl,
    "dexter_object": real_formats.write_dexter_object,
    "egodexter": real_formats.write_egodexter,
}
TINY = {"progress": False, "image_size": 32}  # fast synthetic renders


def _fixture(tmp_path: Path, name: str) -> Path:
    root = tmp_path / name
    WRITERS[name](root)
    return root


# ---------------------------------------------------------------------------------------------------------------
# 1. Parallel rendering from any caller
# ---------------------------------------------------------------------------------------------------------------

_SCRIPT = """\
import handpose.data.synthetic as synthetic
from handpose.data import read_records

synthetic._CHUNK = 2  # 6 samples in 3 tasks: enough to take the parallel path
records = read_records("synthetic", {root!r}, "test", num_samples=6, render_workers=2, progress=False, image_size=32)
print("records", len(records))
"""


def _guarded(source: str) -> str:
    head, _, body = source.partition("synthetic._CHUNK")
    return head + 'if __name__ == "__main__":\n' + textwrap.indent("synthetic._CHUNK" + body, "    ")


@pytest.mark.slow
@pytest.mark.parametrize("how", ["script_without_guard", "stdin", "guarded_script"])
def test_unguarded_callers_render_in_one_process_with_a_warning(tmp_path, how):
    source = _SCRIPT.format(root=str(tmp_path / "cache"))
    env = {**os.environ, "WANDB_MODE": "disabled"}
    if how == "stdin":
        cmd, stdin = [sys.executable, "-"], source
    else:
        script = tmp_path / "make_records.py"
        # the unguarded script has a guard, but the call is not under it (workers would still re-run the call)
        unguarded = source + 'if __name__ == "__main__":\n    print("done")\n'
        script.write_text(_guarded(source) if how == "guarded_script" else unguarded)
        cmd, stdin = [sys.executable, str(script)], None
    proc = subprocess.run(cmd, input=stdin, capture_output=True, text=True, timeout=120, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "records 6" in proc.stdout
    assert "BrokenProcessPool" not in proc.stderr and "Traceback" not in proc.stderr
    warnings = [line for line in proc.stderr.splitlines() if "in this one process" in line]
    if how == "guarded_script":  # the guard lets spawned workers render: no fallback
        assert not warnings, proc.stderr[-3000:]
        return
    assert len(warnings) == 1, proc.stderr[-3000:]
    assert ("guard" in warnings[0]) if how != "stdin" else ("<stdin>" in warnings[0])


def _fake_main(monkeypatch, **attrs) -> None:
    main = types.ModuleType("__main__")
    for k, v in attrs.items():
        setattr(main, k, v)
    monkeypatch.setitem(sys.modules, "__main__", main)


def test_spawn_blocker_reads_the_main_module(tmp_path, monkeypatch):
    unguarded = tmp_path / "unguarded.py"
    unguarded.write_text("from handpose.data import read_records\nread_records('synthetic', 'x', 'train')\n")
    guarded = tmp_path / "guarded.py"
    guarded.write_text("import handpose\nif __name__ == '__main__':\n    read_records('s', 'x', 't')\n")

    _fake_main(monkeypatch, __file__=str(unguarded), __spec__=None)
    reason = synthetic.spawn_blocker()
    assert reason and str(unguarded) in reason and 'if __name__ == "__main__":' in reason
    _fake_main(monkeypatch, __file__=str(guarded), __spec__=None)
    assert synthetic.spawn_blocker() is None
    _fake_main(monkeypatch, __file__="<stdin>", __spec__=None)
    assert "<stdin>" in synthetic.spawn_blocker()
    _fake_main(monkeypatch, __spec__=None)  # python -c / an interactive session: workers re-run nothing
    assert synthetic.spawn_blocker() is None
    # python -m pkg (a package's __main__ is never re-run by workers)
    spec = types.SimpleNamespace(name="pkg.__main__", origin=str(unguarded))
    _fake_main(monkeypatch, __file__=str(unguarded), __spec__=spec)
    assert synthetic.spawn_blocker() is None
    _fake_main(monkeypatch, __file__=str(unguarded), __spec__=types.SimpleNamespace(name="mod", origin=str(unguarded)))
    assert "guard" in synthetic.spawn_blocker()
    # a daemonic process (a data-loader worker) may not start processes at all
    monkeypatch.setattr(synthetic.mp, "current_process", lambda: types.SimpleNamespace(daemon=True, name="Worker-1"))
    assert "daemonic" in synthetic.spawn_blocker()


class _DeadPool:
    """A ``ProcessPoolExecutor`` whose first task finishes and whose workers then die."""

    def __init__(self, *args, **kwargs) -> None:
        self.calls = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None

    def shutdown(self, *args, **kwargs) -> None:
        return None

    def submit(self, fn, *args):
        from concurrent.futures import Future
        from concurrent.futures.process import BrokenProcessPool

        fut: Future = Future()
        self.calls += 1
        if self.calls == 1:
            fut.set_result(fn(*args))
        else:
            fut.set_exception(BrokenProcessPool("A process in the process pool was terminated abruptly"))
        return fut


class _InlinePool:
    """A ``ProcessPoolExecutor`` stand-in that runs every task at once in this process and counts itself."""

    made: list[_InlinePool] = []

    def __init__(self, *args, **kwargs) -> None:
        self.tasks, self.shut = 0, False
        _InlinePool.made.append(self)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.shutdown()

    def shutdown(self, *args, **kwargs) -> None:
        self.shut = True

    def submit(self, fn, *args):
        from concurrent.futures import Future

        assert not self.shut, "a task was submitted to a pool that was already shut down"
        fut: Future = Future()
        self.tasks += 1
        fut.set_result(fn(*args))
        return fut


def test_the_data_module_renders_its_splits_with_one_pool_of_workers(tmp_path, monkeypatch):
    """``prepare_data`` renders train, val and test one after the other through one pool (the workers' start-up paid
    once), shut down when it is done; a render outside that block starts and shuts its own."""
    import concurrent.futures

    monkeypatch.setattr(synthetic, "_CHUNK", 1)
    monkeypatch.setattr(synthetic, "spawn_blocker", lambda: None)
    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", _InlinePool)
    monkeypatch.setattr(_InlinePool, "made", [])
    options = {**TINY, "render_workers": 2}
    dm = HandDataModule(name="synthetic", root=str(tmp_path), num_workers=0, reader_options=options,
                        num_samples={"train": 4, "val": 3, "test": 3})  # fmt: skip
    dm.prepare_data()
    (pool,) = _InlinePool.made
    assert pool.tasks == 4 + 3 + 3 and pool.shut
    assert not synthetic._SHARED_POOLS  # the block is closed
    for split, n in (("train", 4), ("val", 3), ("test", 3)):
        assert len(read_records("synthetic", str(tmp_path), split, num_samples=n, **options)) == n  # cached
    read_records("synthetic", str(tmp_path), "val", num_samples=6, **options)  # 3 more, outside the block
    assert len(_InlinePool.made) == 2 and _InlinePool.made[1].tasks == 3 and _InlinePool.made[1].shut


def test_a_shared_pool_whose_workers_died_is_not_reused(tmp_path, monkeypatch, caplog):
    import concurrent.futures

    monkeypatch.setattr(synthetic, "_CHUNK", 1)
    monkeypatch.setattr(synthetic, "spawn_blocker", lambda: None)
    monkeypatch.setattr(_InlinePool, "made", [])
    with synthetic.shared_render_pool(), caplog.at_level(logging.WARNING, logger=synthetic.__name__):
        monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", _DeadPool)
        assert len(read_records("synthetic", str(tmp_path), "val", num_samples=4, render_workers=2, **TINY)) == 4
        assert any("worker process died" in r.getMessage() for r in caplog.records)
        monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", _InlinePool)
        assert len(read_records("synthetic", str(tmp_path), "test", num_samples=3, render_workers=2, **TINY)) == 3
    (pool,) = _InlinePool.made  # a new pool after the broken one, not the dead one again
    assert pool.tasks == 3 and pool.shut


def test_dead_workers_fall_back_to_one_process(tmp_path, monkeypatch, caplog):
    import concurrent.futures

    monkeypatch.setattr(synthetic, "_CHUNK", 1)
    monkeypatch.setattr(synthetic, "spawn_blocker", lambda: None)
    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", _DeadPool)
    with caplog.at_level(logging.WARNING, logger=synthetic.__name__):
        records = read_records("synthetic", str(tmp_path), "val", num_samples=4, render_workers=2, **TINY)
    assert len(records) == 4 and all(os.path.isfile(r.image_path) for r in records)
    (warning,) = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert "worker process died" in warning and "BrokenProcessPool" in warning
    assert re.search(r"rendering the remaining [34] samples in this one process", warning)

    def no_pool(*args, **kwargs):
        raise OSError(38, "Function not implemented")  # e.g. no POSIX semaphores in a sandbox

    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", no_pool)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger=synthetic.__name__):
        again = read_records("synthetic", str(tmp_path), "test", num_samples=3, render_workers=2, **TINY)
    assert len(again) == 3
    assert any("cannot be created" in r.getMessage() and "OSError" in r.getMessage() for r in caplog.records)


# ---------------------------------------------------------------------------------------------------------------
# 2. Atomic caches; a cache cut short is rendered again
# ---------------------------------------------------------------------------------------------------------------


def _cache_file(records) -> Path:
    return Path(records[0].image_path).parents[1] / "annotations.npz"


def _damage(path: Path, how: str) -> None:
    if how == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif how == "garbage":
        path.write_bytes(os.urandom(path.stat().st_size))
    elif how == "missing_key":
        with np.load(path) as npz:
            arrays = {k: npz[k] for k in npz.files if k != "visible"}
        with open(path, "wb") as fh:
            np.savez(fh, **arrays)
    elif how == "wrong_length":
        with np.load(path) as npz:
            arrays = {k: npz[k] for k in npz.files}
        arrays["K"] = arrays["K"][:1]
        with open(path, "wb") as fh:
            np.savez(fh, **arrays)
    else:  # a missing image (e.g. removed by hand)
        (path.parent / "images" / "000001.jpg").unlink()


@pytest.mark.parametrize("how", ["truncated", "garbage", "missing_key", "wrong_length", "missing_image"])
def test_damaged_cache_is_rerendered_with_a_warning(tmp_path, how, caplog):
    first = read_records("synthetic", str(tmp_path), "test", num_samples=3, **TINY)
    path = _cache_file(first)
    _damage(path, how)
    with caplog.at_level(logging.WARNING, logger=synthetic.__name__):
        again = read_records("synthetic", str(tmp_path), "test", num_samples=3, **TINY)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "re-rendered" in warnings[0] and str(path.parent) in warnings[0]
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a.joints3d, b.joints3d)
        assert os.path.getsize(b.image_path) > 0
    with np.load(path) as npz:  # the cache is whole again
        assert len(npz["joints3d"]) == 3
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger=synthetic.__name__):
        read_records("synthetic", str(tmp_path), "test", num_samples=3, **TINY)
    assert not caplog.records


def test_interrupted_cache_write_keeps_the_previous_cache(tmp_path, monkeypatch):
    first = read_records("synthetic", str(tmp_path), "train", num_samples=2, **TINY)
    path = _cache_file(first)
    before = path.read_bytes()

    class Killed(Exception):
        pass

    real_savez = np.savez

    def savez_then_die(fh, **arrays):
        fh.write(b"PK\x03\x04 half a zip")  # what a killed writer leaves behind
        raise Killed

    monkeypatch.setattr(np, "savez", savez_then_die)
    with pytest.raises(Killed):
        read_records("synthetic", str(tmp_path), "train", num_samples=4, **TINY)
    monkeypatch.setattr(np, "savez", real_savez)
    assert path.read_bytes() == before  # the cache still describes its 2 samples
    assert not [p for p in path.parent.rglob("*.tmp")]  # no temporary file left behind
    more = read_records("synthetic", str(tmp_path), "train", num_samples=4, **TINY)
    assert len(more) == 4
    np.testing.assert_array_equal(more[1].joints3d, first[1].joints3d)
    import json

    assert json.loads((path.parent / "config.json").read_text())["image_size"] == 32


def test_save_npz_is_atomic_and_appends_the_suffix(tmp_path, monkeypatch):
    from handpose.hand import mano_io

    arrays = fake_mano_arrays(n_verts=100)
    arrays["f"] = arrays["f"] % 100
    mano_io.save_npz(arrays, tmp_path / "model")
    assert set(load_mano_file(tmp_path / "model.npz")) >= set(REQUIRED_KEYS)

    def boom(fh, **arrays):
        fh.write(b"partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(OSError):
        mano_io.save_npz(arrays, tmp_path / "other.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.npz"]


# ---------------------------------------------------------------------------------------------------------------
# 3. Clear errors
# ---------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", DATASETS)
def test_missing_root_names_data_root_and_what_to_do(tmp_path, name):
    nowhere = tmp_path / "nowhere"
    if name == "synthetic":
        # the render cache folder is created on first use; a root that cannot be a folder is the user's to fix
        records = read_records(name, str(nowhere), "test", num_samples=1, **TINY)
        assert len(records) == 1 and nowhere.is_dir()
        blocked = tmp_path / "a_file"
        blocked.write_text("not a folder")
        with pytest.raises(DatasetError) as e:
            read_records(name, str(blocked), "test", num_samples=1, **TINY)
        msg = str(e.value)
        assert "data.root" in msg and str(blocked) in msg and "writable folder" in msg
        return
    with pytest.raises(DatasetError) as e:
        read_records(name, str(nowhere), "test")
    msg = str(e.value)
    assert "data.root" in msg and str(nowhere) in msg
    if name in READERS:
        module = READERS[name]
        assert "does not exist" in msg and module.LAYOUT.splitlines()[1].strip() in msg
        assert module.URL.split()[0] in msg and "extract" in msg


def _cut_last_line(path: Path) -> None:
    lines = path.read_text().splitlines()
    lines[-1] = lines[-1][: len(lines[-1]) // 3]
    path.write_text("\n".join(lines) + "\n")


def _cut_in_half(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


TRUNCATED = {
    "stb": ("labels/B1Random_SK.mat", _cut_in_half),
    "rhd": ("evaluation/anno_evaluation.pickle", _cut_in_half),
    "mpii_nzsl": ("manual_test/000648952_02_l.json", _cut_in_half),
    "dexter_object": ("data/Rigid/annotations/Rigid3D.txt", _cut_last_line),
    "egodexter": ("data/Kitchen/annotation.txt_3D.txt", _cut_last_line),
}


@pytest.mark.parametrize("name", list(TRUNCATED))
def test_truncated_annotation_file_is_named_as_truncated(tmp_path, name):
    root = _fixture(tmp_path, name)
    rel, cut = TRUNCATED[name]
    cut(root / rel)
    with pytest.raises(DatasetError) as e:
        read_records(name, str(root), "test")
    msg = str(e.value)
    assert str(root / rel) in msg and "truncated" in msg and "expected" in msg
    assert "re-download" in msg.lower() and READERS[name].URL.split()[0] in msg
    if name in ("stb", "rhd", "mpii_nzsl"):  # the scipy / pickle / json error is chained, not the one raised
        assert e.value.__cause__ is not None and not isinstance(e.value.__cause__, HandposeError)


def test_short_row_in_the_middle_is_named_corrupt(tmp_path):
    root = _fixture(tmp_path, "dexter_object")
    path = root / "data" / "Rigid" / "annotations" / "Rigid3D.txt"
    lines = path.read_text().splitlines()
    lines[0] = ";".join(lines[0].split(";")[:3])
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError) as e:
        read_records("dexter_object", str(root), "test")
    msg = str(e.value)
    assert "line 1 of" in msg and "corrupt" in msg and "at least 5" in msg and "Re-download" in msg


def _write_mano(path: Path, drop: tuple[str, ...] = (), **changes) -> Path:
    arrays = fake_mano_arrays(n_verts=100)
    arrays["f"] = arrays["f"] % 100
    arrays.update(changes)
    for key in drop:
        del arrays[key]
    if path.suffix == ".npz":
        arrays = {k: (v.toarray() if hasattr(v, "toarray") else np.asarray(v)) for k, v in arrays.items()}
        np.savez(path, **arrays)
    else:
        with open(path, "wb") as fh:
            pickle.dump(arrays, fh)
    return path


@pytest.mark.parametrize("suffix", [".pkl", ".npz"])
def test_mano_file_missing_keys_lists_them_with_what_they_should_be(tmp_path, suffix):
    path = _write_mano(tmp_path / f"MANO_RIGHT{suffix}", drop=("posedirs", "hands_components"))
    with pytest.raises(HandModelFileError) as e:
        load_mano_file(path)
    msg = str(e.value)
    assert str(path) in msg and "missing key(s) ['posedirs', 'hands_components']" in msg
    assert REQUIRED_KEYS["posedirs"] in msg and REQUIRED_KEYS["hands_components"] in msg
    assert "v_template" in msg  # the keys the file does have
    assert "hand_model.path" in msg and "https://mano.is.tue.mpg.de" in msg and "hand_model=embedded" in msg


@pytest.mark.parametrize(
    "change, expect",
    [
        ({"f": np.zeros((0, 3), np.int64)}, "'f' must be a non-empty"),
        ({"f": np.zeros((4, 3), np.float64)}, "integer array"),
        ({"kintree_table": np.array([[0] + [20] * 15, list(range(16))])}, "'kintree_table'"),
        ({"hands_mean": np.full(45, np.nan)}, "'hands_mean' must hold finite numbers"),
        ({"v_template": "not an array"}, "'v_template'"),
    ],
)
def test_broken_mano_arrays_are_named_not_a_numpy_traceback(tmp_path, change, expect):
    path = _write_mano(tmp_path / "MANO_RIGHT.pkl", **change)
    with pytest.raises(HandModelFileError, match=re.escape(expect)) as e:
        load_mano_file(path)
    assert str(path) in str(e.value) and "hand_model.path" in str(e.value)


def test_truncated_mano_file_says_so(tmp_path):
    path = _write_mano(tmp_path / "MANO_RIGHT.pkl")
    _cut_in_half(path)
    with pytest.raises(HandModelFileError) as e:
        load_mano_file(path)
    msg = str(e.value)
    assert str(path) in msg and "truncated" in msg and "https://mano.is.tue.mpg.de" in msg


def test_too_many_pca_components_names_the_key(tmp_path):
    from handpose.hand.hand_model import HandModel

    arrays = fake_mano_arrays(n_verts=800)
    arrays["hands_components"] = arrays["hands_components"][:6]
    path = tmp_path / "MANO_RIGHT.pkl"
    with open(path, "wb") as fh:
        pickle.dump(arrays, fh)
    with pytest.raises(HandModelFileError, match=r"hand_model.num_pca_comps=10 .* only 6 pose components"):
        HandModel(source="mano", path=str(path), num_pca_comps=10)
    with pytest.raises(HandposeError, match=r"hand_model.num_pca_comps must be an integer in 1..45"):
        HandModel(source="embedded", num_pca_comps=0)


def _datamodule(**kwargs) -> HandDataModule:
    return HandDataModule(num_workers=0, batch_size=2, **kwargs)


def test_empty_split_names_the_split_key_the_splits_and_the_filter(tmp_path, fixture_roots):
    dm = _datamodule(name="rhd", root=fixture_roots["rhd"],
                     reader_options={"val_fraction": 0.4, "hands": "both", "min_visible": 100})  # fmt: skip
    with pytest.raises(DatasetError) as e:
        dm.setup("fit")
    msg = str(e.value)
    assert "split 'train' (chosen by data.train_split) has no samples" in msg
    assert "'min_visible': 100" in msg and "data.reader_options" in msg
    assert "['train', 'val', 'test']" in msg and "to null" in msg

    syn = _datamodule(name="synthetic", root=str(tmp_path), num_samples={"train": 2, "val": 0},
                      reader_options=TINY)  # fmt: skip
    with pytest.raises(DatasetError) as e:
        syn.prepare_data()
    msg = str(e.value)
    assert "split 'val' (chosen by data.val_split)" in msg and "data.num_samples.val" in msg


def test_errors_of_a_mix_entry_name_that_entry(fixture_roots, tmp_path):
    dm = _datamodule(name="rhd", root=fixture_roots["rhd"], reader_options={"val_fraction": 0.4},
                     mix=[{"name": "stb", "root": str(tmp_path / "no_stb")}])  # fmt: skip
    with pytest.raises(DatasetError) as e:
        dm.setup("fit")
    msg = str(e.value)
    assert msg.startswith("data.mix[0] (stb") and "data.mix[0].root" in msg and str(tmp_path / "no_stb") in msg


def test_unknown_reader_option_names_reader_options(fixture_roots):
    with pytest.raises(DatasetError) as e:
        read_records("stb", fixture_roots["stb"], "test", hands="both")
    msg = str(e.value)
    assert "['hands']" in msg and "data.reader_options" in msg and "skip_missing_images" in msg


def test_missing_image_hint_names_a_key_that_works(tmp_path):
    from tests.helpers import compose_train

    root = _fixture(tmp_path, "stb")
    (root / "images" / "B1Random" / "SK_color_1.png").unlink()
    with pytest.raises(DatasetError) as e:
        read_records("stb", str(root), "test")
    msg = str(e.value)
    assert "data.reader_options.skip_missing_images=true" in msg
    override = re.search(r"\+\+data\.reader_options\.skip_missing_images=true", msg).group(0)
    cfg = compose_train(["data=stb", override])  # the hinted override composes ...
    options = dict(cfg.data.reader_options)
    assert options["skip_missing_images"] is True
    assert len(read_records("stb", str(root), "test", **options)) == 3  # ... and does what the message says


# -- every config key a hint names exists ---------------------------------------------------------------------

#: The files of the data layer whose messages are checked (each hint must name a real key).
HINT_FILES = [
    *sorted((SRC / "data" / "readers").glob("*.py")),
    SRC / "data" / "registry.py",
    SRC / "data" / "annotation.py",
    SRC / "data" / "synthetic.py",
    SRC / "data" / "render.py",
    SRC / "data" / "datamodule.py",
    SRC / "hand" / "mano_io.py",
    SRC / "hand" / "hand_model.py",
]
_KEY = re.compile(r"(?<![\w./-])(data|hand_model|paths)\.([A-Za-z_][\w]*(?:\.[A-Za-z_][\w]*)*)")


def _strings(path: Path) -> list[str]:
    """Every string literal of a module (f-strings as their literal parts)."""
    tree = ast.parse(path.read_text())
    return [n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)]


def _real_keys() -> dict[str, set[str]]:
    from omegaconf import OmegaConf

    from handpose.data import folder

    conf = REPO / "conf"
    data = set()
    for f in (conf / "data").glob("*.yaml"):
        data |= set(OmegaConf.load(f).keys())
    options = set(synthetic.SyntheticConfig.__dataclass_fields__) | set(inspect.signature(synthetic.read).parameters)
    for module in (*READERS.values(), folder):
        options |= set(inspect.signature(module.read).parameters)
    hand = set().union(*(OmegaConf.load(f).keys() for f in (conf / "hand_model").glob("*.yaml")))
    paths = set(OmegaConf.load(conf / "paths" / "default.yaml").keys())
    return {"data": data - {"defaults"}, "reader_options": options - {"root", "split"}, "hand_model": hand,
            "paths": paths, "splits": {"train", "val", "test"}}  # fmt: skip


def _check_key(group: str, parts: list[str], real: dict[str, set[str]]) -> str | None:
    if group == "hand_model":
        return None if parts[0] in real["hand_model"] or parts[0] == "py" else f"hand_model.{parts[0]}"
    if group == "paths":
        return None if parts[0] in real["paths"] else f"paths.{parts[0]}"
    top, rest = parts[0], parts[1:]
    if top not in real["data"]:
        return f"data.{top}"
    if top == "reader_options" and rest and rest[0] not in real["reader_options"]:
        return f"data.reader_options.{rest[0]}"
    if top == "split_reader_options" and len(rest) >= 2 and (
        rest[0] not in real["splits"] or rest[1] not in real["reader_options"]
    ):
        return f"data.split_reader_options.{'.'.join(rest)}"
    if top == "num_samples" and rest and rest[0] not in real["splits"]:
        return f"data.num_samples.{rest[0]}"
    return None


def test_every_hinted_config_key_exists():
    real = _real_keys()
    bad = []
    for path in HINT_FILES:
        for text in _strings(path):
            for m in _KEY.finditer(text):
                problem = _check_key(m.group(1), m.group(2).split("."), real)
                if problem:
                    bad.append(f"{path.relative_to(REPO)}: {problem}")
        # option_key("name", ...) builds data.reader_options.<name>
        for m in re.finditer(r"option_key\(['\"](\w+)['\"]", path.read_text()):
            if m.group(1) not in real["reader_options"]:
                bad.append(f"{path.relative_to(REPO)}: data.reader_options.{m.group(1)}")
    assert not bad, f"hints naming config keys that do not exist: {sorted(set(bad))}"
    # the old, wrong hints are gone
    text = "\n".join(p.read_text() for p in HINT_FILES)
    assert "data.skip_missing_images" not in text and "data.hand_model=" not in text


def test_synthetic_hand_model_hint_names_reader_options(tmp_path):
    with pytest.raises(DatasetError) as e:
        read_records("synthetic", str(tmp_path), "test", num_samples=1, hand_model="mano", **TINY)
    msg = str(e.value)
    assert "data.reader_options.hand_model='mano'" in msg and "embedded" in msg


@pytest.mark.parametrize(
    "option, value", [("image_size", 0), ("depth_range", [700.0, 300.0]), ("supersample", 0), ("jpeg_quality", 101)]
)
def test_bad_synthetic_settings_name_their_key_before_rendering(tmp_path, option, value):
    with pytest.raises(DatasetError, match=re.escape(f"data.reader_options.{option} must be")):
        read_records("synthetic", str(tmp_path), "test", num_samples=1, progress=False, **{option: value})
    assert not list(tmp_path.iterdir())  # nothing rendered or created


def test_bad_split_names_the_split_keys(fixture_roots):
    with pytest.raises(DatasetError, match=r"data.train_split / data.val_split / data.test_split"):
        read_records("dexter_object", fixture_roots["dexter_object"], "train")
    with pytest.raises(DatasetError, match=r"data.train_split"):
        read_records("stb", fixture_roots["stb"], "validation")
    with pytest.raises(DatasetError, match=r"data.name='nope'"):
        read_records("nope", ".", "test")


def test_readers_raise_no_bare_low_level_exception():
    """The readers turn every low-level failure into a DatasetError: no bare ValueError/KeyError/OSError raised."""
    offenders = []
    for path in sorted((SRC / "data" / "readers").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call):
                name = getattr(node.exc.func, "id", getattr(node.exc.func, "attr", ""))
                if name in ("ValueError", "KeyError", "OSError", "IndexError", "TypeError"):
                    offenders.append(f"{path.name}:{node.lineno} raises {name}")
    assert not offenders, offenders
