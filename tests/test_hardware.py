"""Settings chosen for the machine: ``trainer.precision`` is bf16 autocast only where this machine computes bf16
natively, ``data.num_workers`` follows the usable cores."""

from __future__ import annotations

import pytest
import torch

from handpose.bench import common
from handpose.utils import hardware as P


@pytest.mark.parametrize("amx,avx512bf16,expected", [(True, False, "bf16-mixed"), (False, True, "bf16-mixed"),
                                                     (False, False, "32-true")])  # fmt: skip
def test_cpu_choice_follows_the_instruction_set(monkeypatch, amx, avx512bf16, expected):
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512bf16, raising=False)
    assert P.auto_precision("cpu") == expected
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert P.auto_precision("auto") == expected  # no GPU visible: Lightning's "auto" is the CPU


@pytest.mark.parametrize("bf16,expected", [(True, "bf16-mixed"), (False, "32-true")])
def test_gpu_choice_follows_the_device(monkeypatch, bf16, expected):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: bf16)
    assert P.auto_precision("gpu") == expected
    assert P.auto_precision("auto") == expected


def test_other_accelerators_get_full_precision():
    assert P.auto_precision("mps") == "32-true"


def test_default_config_resolves_to_this_machines_choice(tmp_path):
    expected = "bf16-mixed" if P.cpu_has_native_bf16() else "32-true"
    assert common.compose([], output_dir=str(tmp_path)).trainer.precision == expected
    assert common.compose(["trainer.precision=bf16-mixed"], output_dir=str(tmp_path)).trainer.precision == "bf16-mixed"
    # a stage's merged trainer config (the stage's own trainer overrides on top) resolves the same way
    cfg = common.compose([], output_dir=str(tmp_path))
    assert common.precision_of(cfg, "prior") == expected


@pytest.mark.parametrize("cores,expected", [(1, 0), (2, 0), (3, 1), (4, 2), (8, 4), (64, 4)])
def test_workers_follow_the_usable_cores(monkeypatch, cores, expected):
    monkeypatch.setattr(P, "usable_cores", lambda: cores)
    assert P.auto_workers(4) == expected
    assert P.auto_workers("2") == min(expected, 2)  # the resolver's argument arrives as a string


def test_usable_cores_respects_the_affinity(monkeypatch):
    monkeypatch.setattr(P.os, "sched_getaffinity", lambda pid: {0, 3, 5}, raising=False)
    assert P.usable_cores() == 3


def test_default_data_config_resolves_workers_for_this_machine(tmp_path):
    assert common.compose([], output_dir=str(tmp_path)).data.num_workers == P.auto_workers(4)
    assert common.compose(["data.num_workers=3"], output_dir=str(tmp_path)).data.num_workers == 3
