"""Test-wide settings: no network logging, a private render cache, one thread per op (the CI machine has 2 cores)."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("WANDB_MODE", "disabled")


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
