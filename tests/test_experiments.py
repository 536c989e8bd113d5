"""The paper's tables as experiment files, the budget group, stage reuse and the checkpoint policy.

Every file under conf/experiment/ (subfolders included) is composed and run at the smoke budget for a few batches,
so a new experiment file is tested without editing this one.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from handpose.utils.config import CONFIG_DIR, experiments_from_overrides
from tests.helpers import compose_train

EXPERIMENTS = sorted(str(p.relative_to(CONFIG_DIR / "experiment").with_suffix("")) for p in (CONFIG_DIR / "experiment").rglob("*.yaml"))
FEW_BATCHES = [f"stage.{s}.max_batches=2" for s in ("prior", "generator", "adversarial", "direct")]


def _data_overrides(cfg, roots: dict[str, str]) -> list[str]:
    """Point a composed experiment's datasets at the real-format fixtures (the datasets are not on this machine)."""
    out = []
    if cfg.data.name != "synthetic":
        out.append(f"data.root={roots[cfg.data.name]}")
        out.append("data.num_workers=0")
        if cfg.data.name in ("rhd", "mpii_nzsl"):
            out.append("data.reader_options.val_fraction=0.4")  # the fixtures are tiny
    if cfg.data.mix:
        out.append(f"data.mix=[{{name: rhd, root: '{roots['rhd']}', split: train, reader_options: {{hands: both}}}}]")
    for name in cfg.test_data:
        out += [f"test_data.{name}.root={roots[name]}", f"test_data.{name}.num_workers=0"]
    return out


def test_the_paper_tables_have_their_rows():
    rows = {e for e in EXPERIMENTS if e.startswith("table")}
    assert {f"table1/{d}" for d in ("stb", "rhd", "mpii_nzsl", "dexter_object", "egodexter")} <= rows
    assert "table2/stages" in rows
    assert {f"table3/{r}" for r in ("fc", "fc_critic", "gcn", "gcn_critic")} <= rows
    assert {"table4/multi", "table4/single"} <= rows
    assert {f"table5/{r}" for r in ("pose_proj", "pose_proj_len", "pose_proj_dir", "all")} <= rows


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_every_experiment_runs_at_the_smoke_budget(experiment, tmp_path, cache_dir, fixture_roots, mano_file):
    from handpose.train import run

    overrides = [f"+experiment={experiment}", "budget=smoke", "logger=csv", *FEW_BATCHES]
    cfg = compose_train(overrides, output_dir=str(tmp_path), cache_dir=cache_dir)
    overrides += _data_overrides(cfg, fixture_roots)
    if cfg.hand_model.source == "mano":
        overrides.append(f"hand_model.path={mano_file}")
    cfg = compose_train(overrides, output_dir=str(tmp_path), cache_dir=cache_dir)
    assert cfg.data.num_samples.train == 48  # the budget scales every experiment, whatever else it sets
    summary = run(cfg)
    assert summary["status"] == "completed"
    assert [r["stage"] for r in summary["stages"]] == list(cfg.stages)
    for row in summary["stages"]:
        assert row["test_epe"] > 0 and Path(row["checkpoint"]).is_file()
    for name in cfg.test_data:  # table1's test-only columns: every stage also tested there
        assert set(summary["extra_tests"][name]["stages"]) == set(cfg.stages)
        assert summary["extra_tests"][name]["protocol"] == "tips"
        assert (tmp_path / cfg.stages[-1] / f"test_results_{name}.json").is_file()


def test_table_rows_use_the_paper_rules_and_budgets_scale_them(tmp_path):
    cpu = compose_train(["+experiment=table3/fc_critic"], output_dir=str(tmp_path))
    paper = compose_train(["+experiment=table3/fc_critic", "budget=paper"], output_dir=str(tmp_path))
    for cfg in (cpu, paper):
        assert cfg.stage.prior.module.scheduler == "none" and cfg.stage.prior.module.lr == 1e-3
        assert cfg.stage.generator.module.lr == 1e-4 and cfg.stage.adversarial.select == "last"
        assert cfg.model.deformation == "fc" and cfg.model.deformation_options.feature_reduce is None
        assert cfg.model.rotation == "6d" and cfg.stage.generator.module.rotation == "6d"
    assert cpu.model.backbone == "resnet18" and cpu.stage.prior.trainer.max_epochs == 20
    assert cpu.hand_model.source == "embedded" and cpu.data.image_size == 64
    assert paper.model.backbone == "resnet50" and paper.stage.adversarial.trainer.max_epochs == 100
    assert paper.hand_model.source == "mano" and paper.data.image_size == 224 and paper.trainer.accelerator == "gpu"
    # the alias is the same as table2 at the paper budget
    alias = compose_train(["+experiment=paper_resnet50"], output_dir=str(tmp_path))
    table2 = compose_train(["+experiment=table2/stages", "budget=paper"], output_dir=str(tmp_path))
    assert alias.stage == table2.stage and alias.model == table2.model and alias.data == table2.data


def test_experiments_combine_as_a_list_and_the_task_names_what_ran(tmp_path):
    import subprocess
    import sys

    assert experiments_from_overrides(["+experiment=[smoke, table3/fc]", "seed=1"]) == ["smoke", "table3/fc"]
    assert experiments_from_overrides(["experiment=table4/single"]) == ["table4/single"]
    cmd = [sys.executable, "-m", "handpose.train", "--cfg", "job", "--resolve"]
    for args, task in ((["+experiment=[smoke,table3/fc]"], "smoke+table3/fc"), (["+experiment=table3/fc", "budget=smoke"], "table3/fc@smoke"),
                       ([], "train")):  # fmt: skip
        proc = subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=120, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert f"task_name: {task}\n" in proc.stdout


def test_rows_that_share_a_stage_reuse_its_checkpoint(tmp_path, cache_dir):
    """Table 3: the FC rows start from the GCN rows' stage I instead of training it again; other settings retrain."""
    from handpose.train import run

    def go(name: str, *extra: str) -> dict:
        cfg = compose_train([f"+experiment={name}", "budget=smoke", *FEW_BATCHES, f"paths.log_dir={tmp_path / 'logs'}", *extra],
                            output_dir=str(tmp_path / name.replace("/", "_") / "_".join(extra)), cache_dir=cache_dir)  # fmt: skip
        return run(cfg)

    gcn = go("table3/gcn")
    fc = go("table3/fc")
    fc_critic = go("table3/fc_critic")
    assert "reused_from" not in gcn["stages"][0]
    assert fc["stages"][0]["reused_from"] == str(Path(gcn["output_dir"]).resolve() / "prior")
    assert fc["stages"][0]["checkpoint"] == gcn["stages"][0]["checkpoint"]
    assert fc["stages"][0]["test_epe"] == gcn["stages"][0]["test_epe"]
    assert "reused_from" not in fc["stages"][1]  # FC stage II is new
    assert [("reused_from" in r) for r in fc_critic["stages"]] == [True, True, False]
    # the reused stage II equals what training it again gives (each stage starts from the run's seed)
    retrained = go("table3/fc", "reuse_stages=false")
    assert retrained["stages"][1]["test_epe"] == pytest.approx(fc["stages"][1]["test_epe"], abs=1e-3)
    other_seed = go("table3/fc", "seed=7")
    assert all("reused_from" not in r for r in other_seed["stages"])


def test_a_finished_stage_keeps_one_weights_only_checkpoint(tmp_path, cache_dir):
    from handpose.train import run

    def go(out: Path, *extra: str) -> dict:
        return run(compose_train(["+experiment=smoke", *extra], output_dir=str(out), cache_dir=cache_dir))

    summary = go(tmp_path / "selected", "stage.generator.select=last", "stages=[prior,generator]")
    for row in summary["stages"]:
        files = sorted(p.name for p in (Path(row["checkpoint"]).parent).iterdir())
        assert files == [Path(row["checkpoint"]).name], files  # nothing twice
        ckpt = torch.load(row["checkpoint"], map_location="cpu", weights_only=True)
        assert "state_dict" in ckpt and "optimizer_states" not in ckpt  # weights only
    kept = go(tmp_path / "all", "keep_checkpoints=all", "stages=[prior]")
    ckpt_dir = Path(kept["stages"][0]["checkpoint"]).parent
    assert sorted(p.name for p in ckpt_dir.iterdir()) == ["best.ckpt", "last.ckpt"]
    assert "optimizer_states" in torch.load(ckpt_dir / "last.ckpt", map_location="cpu", weights_only=True)
    with pytest.raises(ValueError, match="keep_checkpoints"):
        go(tmp_path / "bad", "keep_checkpoints=some")


def test_summary_records_overrides_status_and_failures(tmp_path, cache_dir):
    import subprocess
    import sys

    env = {"HANDPOSE_CACHE": cache_dir, "WANDB_MODE": "disabled", "PATH": "/usr/bin:/bin"}
    ok = subprocess.run([sys.executable, "-m", "handpose.train", "+experiment=smoke", "stages=[prior]", "stage.prior.max_batches=2",
                         f"hydra.run.dir={tmp_path / 'ok'}"], capture_output=True, text=True, env=env, timeout=300)  # fmt: skip
    assert ok.returncode == 0, ok.stderr[-2000:]
    summary = json.loads((tmp_path / "ok" / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["task_name"] == "smoke"
    assert summary["overrides"] == ["+experiment=smoke", "stages=[prior]", "stage.prior.max_batches=2"]
    bad = subprocess.run([sys.executable, "-m", "handpose.train", "+experiment=smoke", "stages=[prior,generator]", "stage.generator.max_batches=2",
                          "stage.generator.module.lr=1e30", f"hydra.run.dir={tmp_path / 'bad'}"], capture_output=True, text=True, env=env,
                         timeout=300)  # fmt: skip
    assert bad.returncode != 0
    summary = json.loads((tmp_path / "bad" / "summary.json").read_text())
    assert summary["status"] == "failed" and "non-finite" in summary["error"]
    assert [r["stage"] for r in summary["stages"]] == ["prior"]  # the finished stage keeps its row and files
    assert Path(summary["stages"][0]["checkpoint"]).is_file() and (tmp_path / "bad" / "error.txt").is_file()
