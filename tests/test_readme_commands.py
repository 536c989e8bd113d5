"""The README's commands, verbatim, run from a temporary folder as a new user would (placeholders filled in).

Each command is looked up in README.md first, so a README edit that changes a command without the test (or the
other way round) fails here.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from handpose.utils.config import PROJECT_ROOT

pytestmark = pytest.mark.slow

README = (PROJECT_ROOT / "README.md").read_text()

SMOKE = "python -m handpose.train +experiment=smoke"
RESUME = "python -m handpose.train resume=RUN"
EVALUATE = "python -m handpose.evaluate test --config RUN/prior/eval.yaml --ckpt_path RUN/prior/checkpoints/best.ckpt"
PREDICT = ("python -m handpose.evaluate predict --config RUN/prior/eval.yaml --ckpt_path RUN/prior/checkpoints/best.ckpt \\\n"
           "    --data.name images --data.root my_pictures/ --data.reader_options '{boxes: boxes.json}'")  # fmt: skip
EXPORT = "python -m handpose.export --ckpt RUN/generator/checkpoints/best.ckpt --out generator.onnx --check"
INSPECT = "python -m handpose.data.inspect data=rhd data.root=/data/RHD_published_v2"
OPTUNA = "python -m handpose.train -m +sweep=lambda_optuna +experiment=smoke stages=[prior] hydra.sweeper.n_trials=2"


@pytest.fixture(scope="module")
def user(tmp_path_factory, cache_dir):
    """A temporary working folder with its own project root for outputs (HANDPOSE_ROOT) and the shared render cache."""
    home = tmp_path_factory.mktemp("user")
    env = {**os.environ, "HANDPOSE_ROOT": str(home), "HANDPOSE_CACHE": cache_dir, "WANDB_MODE": "disabled"}

    def sh(command: str, **subs: str) -> subprocess.CompletedProcess:
        assert command in README, f"the README no longer shows: {command}"
        for key, value in subs.items():
            command = command.replace(key, value)
        argv = shlex.split(command.replace("\\\n", " "))
        assert argv[0] == "python"
        proc = subprocess.run([sys.executable, *argv[1:]], capture_output=True, text=True, env=env, cwd=home, timeout=600)
        assert proc.returncode == 0, f"{command}\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
        assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
        return proc

    sh.home = home
    return sh


@pytest.fixture(scope="module")
def smoke_run(user) -> Path:
    proc = user(SMOKE)
    runs = sorted((user.home / "outputs" / "smoke" / "runs").iterdir())
    assert len(runs) == 1 and f"run folder: {runs[0]}" in proc.stdout
    assert len(proc.stdout.splitlines()) + len(proc.stderr.splitlines()) < 40, "quiet by default"
    table = [line for line in proc.stdout.splitlines() if line[:1] in "┏┃┡│└"]
    assert table and max(len(line) for line in table) <= 100, "the summary table fits 100 columns"
    return runs[0]


def test_resume_of_a_finished_run(user, smoke_run):
    before = json.loads((smoke_run / "summary.json").read_text())
    user(RESUME, RUN=str(smoke_run))
    after = json.loads((smoke_run / "summary.json").read_text())
    assert after["status"] == "completed" and after["stages"] == before["stages"]


def test_evaluate(user, smoke_run):
    proc = user(EVALUATE, RUN=str(smoke_run))
    results = json.loads((smoke_run / "prior" / "eval" / "results.json").read_text())
    summary = json.loads((smoke_run / "summary.json").read_text())
    assert "evaluation report" in proc.stdout
    assert abs(results["protocols"]["root_relative"]["epe_mean"] - summary["stages"][0]["test_epe"]) < 1e-3


@pytest.mark.parametrize("boxes", [True, False], ids=["with-boxes", "whole-pictures"])
def test_predict(user, smoke_run, cache_dir, boxes):
    pictures = user.home / "my_pictures"
    pictures.mkdir(exist_ok=True)
    test_images = sorted(p for p in Path(cache_dir).rglob("*") if p.parent.name == "images" and p.parent.parent.name == "test")[:4]
    assert test_images, "the smoke run rendered images into the cache"
    box_file = {}
    for i, src in enumerate(test_images):
        image = cv2.imread(str(src))
        cv2.imwrite(str(pictures / f"{i}.png"), image)
        box_file[f"{i}.png"] = [[8, 8, image.shape[1] - 8, image.shape[0] - 8]]
    (user.home / "boxes.json").write_text(json.dumps(box_file))
    out = user.home / f"predict_{boxes}"
    boxes_option = " --data.reader_options '{boxes: boxes.json}'"
    assert boxes_option in PREDICT and "without it the whole picture is the" in README
    # the README's command; without boxes, the same command minus its boxes option
    subs = {"RUN": str(smoke_run), boxes_option: f"{boxes_option if boxes else ''} --out_dir {out}"}
    user(PREDICT, **subs)
    hands = json.loads((out / "predictions.json").read_text())["hands"]
    assert len(hands) == len(test_images)
    assert all(np.isfinite(np.asarray(h["joints3d_mm_root_relative"])).all() for h in hands)


def test_export(user, smoke_run):
    proc = user(EXPORT, RUN=str(smoke_run))
    assert (user.home / "generator.onnx").stat().st_size > 1e6
    assert "ONNX Runtime" in proc.stdout or "max" in proc.stdout.lower()


def test_inspect(user, fixture_roots):
    proc = user(INSPECT, **{"/data/RHD_published_v2": fixture_roots["rhd"]})
    folders = list((user.home / "outputs" / "inspect" / "rhd").iterdir())
    assert len(folders) == 1 and (folders[0] / "counts.json").is_file() and list(folders[0].glob("*.png"))
    assert "hands" in proc.stdout


def test_multirun_optuna_smoke(user):
    user(OPTUNA)
    sweeps = list((user.home / "outputs" / "multiruns").iterdir())
    jobs = [p for p in sweeps[-1].iterdir() if (p / "summary.json").is_file()]
    assert len(jobs) == 2 and all(json.loads((j / "summary.json").read_text())["status"] == "completed" for j in jobs)
    assert (sweeps[-1] / "optimization_results.yaml").is_file()
