"""Bad input on the training command line: one ``error:`` line naming the key or file, exit status 2, no traceback,
and nothing trained. (The messages themselves are tested in process next to the code that raises them.)"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow


def _train(args: list[str], tmp_path, cache_dir) -> subprocess.CompletedProcess:
    env = {**os.environ, "HANDPOSE_CACHE": cache_dir, "WANDB_MODE": "disabled", "HANDPOSE_VERBOSE": ""}
    return subprocess.run([sys.executable, "-m", "handpose.train", "+experiment=smoke", *args,
                           f"hydra.run.dir={tmp_path / 'run'}"], capture_output=True, text=True, env=env,
                          timeout=300, cwd=tmp_path)  # fmt: skip


def _mano_without_posedirs(tmp_path) -> str:
    from tests.test_hand_model import fake_mano_arrays

    arrays = fake_mano_arrays()
    del arrays["posedirs"]
    path = tmp_path / "MANO_RIGHT.pkl"
    path.write_bytes(pickle.dumps(arrays, protocol=2))
    return str(path)


CASES = {
    "batch-size-not-a-number": (["data.batch_size=abc"], ["data.batch_size", "abc"]),
    "negative-lambda": (["loss.lambda_len=-1"], ["lambda_len", "-1"]),
    "misplaced-deformation-option": (["+stage.generator.module.deformation_options.hiden=8"], ["deformation_options.hiden", "hidden"]),
    "missing-init-from": (["stages=[generator]", "init_from=/nowhere/best.ckpt"], ["init_from", "/nowhere/best.ckpt"]),
    "missing-dataset-root": (["data=rhd", "data.root=/nowhere/RHD"], ["data.root", "/nowhere/RHD"]),
    "unknown-split": (["data.test_split=tset"], ["data.test_split", "tset"]),
    "mano-file-missing-a-key": (["hand_model=mano", "hand_model.path=MANO"], ["posedirs"]),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_line_naming_the_key(case, tmp_path, cache_dir):
    args, names = CASES[case]
    args = [a.replace("MANO", _mano_without_posedirs(tmp_path)) if a.endswith("=MANO") else a for a in args]
    proc = _train(args, tmp_path, cache_dir)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-3000:])
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout, proc.stderr[-3000:]
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, proc.stderr[-3000:]
    for name in names:
        assert name in proc.stderr, (name, proc.stderr[-3000:])
    assert not list((tmp_path / "run").rglob("*.ckpt")), "nothing was trained"
