"""``benchmarks/deformation_headroom.py`` on a smoke run: its inputs are what it says, and its prior pass reproduces
the run's own stage-I test EPE."""

from __future__ import annotations

import json
import math

import pytest
from omegaconf import OmegaConf

from tests.helpers import compose_train, load_benchmark


def _script():
    return load_benchmark("deformation_headroom")


def test_headroom_rows_on_a_smoke_run(tmp_path, cache_dir):
    from handpose.train import run

    out = tmp_path / "run"
    cfg = compose_train(["+experiment=smoke", "stages=[prior]", "trainer.precision=32-true"], output_dir=str(out),
                        cache_dir=cache_dir)  # fmt: skip
    run(cfg)
    (out / ".hydra").mkdir(exist_ok=True)
    OmegaConf.save(cfg, out / ".hydra" / "config.yaml")
    result = _script().main([str(out), "--angles", "0,30", "--epochs", "1", "--out", str(tmp_path / "h.json")])
    assert json.loads((tmp_path / "h.json").read_text())["rows"] == result["rows"]
    rows = {r["input"]: r for r in result["rows"]}
    assert list(rows) == ["rotated 0", "rotated 30", "prior"]
    exact, turned, prior = rows["rotated 0"], rows["rotated 30"], rows["prior"]
    # θ = 0 is the model joints themselves: no error against them, the label gap against the annotated keypoints,
    # and the convention applied exactly reaches the annotated keypoints
    assert exact["input_vs_model_joints"] < 1e-4 and exact["exact_convention"] < 1e-4
    # turned by 30°, the exact correction keeps the turn, which costs more on the annotated keypoints (longer arms)
    assert turned["exact_convention"] > turned["input_vs_model_joints"]
    assert math.isclose(turned["convention_cost"], turned["before"] - turned["exact_convention"])
    assert math.isclose(exact["before"], result["label_gap_test_mm"], rel_tol=1e-6)
    # a 30° turn about the wrist moves a joint at distance r by at most 2 r sin(15°) (~ 0.52 r): tens of mm
    assert 5.0 < turned["input_vs_model_joints"] < 0.52 * 120.0
    # the orientation analysis finds exactly the turn that was applied, and turning it back leaves no error
    assert all(abs(a - 30.0) < 1e-3 for a in turned["orientation_deg_p10_p50_p90"])
    assert turned["orientation_over_90deg"] == 0.0 and turned["turned_vs_model_joints"] < 1e-4  # mm (float32 turn)
    assert max(exact["orientation_deg_p10_p50_p90"]) < 1e-3 and exact["turned_vs_model_joints"] < 1e-4
    # the prior pass is the run's own stage I on the same un-augmented test split
    summary = json.loads((out / "summary.json").read_text())
    assert math.isclose(prior["before"], summary["stages"][0]["test_epe"], rel_tol=1e-3)
    assert math.isfinite(prior["exact_convention"])
    for r in result["rows"]:
        assert math.isfinite(r["after"]) and math.isclose(r["gain"], r["before"] - r["after"])
    # the deformation's kind and options can be changed from the command line (YAML values); a malformed one is
    # named before anything runs
    other = _script().main([str(out), "--angles", "0", "--epochs", "1", "--seed", "3", "--option", "node_identity=true",
                            "--option", "hidden=16"])  # fmt: skip
    assert other["deformation"] == "gcn" and other["seed"] == 3 and result["seed"] == 0
    assert other["deformation_options"]["node_identity"] is True and other["deformation_options"]["hidden"] == 16
    assert [r["input"] for r in other["rows"]] == ["rotated 0", "prior"]
    assert math.isclose(other["rows"][0]["before"], exact["before"])  # same inputs, another deformation
    assert _script().main([str(out), "--angles", "", "--epochs", "1", "--deformation", "fc"])["deformation"] == "fc"
    with pytest.raises(SystemExit, match="node_identity=true"):
        _script().main([str(out), "--option", "node_identity"])
    with pytest.raises(SystemExit, match="node_identiy"):  # a misspelt option, named before the prior pass
        _script().main([str(out), "--option", "node_identiy=true"])
