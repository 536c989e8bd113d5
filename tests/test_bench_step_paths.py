"""``benchmarks/bench_step_paths.py`` at a tiny size: every stage gets the four sides (bf16 and fp32, the paths of
now and of before), the "before" sides really take the old paths, and the JSON holds what the table is computed
from (no timing assertions)."""

from __future__ import annotations

import json

import pytest

from tests.helpers import load_benchmark


def _script():
    return load_benchmark("bench_step_paths")


def test_four_sides_per_stage_and_ratios_from_the_blocks(tmp_path, cache_dir, monkeypatch, capsys):
    monkeypatch.setenv("HANDPOSE_CACHE", cache_dir)
    out = tmp_path / "s.json"
    argv = ["--stages", "adversarial", "--blocks", "2", "--steps", "1", "--json", str(out), "+experiment=smoke"]
    assert _script().main(argv) == 0
    payload = json.loads(out.read_text())
    results = payload["results"]
    assert list(results) == ["adversarial"]  # (stage III: its two optimisers)
    sides = ["bf16-mixed/now", "bf16-mixed/before", "32-true/now", "32-true/before"]
    for r in results.values():
        assert list(r["ms_per_step"]) == sides
        for side in sides:
            blocks = r["blocks_ms"][side]
            assert len(blocks) == 2 and all(t > 0 for t in blocks)  # the warm-up block is not kept
            assert r["ms_per_step"][side] == pytest.approx(sum(blocks) / 2)  # the median of two
        b = r["blocks_ms"]
        ratio = [x / y for x, y in zip(b["bf16-mixed/now"], b["bf16-mixed/before"])]
        assert r["ratios"]["bf16-mixed now/before"] == pytest.approx(sum(ratio) / 2)
        speedup = [x / y for x, y in zip(b["32-true/now"], b["bf16-mixed/now"])]
        assert r["ratios"]["bf16 speed-up over fp32, now"] == pytest.approx(sum(speedup) / 2)
    assert payload["info"]["overrides"] == ["+experiment=smoke"]
    assert capsys.readouterr().out.count("\n| adversarial | ") == 1


def test_the_before_sides_take_the_old_paths():
    """What "before" rebuilds: the multi-tensor Adam under bf16, torch's own fused Adam (not the stages' memory-order
    one) in fp32."""
    import torch

    from handpose.stages.base import _MemoryOrderAdam

    class Loop:
        optimizers = (torch.optim.Adam([torch.nn.Parameter(torch.zeros(2))], lr=1e-3),)

    for precision, fused in (("bf16-mixed", False), ("32-true", True)):
        loop = Loop()
        _script()._before(loop, precision)
        (opt,) = loop.optimizers
        assert bool(opt.defaults["fused"]) is fused and bool(opt.defaults["foreach"]) is not fused
        assert type(opt) is torch.optim.Adam and not isinstance(opt, _MemoryOrderAdam)
        assert opt.param_groups[0]["lr"] == 1e-3


def test_an_unknown_stage_or_precision_is_named():
    for argv in (["--stages", "prior,critic"], ["--precisions", "16-mixed"]):
        with pytest.raises(SystemExit) as exc:
            _script().main(argv)
        assert exc.value.code == 2
