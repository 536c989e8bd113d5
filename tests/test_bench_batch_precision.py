"""``benchmarks/bench_batch_precision.py`` at a tiny size: every batch size gets both precisions, timed on the same
batches, and the JSON holds what the table is computed from (no timing assertions)."""

from __future__ import annotations

import json

import pytest

from tests.helpers import load_benchmark


def _script():
    return load_benchmark("bench_batch_precision")


def test_both_precisions_at_every_batch_size(tmp_path, cache_dir, monkeypatch, capsys):
    monkeypatch.setenv("HANDPOSE_CACHE", cache_dir)
    out = tmp_path / "b.json"
    assert _script().main(["--batches", "2,4", "--blocks", "2", "--steps", "1", "--json", str(out), "+experiment=smoke"]) == 0
    payload = json.loads(out.read_text())
    results = payload["results"]
    assert sorted(results) == ["32-true@2", "32-true@4", "bf16-mixed@2", "bf16-mixed@4"]
    for key, r in results.items():
        precision, batch = key.split("@")
        assert (r["precision"], r["batch"]) == (precision, int(batch))
        assert len(r["blocks_ms"]) == 2 and all(t > 0 for t in r["blocks_ms"])  # the warm-up block is not kept
        assert r["ms_per_step"] == pytest.approx(sum(r["blocks_ms"]) / 2)  # the median of two
        assert r["img_per_s"] == pytest.approx(r["batch"] * 1e3 / r["ms_per_step"])
    assert payload["info"]["overrides"] == ["+experiment=smoke"] and isinstance(payload["info"]["native_bf16"], bool)
    table = capsys.readouterr().out
    rows = [line for line in table.splitlines() if line.startswith("| 4 | bf16-mixed |")]
    assert len(rows) == 1 and rows[0].endswith("| – |")  # no batch 32 here: its column is "–"


def test_a_bad_batch_list_is_named():
    with pytest.raises(SystemExit) as exc:
        _script().main(["--batches", "32,x"])
    assert exc.value.code == 2
