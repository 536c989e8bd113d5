"""The command-line entry points as a new user meets them: ``predict`` on a folder with a run's eval.yaml (boxes,
unusable files), ``handpose.data.inspect`` on every dataset config, and one clear ``error: ...`` line for the
mistakes that LightningCLI or a reader would otherwise answer with a usage dump or a traceback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from handpose.errors import USER_ERROR_EXIT, ConfigError, HandposeError, InputFileError
from tests.helpers import compose_train

REPO = Path(__file__).resolve().parents[1]
FIXTURE_DATASETS = ("stb", "rhd", "mpii_nzsl", "dexter_object", "egodexter")


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory, cache_dir):
    """One smoke run with two stages (prior, generator) shared by every test of the module."""
    from handpose.train import run

    out = tmp_path_factory.mktemp("run")
    run(compose_train(["+experiment=smoke", "stages=[prior,generator]"], output_dir=str(out), cache_dir=cache_dir))
    return out


def _eval_yaml(run: Path, stage: str) -> str:
    return str(run / stage / "eval.yaml")


def _ckpt(run: Path, stage: str) -> str:
    return str(run / stage / "checkpoints" / "best.ckpt")


def _predict(run: Path, folder: Path, out: Path, *extra: str) -> dict:
    from handpose.evaluate import main

    main(["predict", "--config", _eval_yaml(run, "prior"), "--ckpt_path", _ckpt(run, "prior"),
          "--data.name", "images", "--data.root", str(folder), *extra, "--out_dir", str(out)])  # fmt: skip
    return json.loads((out / "predictions.json").read_text())


def _test_renders(run: Path, n: int) -> list:
    """The first ``n`` synthetic test records of the run's own data settings (rendered into the session cache)."""
    import yaml

    from handpose.data.registry import read_records

    data = yaml.safe_load(Path(_eval_yaml(run, "prior")).read_text())["data"]
    return read_records("synthetic", data["root"], "test", **data["reader_options"], num_samples=n)


def _render_folder(run: Path, folder: Path, n: int) -> list:
    """``n`` test renders copied into ``folder`` as ``00000.png`` ...; returns their records."""
    records = _test_renders(run, n)
    folder.mkdir(parents=True)
    for i, record in enumerate(records):
        cv2.imwrite(str(folder / f"{i:05d}.png"), cv2.imread(record.image_path))
    return records


def _assert_one_line(text: str, *names: str) -> None:
    assert "Traceback" not in text
    for name in names:
        assert name in text, (name, text)


# -- predict ---------------------------------------------------------------------------------------------------


def test_predict_with_a_runs_eval_yaml_on_an_image_folder(trained_run, tmp_path):
    """The command of the defect report: the run's eval.yaml carries the synthetic renderer's reader options, which
    must not reach the image-folder reader."""
    folder = tmp_path / "pictures"
    _render_folder(trained_run, folder, 3)
    cv2.imwrite(str(folder / "wide.jpg"), np.full((90, 160, 3), 120, np.uint8))
    result = _predict(trained_run, folder, tmp_path / "out", "--data.num_samples", "null")
    names = sorted(Path(h["image_path"]).name for h in result["hands"])
    assert names == ["00000.png", "00001.png", "00002.png", "wide.jpg"] and result["skipped"] == []


def test_boxes_lower_the_2d_error_on_synthetic_renders(trained_run, tmp_path):
    """Tight boxes (the ground-truth joints' box) against whole pictures, on a handful of the project's own test
    renders: the 2D error in image pixels is lower with boxes."""
    folder = tmp_path / "renders"
    records = _render_folder(trained_run, folder, 8)
    boxes = {f"{i:05d}.png": [{"box": [*r.joints2d.min(axis=0).tolist(), *r.joints2d.max(axis=0).tolist()],
                               "is_left": bool(r.is_left)}] for i, r in enumerate(records)}  # fmt: skip
    (tmp_path / "boxes.json").write_text(json.dumps(boxes))
    errors = {}
    for label, options in [("boxes", "{boxes: %s}" % (tmp_path / "boxes.json")), ("whole", "{}")]:
        hands = _predict(trained_run, folder, tmp_path / label, "--data.reader_options", options)["hands"]
        assert len(hands) == len(records)
        gt = [records[int(Path(h["image_path"]).stem)].joints2d for h in hands]
        per_hand = [np.linalg.norm(np.asarray(h["joints2d_px"]) - g, axis=1).mean() for h, g in zip(hands, gt)]
        errors[label] = float(np.mean(per_hand))
    assert errors["boxes"] < errors["whole"], errors


def test_unusable_images_are_skipped_and_listed(trained_run, tmp_path, capsys):
    folder = tmp_path / "mixed"
    _render_folder(trained_run, folder, 2)
    encoded = cv2.imencode(".jpg", cv2.imread(str(folder / "00000.png")))[1].tobytes()
    (folder / "cut.jpg").write_bytes(encoded[: len(encoded) * 2 // 3])  # a really truncated JPEG ...
    assert cv2.imread(str(folder / "cut.jpg")) is not None  # ... that OpenCV decodes anyway (grey rows)
    (folder / "notes.png").write_text("not a picture")
    result = _predict(trained_run, folder, tmp_path / "out", "--data.num_workers", "0")
    assert sorted(Path(h["image_path"]).name for h in result["hands"]) == ["00000.png", "00001.png"]
    reasons = {Path(s["image_path"]).name: s["reason"] for s in result["skipped"]}
    assert sorted(reasons) == ["cut.jpg", "notes.png"] and reasons["cut.jpg"].startswith("truncated")
    printed = capsys.readouterr().out
    assert "cut.jpg: truncated" in printed and "notes.png: not an image" in printed


def test_training_still_fails_loudly_on_a_broken_image(tmp_path):
    from handpose.data.image_io import load_image
    from handpose.data.record import DatasetError

    broken = tmp_path / "broken.jpg"
    broken.write_text("garbage")
    with pytest.raises(DatasetError, match="broken.jpg.*could not be decoded"):
        load_image(str(broken))


def test_images_reader_names_options_of_another_dataset(tmp_path):
    from handpose.data.record import DatasetError
    from handpose.data.registry import read_records

    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(DatasetError, match=r"unknown reader option\(s\) \['labels'\].*boxes"):
        read_records("images", str(tmp_path), "test", labels="annotated")


# -- inspect ---------------------------------------------------------------------------------------------------


def _inspect_overrides(name: str, roots: dict[str, str], cache_dir: str, log_dir: Path) -> list[str]:
    if name == "synthetic":
        data = [f"data.root={cache_dir}/synthetic", "data.num_samples={train: 6, val: 3, test: 3}"]
    else:
        data = [f"data={name}", f"data.root={roots[name]}"]
        if name in ("rhd", "mpii_nzsl"):
            data.append("data.reader_options.val_fraction=0.4")  # the fixtures are tiny
    return [*data, f"paths.log_dir={log_dir}", "+per_split=2"]


@pytest.mark.parametrize("name", ["synthetic", *FIXTURE_DATASETS])
def test_inspect_writes_into_its_own_folder(name, fixture_roots, cache_dir, tmp_path):
    from handpose.data.inspect import main

    checkout_train = REPO / "outputs" / "train"
    before = sorted(checkout_train.rglob("*")) if checkout_train.exists() else None
    result = main(_inspect_overrides(name, fixture_roots, cache_dir, tmp_path))
    folder = Path(result["png"]).parent
    assert folder.parent == tmp_path / "inspect" / name
    assert sorted(p.name for p in folder.iterdir()) == ["counts.json", f"inspect_{name}.png"]
    counts = json.loads((folder / "counts.json").read_text())
    assert counts["dataset"] == name and all(c["hands"] > 0 for c in counts["splits"].values())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["inspect"]  # nothing under <log_dir>/train
    assert (sorted(checkout_train.rglob("*")) if checkout_train.exists() else None) == before


def test_inspect_missing_root_names_it_and_writes_nothing(tmp_path):
    from handpose.data.inspect import main
    from handpose.data.record import DatasetError

    with pytest.raises(DatasetError, match="no_such_folder"):
        main(["data=stb", f"data.root={tmp_path / 'no_such_folder'}", f"paths.log_dir={tmp_path / 'logs'}"])
    assert not (tmp_path / "logs").exists()


def test_inspect_bad_override_is_a_config_error(tmp_path):
    from handpose.data.inspect import main

    with pytest.raises(ConfigError, match="data/no_such_dataset"):
        main(["data=no_such_dataset", f"paths.log_dir={tmp_path}"])


# -- evaluation and export errors ------------------------------------------------------------------------------


def test_eval_yaml_of_another_stage_names_both_files_and_the_right_one(trained_run):
    from handpose.evaluate import main

    with pytest.raises(ConfigError) as info:
        main(["test", "--config", _eval_yaml(trained_run, "generator"), "--ckpt_path", _ckpt(trained_run, "prior")])
    message = str(info.value)
    _assert_one_line(message, _eval_yaml(trained_run, "generator"), _ckpt(trained_run, "prior"), "GeneratorStage",
                     "PriorStage")  # fmt: skip
    assert message.endswith(f"--config {Path(_eval_yaml(trained_run, 'prior')).resolve()}")


def test_missing_checkpoint_names_it(trained_run, tmp_path):
    from handpose.evaluate import main

    missing = str(tmp_path / "nowhere" / "best.ckpt")
    with pytest.raises(InputFileError) as info:
        main(["test", "--config", _eval_yaml(trained_run, "prior"), "--ckpt_path", missing])
    _assert_one_line(str(info.value), "--ckpt_path", missing, "does not exist")


def test_file_that_is_not_a_handpose_checkpoint_names_it(trained_run, tmp_path):
    import torch

    from handpose.evaluate import main

    text, foreign = tmp_path / "notes.ckpt", tmp_path / "foreign.ckpt"
    text.write_text("not a checkpoint")
    torch.save({"state_dict": {}, "hyper_parameters": {"lr": 0.1}}, foreign)
    for path, says in ((text, "not a PyTorch checkpoint"), (foreign, "not of a handpose stage")):
        with pytest.raises(InputFileError) as info:
            main(["test", "--config", _eval_yaml(trained_run, "prior"), "--ckpt_path", str(path)])
        _assert_one_line(str(info.value), str(path), says)


def test_missing_config_names_it(trained_run, tmp_path):
    from handpose.evaluate import main

    missing = str(tmp_path / "eval.yaml")
    with pytest.raises(InputFileError) as info:
        main(["test", "--config", missing, "--ckpt_path", _ckpt(trained_run, "prior")])
    _assert_one_line(str(info.value), "--config", missing, "does not exist")


def test_export_error_path(tmp_path, capsys):
    from handpose.export import main

    bogus = tmp_path / "model.ckpt"
    bogus.write_text("not a checkpoint")
    with pytest.raises(SystemExit) as info:
        main(["--ckpt", str(bogus), "--out", str(tmp_path / "model.onnx")])
    err = capsys.readouterr().err
    assert info.value.code == USER_ERROR_EXIT and err.startswith("error: --ckpt ") and err.count("\n") == 1
    _assert_one_line(err, str(bogus), "not a PyTorch checkpoint")
    assert not (tmp_path / "model.onnx").exists()


def test_run_cli_prints_one_line_or_reraises_when_verbose(monkeypatch, capsys):
    from handpose.utils.cli import run_cli

    def fail() -> None:
        raise ConfigError("data.root: expected a folder; pass data.root=DIR")

    monkeypatch.delenv("HANDPOSE_VERBOSE", raising=False)
    with pytest.raises(SystemExit) as info:
        run_cli(fail)
    assert info.value.code == USER_ERROR_EXIT
    assert capsys.readouterr().err == "error: data.root: expected a folder; pass data.root=DIR\n"
    monkeypatch.setenv("HANDPOSE_VERBOSE", "1")
    with pytest.raises(HandposeError, match="data.root"):
        run_cli(fail)
    assert run_cli(lambda: 7) == 7


# -- the same through `python -m`: exit status 2, one line on stderr, no traceback -------------------------------


def _run(module: str, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "HANDPOSE_VERBOSE"}
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=120, env=env,
                          cwd=REPO)  # fmt: skip


def _assert_user_error(proc: subprocess.CompletedProcess, *names: str) -> None:
    assert proc.returncode == USER_ERROR_EXIT, proc.stderr[-2000:]
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and "Traceback" not in proc.stderr and "usage:" not in proc.stderr, proc.stderr
    _assert_one_line(last, *names)


@pytest.mark.slow
def test_evaluate_stage_mismatch_from_the_command_line(trained_run):
    proc = _run("handpose.evaluate", "test", "--config", _eval_yaml(trained_run, "generator"),
                "--ckpt_path", _ckpt(trained_run, "prior"))  # fmt: skip
    _assert_user_error(proc, _eval_yaml(trained_run, "generator"), _ckpt(trained_run, "prior"))


@pytest.mark.slow
def test_export_missing_checkpoint_from_the_command_line(tmp_path):
    missing = str(tmp_path / "nowhere.ckpt")
    _assert_user_error(_run("handpose.export", "--ckpt", missing, "--out", str(tmp_path / "m.onnx")), missing)


@pytest.mark.slow
def test_inspect_missing_root_from_the_command_line(tmp_path):
    missing = str(tmp_path / "no_such_folder")
    logs = tmp_path / "logs"
    proc = _run("handpose.data.inspect", "data=dexter_object", f"data.root={missing}", f"paths.log_dir={logs}")
    assert proc.returncode == USER_ERROR_EXIT and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert f"error: dexter_object: dataset root data.root='{missing}' does not exist" in proc.stderr
    assert not (tmp_path / "logs").exists()
