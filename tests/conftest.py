"""Test-wide settings: no network logging, a private render cache, and under pytest-xdist (``make test`` runs
``-n auto``) the usable cores shared out among the workers, so the workers' compute threads do not oversubscribe them.
"""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("WANDB_MODE", "disabled")


def _worker_threads() -> int | None:
    """Torch threads for one xdist worker (its tests' subprocesses inherit them through ``OMP_NUM_THREADS``)."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0") or 0)
    if workers < 2:
        return None
    from handpose.utils.hardware import usable_cores

    return max(1, usable_cores() // workers)


_THREADS = _worker_threads()
if _THREADS is not None:
    for _name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_name, str(_THREADS))
    import torch

    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


def pytest_collection_modifyitems(config, items):
    """Under ``--dist loadgroup``, keep the tests of a module that share a module-scoped fixture (a trained run, an
    exported model) on one worker, so the fixture is built once rather than once per worker."""
    for item in items:
        defs = getattr(item, "_fixtureinfo", None)
        scopes = {d.scope for ds in (defs.name2fixturedefs.values() if defs else ()) for d in ds}
        if "module" in scopes or "class" in scopes:
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory) -> str:
    """A per-session synthetic-data cache, so tests never depend on (or pollute) the user's cache."""
    path = tmp_path_factory.mktemp("handpose_cache")
    return str(path)


@pytest.fixture(scope="session")
def fixture_roots(tmp_path_factory) -> dict[str, str]:
    """Every real dataset's fixture, written once per session in the dataset's own format: ``{name: root}``."""
    import json
    from pathlib import Path

    import cv2
    import numpy as np

    from tests.fixtures import real_formats

    writers = {
        "stb": real_formats.write_stb,
        "rhd": real_formats.write_rhd,
        "mpii_nzsl": real_formats.write_mpii_nzsl,
        "dexter_object": real_formats.write_dexter_object,
        "egodexter": real_formats.write_egodexter,
    }
    roots = {}
    for name, write in writers.items():
        root = tmp_path_factory.mktemp(name)
        write(root)
        roots[name] = str(root)
    # The CMU fixture's placeholder pictures are tiny; training crops need images that contain the joints.
    for js in Path(roots["mpii_nzsl"]).rglob("*.json"):
        pts = np.asarray(json.loads(js.read_text())["hand_pts"])[:, :2]
        cv2.imwrite(str(js.with_suffix(".jpg")), np.zeros((int(pts[:, 1].max()) + 50, int(pts[:, 0].max()) + 50, 3), np.uint8))
    return roots


@pytest.fixture(scope="session")
def mano_file(tmp_path_factory) -> str:
    """A MANO-format pickle of random arrays (the official file cannot ship), for experiments that need hand_model.path."""
    import pickle

    from tests.test_hand_model import fake_mano_arrays

    path = tmp_path_factory.mktemp("mano") / "MANO_RIGHT.pkl"
    with open(path, "wb") as fh:
        pickle.dump(fake_mano_arrays(), fh, protocol=2)
    return str(path)
