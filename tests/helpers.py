"""Composing the real configs with Hydra's compose API for tests."""

from __future__ import annotations

from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from handpose.utils.config import CONFIG_DIR, compose_run, register_resolvers


def compose_train(overrides: list[str], output_dir: str | None = None, cache_dir: str | None = None) -> DictConfig:
    """``train.yaml`` with ``overrides``. Without ``output_dir``: as composed, Hydra's own config included. With it:
    :func:`handpose.utils.config.compose_run` with that run folder, the run index below it unless an override sets
    ``paths.log_dir`` (never the checkout's ``outputs/``, where the stage index of reuse_stages lives)."""
    if output_dir is not None:
        own_log_dir = any(o.startswith("paths.log_dir=") for o in overrides)
        return compose_run(overrides, output_dir, cache_dir, log_dir=None if own_log_dir else f"{output_dir}/.logs")
    register_resolvers()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose("train", overrides=overrides, return_hydra_config=True)


def random_batch(size: int = 4, image_size: int = 64, seed: int = 0) -> dict:
    """A batch in the sample builder's layout with random images and root-relative joints (all annotated, 3D)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    joints = torch.randn(size, 21, 3, generator=g) * 40.0
    joints = joints - joints[:, :1]
    return {
        "image": torch.randn(size, 3, image_size, image_size, generator=g),
        "joints3d": joints,
        "joints2d": torch.rand(size, 21, 2, generator=g) * image_size,
        "valid3d": torch.ones(size, 21, dtype=torch.bool),
        "valid2d": torch.ones(size, 21, dtype=torch.bool),
        "has3d": torch.ones(size, dtype=torch.bool),
        "M_inv": torch.tensor([[1.0, 0, 0], [0, 1.0, 0]]).expand(size, 2, 3).clone(),
    }


def assert_same_samples(got: list[dict], want: list[dict]) -> None:
    """Sample dicts equal key for key, in the same key order: tensors ``torch.equal`` (bit for bit), the rest ``==``."""
    import torch

    assert len(got) == len(want)
    for k, (a, b) in enumerate(zip(got, want)):
        assert list(a) == list(b), k
        for key, value in a.items():
            same = torch.equal(value, b[key]) if isinstance(value, torch.Tensor) else value == b[key]
            assert same, f"sample {k}: {key}"


def load_benchmark(name: str):
    """The script ``benchmarks/<name>.py`` imported as a module (the scripts are not a package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
