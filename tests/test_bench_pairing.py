"""The step-by-step pairing of the framework and end-to-end benchmarks (:class:`handpose.bench.common.PairedStepTimer`):
the twin's step leaves the run exactly as it trains without it, and the twin — the plain loop the figures compare
with — trains exactly as the run does, so the two sides of a pair do the same work. No timing is asserted."""

from __future__ import annotations

import itertools

import pytest
import torch

from handpose.bench import common
from tests.helpers import compose_train


@pytest.fixture(scope="module")
def smoke(tmp_path_factory, cache_dir):
    out = tmp_path_factory.mktemp("pairing")
    cfg = compose_train(["+experiment=smoke", "trainer.precision=32-true"], str(out), cache_dir)
    loader = common.datamodule(cfg).train_dataloader()
    return cfg, list(itertools.islice(itertools.cycle(loader), 3)), out


def _fit(cfg, stage, batches, root, callback):
    module = common.build_stage(cfg, stage, seed=0)
    trainer = common.make_trainer(cfg, stage, str(root), [callback], 5)
    trainer.fit(module, train_dataloaders=common.block_loader(batches, 5))
    return module


def _state(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


@pytest.mark.parametrize("stage", common.STAGES)
def test_the_twin_changes_nothing_in_the_run_and_trains_as_the_run(smoke, stage):
    cfg, batches, out = smoke
    alone = _state(_fit(cfg, stage, batches, out / f"{stage}-alone", common.StepTimer()))
    timer = common.PairedStepTimer()
    module = _fit(cfg, stage, batches, out / f"{stage}-paired", timer)
    paired, twin = _state(module), _state(timer.loop.module)
    shared = {t.data_ptr() for t in module.state_dict().values()} & {
        t.data_ptr() for t in timer.loop.module.state_dict().values()
    }
    assert not shared  # the twin is a copy, not the run's module
    initial = _state(common.build_stage(cfg, stage, seed=0))
    trained = [k for k, v in paired.items() if v.is_floating_point() and not torch.equal(v, initial[k])]
    assert trained  # (the run did train: the comparisons below are not of untouched weights)
    for k in paired:  # the run: bit for bit as without the twin
        assert torch.equal(alone[k], paired[k]), (stage, k)
    for k in trained:  # the twin: the same five steps on the same batches, so the same work in every pair
        torch.testing.assert_close(twin[k], paired[k], rtol=1e-4, atol=1e-5, msg=lambda m, k=k: f"{stage} {k}: {m}")
    run, plain = timer.pairs_ms(skip=2)
    assert len(run) == len(plain) == 2 and all(t > 0 for t in run + plain)  # 5 starts: 4 ends; 2 warm-up pairs


def test_the_pairing_control_pairs_a_loop_with_its_twin(smoke):
    cfg, batches, _ = smoke
    loop = common.PlainLoop(common.build_stage(cfg, "prior", seed=0), "32-true")
    before = _state(loop.module)
    host, twin = common.paired_plain_block(loop, batches, 5, skip=2)
    assert len(host) == len(twin) == 3 and all(t > 0 for t in host + twin)
    assert any(not torch.equal(before[k], v) for k, v in _state(loop.module).items())  # the host trained
