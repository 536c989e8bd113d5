"""``python -m handpose.bench``: every benchmark at ``--quick`` in process (the CPU units, about 75 s on 2 cores, and
the GPU mode's units on the CPU at a tiny size, about 30 s), its JSON schema and its Markdown.

Speeds are never asserted (the numbers depend on the machine and its load); what is checked is that every figure is
a ratio of two sides measured in the run, says how it was measured and how to measure it again, and that the
Markdown lists it with that command.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from handpose.bench import UNITS, report, select_units
from handpose.bench.__main__ import main

#: The GPU mode's code on the CPU at a tiny size (``--gpu --device cpu``; the paper configuration itself would take
#: minutes a step there).
GPU_ON_CPU = [
    "--gpu",
    "--device",
    "cpu",
    "--quick",
    "model.backbone=resnet18",
    "data.image_size=64",
    "data.batch_size=4",
    "data.num_samples={train:48,val:8,test:8}",
    "data.num_workers=0",
]
FIGURE_KEYS = {
    "id",
    "group",
    "title",
    "ratio",
    "a",
    "b",
    "repeats",
    "command",
    "meaning",
    "settings",
    "notes",
    "skipped",
    "repeat_ratios",
    "target_within_spread",
    "target_within_ci",
    "paired",
}


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory, cache_dir):
    out = tmp_path_factory.mktemp("bench")
    rc = main(["--quick", "--out", str(out), "--cache-dir", cache_dir])
    result = json.loads((out / "performance.json").read_text())
    return rc, result, (out / "performance.md").read_text()


@pytest.fixture(scope="module")
def gpu_run_on_cpu(tmp_path_factory, cache_dir):
    out = tmp_path_factory.mktemp("bench-gpu")
    rc = main([*GPU_ON_CPU, "--out", str(out), "--cache-dir", cache_dir])
    return rc, json.loads((out / "performance_gpu.json").read_text())


def _units_made_their_figures(result, units):
    assert set(result["units"]) == {u.id for u in units}
    for unit in units:
        made = result["units"][unit.id]["figures"]
        assert made and all(f == unit.id or f.startswith(unit.id + ".") for f in made), (unit.id, made)
    assert [f["id"] for f in result["figures"]] == [f for u in units for f in result["units"][u.id]["figures"]]


def test_quick_run_measures_every_unit(quick_run):
    rc, result, _ = quick_run
    assert rc == 0, result["errors"]
    assert result["errors"] == []
    assert result["quick"] is True and result["size"] == "quick"
    _units_made_their_figures(result, [u for u in UNITS if not u.gpu])
    ids = [f["id"] for f in result["figures"]]
    assert "framework.prior" in ids and "pieces.hand_model.embedded" in ids and "pieces.hand_model.random_mano" in ids
    # the quick run skips only what it says it skips: the compiled copies, and MediaPipe where it cannot be had
    for fig in result["figures"]:
        if fig["skipped"]:
            assert fig["id"].endswith(".compile") or fig["id"].startswith("inference.mediapipe"), fig


def test_the_gpu_mode_runs_on_the_cpu_at_a_tiny_size(gpu_run_on_cpu):
    rc, result = gpu_run_on_cpu
    assert rc == 0, result["errors"]
    assert result["gpu"] is True and result["errors"] == []
    _units_made_their_figures(result, [u for u in UNITS if u.gpu])
    for fig in result["figures"]:
        _check_figure(fig)
        assert fig["skipped"] is None, fig["skipped"]
        assert "--gpu" in fig["command"] and "model.backbone=resnet18" in fig["command"]


def _check_figure(fig):
    assert FIGURE_KEYS <= set(fig), fig["id"]
    assert fig["command"].startswith("python -m handpose.bench ") and "--only " in fig["command"]
    assert "--quick" in fig["command"]
    if fig["skipped"]:
        assert fig["ratio"] is None and fig["a"] is None and fig["b"] is None
        return
    assert isinstance(fig["ratio"], float) and fig["ratio"] > 0
    for key in ("a", "b"):
        assert {"label", "value", "unit"} <= set(fig[key])
        assert isinstance(fig[key]["value"], float)
    if fig["paired"]:  # the median of the per-step ratios, each pair measured as one
        assert fig["ratio"] == pytest.approx(fig["repeat_ratios"]["median"], rel=1e-4)
    else:
        assert fig["ratio"] == pytest.approx(fig["a"]["value"] / fig["b"]["value"], rel=1e-4)
    assert isinstance(fig["repeats"], int) and fig["repeats"] >= 1
    if "samples" in fig["a"]:
        assert len(fig["a"]["samples"]) == fig["repeats"]
    r = fig["repeat_ratios"]
    if len(fig["a"].get("samples", [])) == len(fig["b"].get("samples", [])) > 0:
        assert r is not None and r["q1"] <= r["median"] <= r["q3"] and r["n"] == len(fig["a"]["samples"])


def test_every_figure_is_a_ratio_with_its_command(quick_run):
    _, result, _ = quick_run
    assert result["figures"]
    for fig in result["figures"]:
        _check_figure(fig)


def test_the_command_selects_the_unit_that_made_the_figure(quick_run):
    _, result, _ = quick_run
    for fig in result["figures"]:
        name = fig["command"].split("--only ", 1)[1].split()[0]
        assert [u.id for u in select_units(UNITS, name)] == [name]
        assert fig["id"] == name or fig["id"].startswith(name + ".")


def test_markdown_lists_every_figure_with_its_command(quick_run):
    _, result, md = quick_run
    assert md.index("Quick smoke numbers, not the benchmark") < md.index(report.GENERATED)
    for fig in result["figures"]:
        assert f"`{fig['id']}`" in md
        assert f"command: `{fig['command']}`" in md
    mp_figures = [f for f in result["figures"] if f["id"].startswith("inference.mediapipe")]
    assert mp_figures, "inference.mediapipe made no figure, not even a skipped one"
    for fig in mp_figures:  # measured, or skipped with the reason (no mediapipe / no model files)
        assert fig["ratio"] is not None or fig["skipped"].startswith("skipped: ")
    assert "Not run: no GPU was available" in md


def test_report_keeps_the_hand_written_intro(tmp_path, quick_run):
    _, result, _ = quick_run
    (tmp_path / "performance.json").write_text(json.dumps(result))
    page = tmp_path / "performance.md"
    page.write_text(report.render(result, intro="# Mine\n\nA hand-written introduction."))
    page.write_text(page.read_text().replace("A hand-written", "An edited hand-written"))
    assert main(["--report", str(tmp_path / "performance.json")]) == 0
    text = page.read_text()
    assert "An edited hand-written introduction." in text
    assert text.count(report.GENERATED) == 1 and text.count(report.BANNER_START) == 1


def test_only_rejects_unknown_names_and_matches_prefixes():
    assert [u.id for u in select_units(UNITS, "data.wait")] == [
        "data.wait.prior",
        "data.wait.generator",
        "data.wait.adversarial",
    ]
    assert [u.id for u in select_units(UNITS, "pieces.gcn.train_vs_pyg")] == ["pieces.gcn"]
    assert {u.id.split(".")[0] for u in select_units(UNITS, None)} >= {
        "framework",
        "precision",
        "data",
        "end_to_end",
        "limit",
        "pieces",
        "inference",
        "memory",
    }
    with pytest.raises(ValueError, match="matches no benchmark"):
        select_units(UNITS, "framework,nonsense")
    assert main(["--only", "nonsense"]) == 2


def test_the_three_sizes_pick_their_value_and_name_their_flag_in_the_command():
    from handpose.bench.core import Context

    for size, flag in (("quick", "--quick"), ("standard", None), ("full", "--full")):
        ctx = Context(size=size, extra_overrides=["seed=1"])
        assert ctx.pick("q", "s", "f") == size[0]
        assert ctx.quick == (size == "quick")
        command = ctx.command("framework.prior")
        assert command.endswith("--only framework.prior" + (f" {flag}" if flag else "") + " seed=1")
    with pytest.raises(ValueError, match="benchmark size 'huge'"):
        Context(size="huge")
    with pytest.raises(SystemExit) as exit_:  # argparse: the two flags exclude each other
        main(["--quick", "--full", "--list"])
    assert exit_.value.code == 2


def test_a_result_keeps_its_size_and_an_old_one_reads_as_full(tmp_path):
    from handpose.bench.__main__ import _merge, _parser, _size
    from handpose.bench.core import run_size

    # --docs measures at the full size unless --quick: the page only ever holds full-size (or quick) figures
    assert [_size(_parser().parse_args(a)) for a in ([], ["--docs"], ["--quick", "--docs"], ["--full"])] == [
        "standard",
        "full",
        "quick",
        "full",
    ]

    assert run_size({"quick": True}) == "quick" and run_size({"quick": False}) == "full"
    assert run_size({"quick": False, "size": "standard"}) == "standard"
    full = {"quick": False, "overrides": [], "units": {"limit": {}}, "figures": [{"id": "limit.x"}]}
    standard = {**full, "size": "standard", "figures": [{"id": "limit.y"}]}
    # a standard-size rerun never replaces figures of a full run in place: the page shows one size
    assert _merge(full, standard, ["limit"]) is standard
    assert "Standard-size numbers" in report.banner(standard)
    assert "Standard-size numbers" not in report.banner({**full, "machine": {}})


def test_repeat_ratios_pair_the_sides_by_repeat():
    from handpose.bench.core import Context, figure, side

    a = side("a", 4.0, "ms", [2.0, 4.0, 6.0, 9.0])
    b = side("b", 2.0, "ms", [1.0, 2.0, 2.0, 3.0])
    fig = figure(Context(), "framework.prior", "t", a, b, 4, "a / b", target=("<=", 2.5))
    # per repeat 2, 2, 3, 3: quartiles (inclusive) 2 and 3, median 2.5; the ratio itself stays median(a) / median(b)
    assert fig["repeat_ratios"] == {"median": 2.5, "q1": 2.0, "q3": 3.0, "n": 4, "ci_low": None, "ci_high": None}
    assert fig["ratio"] == pytest.approx(2.0) and fig["meets_target"] is True
    assert fig["target_within_spread"] is True
    assert "undecided" in report._target(fig)
    tight = figure(Context(), "framework.prior", "t", a, b, 4, "a / b", target=("<=", 3.5))
    assert tight["target_within_spread"] is False and "undecided" not in report._target(tight)
    unpaired = figure(Context(), "framework.prior", "t", a, side("b", 2.0, "ms", [1.0, 2.0]), 4, "a / b")
    assert unpaired["repeat_ratios"] is None and unpaired["target_within_spread"] is None


def test_the_median_interval_is_the_sign_test_interval():
    """Against the binomial distribution itself (scipy): the interval [x_(k), x_(n-k+1)] with the largest k whose
    two tails together hold at most 5 %."""
    from scipy.stats import binom

    from handpose.bench.core import median_interval

    assert median_interval([3.0, 1.0, 2.0, 5.0, 4.0]) == (None, None)  # 2 / 2^5 > 5 %: no 95 % interval
    assert median_interval([6.0, 1.0, 3.0, 2.0, 5.0, 4.0]) == (1.0, 6.0)
    for n in (6, 9, 20, 33, 66, 100):
        values = [float(v) for v in np.random.default_rng(n).permutation(n)]  # x_(i) = i - 1
        k = max(j for j in range(1, n // 2 + 1) if 2 * binom.cdf(j - 1, n, 0.5) <= 0.05)
        assert median_interval(values) == (k - 1.0, n - k + 0.0), n


def test_a_paired_figure_is_the_median_of_its_pairs_and_decided_by_its_interval():
    from handpose.bench.core import Context, figure, side

    b_ms = [100.0 + 10 * (i % 5) for i in range(40)]  # the host's speed drifting
    a_ms = [x * (0.94 if i % 2 else 0.96) for i, x in enumerate(b_ms)]  # every pair: 0.94 or 0.96
    a, b = side("a", float(np.median(a_ms)), "ms", a_ms), side("b", float(np.median(b_ms)), "ms", b_ms)
    fig = figure(Context(), "framework.prior", "t", a, b, 40, "a / b", target=("<=", 0.955), paired=True)
    assert fig["paired"] is True and fig["ratio"] == pytest.approx(0.95)  # the pairs' median, not a ratio of medians
    assert fig["repeat_ratios"]["ci_low"] == pytest.approx(0.94) and fig["repeat_ratios"]["ci_high"] == pytest.approx(0.96)
    assert fig["target_within_spread"] is True and fig["target_within_ci"] is True
    assert "undecided: the 95 % interval of the per-step ratios' median, 0.94–0.96" in report._target(fig)
    clear = figure(Context(), "framework.prior", "t", a, b, 40, "a / b", target=("<=", 0.97), paired=True)
    assert clear["meets_target"] is True and clear["target_within_ci"] is False
    assert report._target(clear).startswith("≤ 0.97: met (the 95 % interval")
    with pytest.raises(ValueError, match="paired=True"):
        figure(Context(), "framework.prior", "t", a, side("b", 1.0, "ms", [1.0]), 40, "a / b", paired=True)


def test_compile_is_measured_only_at_the_full_size():
    from handpose.bench.core import Context
    from handpose.bench.precision import compile_skipped

    assert compile_skipped(Context(size="full")) is None
    for size in ("quick", "standard"):
        note = compile_skipped(Context(size=size))
        assert note.startswith("skipped ") and "--full measures it" in note


@pytest.mark.parametrize("configured", ["readout", "6d"])
def test_the_rotation_figure_puts_the_readout_copy_on_side_a(configured):
    from handpose.bench.precision import comparisons, variants

    copies = variants("32-true", configured)
    other = copies["other_rotation"]
    assert other["rotation"] == ("6d" if configured == "readout" else "readout")
    # every other setting of that copy is the base copy's
    assert {**other, "rotation": None} == copies["base"]
    assert all(v["rotation"] is None for name, v in copies.items() if name != "other_rotation")
    figures = {suffix: (a, b) for suffix, _, a, b, _ in comparisons("32-true", configured)}
    a, b = figures["readout_rotation"]
    rotation_of = {name: copies[name]["rotation"] or configured for name in (a, b)}
    assert rotation_of == {a: "readout", b: "6d"}


def test_torchvision_pipeline_reproduces_the_builder_geometry():
    """The comparison in data.pipeline is fair only if both pipelines place the same crop: with the same draws the
    joints agree to rounding, for right and (mirrored) left hands."""
    from handpose.bench.data import TorchvisionPipeline
    from handpose.data.record import HandRecord
    from handpose.data.sample import AugmentConfig, SampleBuilder

    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (128, 128, 3), dtype=np.uint8)
    K = np.array([[200.0, 0, 62.0], [0, 200.0, 66.0], [0, 0, 1]], dtype=np.float32)
    joints3d = (rng.normal(0, 30, (21, 3)) + [0, 0, 500]).astype(np.float32)
    joints2d = (joints3d[:, :2] / joints3d[:, 2:] * 200.0 + [62.0, 66.0]).astype(np.float32)
    builder = SampleBuilder(64, 1.4, AugmentConfig(color_jitter=(0.3, 0.3, 0.3, 0.03), blur_prob=0.5))
    tv = TorchvisionPipeline(builder)
    for is_left in (False, True):
        record = HandRecord("x.jpg", joints2d, joints3d, np.ones(21, bool), np.ones(21, bool), K, is_left)
        for seed in range(4):
            a = builder(record, image, np.random.default_rng(seed))
            b = tv(record, image, np.random.default_rng(seed))
            assert b["image"].shape == a["image"].shape == (3, 64, 64)
            assert torch.allclose(a["joints2d"], b["joints2d"], atol=1e-3)
            assert torch.allclose(a["joints3d"], b["joints3d"], atol=1e-3)


# ---------------------------------------------------------------------------------------------------------------
# The MediaPipe bundle, assembled from the model files of the mediapipe 0.10.21 wheel (no download here: a wheel-
# shaped zip with stand-in bytes whose hashes the test pins in place of the real ones)
# ---------------------------------------------------------------------------------------------------------------


def _fake_models(monkeypatch):
    import hashlib

    from handpose.bench import inference

    models = {member: f"model bytes of {member}".encode() for member, _, _ in inference.MEDIAPIPE_MODELS}
    pinned = tuple((m, name, hashlib.sha256(models[m]).hexdigest()) for m, name, _ in inference.MEDIAPIPE_MODELS)
    monkeypatch.setattr(inference, "MEDIAPIPE_MODELS", pinned)
    return inference, models


def test_bundle_from_a_wheel_has_the_task_member_names(tmp_path, monkeypatch):
    import zipfile

    inference, models = _fake_models(monkeypatch)
    monkeypatch.delenv(inference.MEDIAPIPE_TASK_ENV, raising=False)
    wheel = tmp_path / "mediapipe-0.10.21-cp311-cp311-manylinux_2_28_x86_64.whl"
    with zipfile.ZipFile(wheel, "w") as zf:
        zf.writestr("mediapipe/__init__.py", "")
        for member, data in models.items():
            zf.writestr(member, data)
    monkeypatch.setattr(inference, "download_model_wheel", lambda dest: wheel)
    bundle, source = inference.mediapipe_bundle(tmp_path / "cache")
    assert bundle == tmp_path / "cache" / "mediapipe" / "hand_landmarker.task"
    assert wheel.name in source
    with zipfile.ZipFile(bundle) as zf:
        assert sorted(zf.namelist()) == ["hand_detector.tflite", "hand_landmarks_detector.tflite"]
        palm, landmarks = (m for m, _, _ in inference.MEDIAPIPE_MODELS)
        assert zf.read("hand_detector.tflite") == models[palm]
        assert zf.read("hand_landmarks_detector.tflite") == models[landmarks]
    # a second run takes the cached bundle and downloads nothing
    monkeypatch.setattr(inference, "download_model_wheel", lambda dest: pytest.fail("downloaded again"))
    assert inference.mediapipe_bundle(tmp_path / "cache")[0] == bundle


def test_bundle_refuses_a_model_with_another_hash_and_writes_nothing(tmp_path, monkeypatch):
    inference, models = _fake_models(monkeypatch)
    palm = next(iter(models))
    with pytest.raises(inference.BundleUnavailable, match=r"palm_detection_full.tflite in the-wheel has sha256"):
        inference.assemble_bundle({**models, palm: b"other"}, tmp_path / "hand_landmarker.task", "the-wheel")
    with pytest.raises(inference.BundleUnavailable, match=r"the-wheel has no .*hand_landmark_full.tflite"):
        inference.assemble_bundle({palm: models[palm]}, tmp_path / "hand_landmarker.task", "the-wheel")
    assert list(tmp_path.iterdir()) == []


def test_bundle_from_the_environment_variable(tmp_path, monkeypatch):
    from handpose.bench import inference

    monkeypatch.setenv(inference.MEDIAPIPE_TASK_ENV, str(tmp_path / "missing.task"))
    with pytest.raises(inference.BundleUnavailable, match=r"HANDPOSE_MEDIAPIPE_TASK=.*missing.task is not a file"):
        inference.mediapipe_bundle(tmp_path / "cache")
    own = tmp_path / "hand_landmarker.task"
    own.write_bytes(b"zip")
    monkeypatch.setenv(inference.MEDIAPIPE_TASK_ENV, str(own))
    assert inference.mediapipe_bundle(tmp_path / "cache") == (own, "$HANDPOSE_MEDIAPIPE_TASK")
