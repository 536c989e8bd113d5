"""The hand-model layer and MANO-file loading: cross-checked against smplx on the same arrays."""

from __future__ import annotations

import pickle
import sys

import numpy as np
import pytest
import scipy.sparse
import torch

from handpose.hand import skeleton
from handpose.hand.hand_model import HandModel
from handpose.hand.mano_io import HandModelFileError, load_mano_file, random_mano_arrays

MANO_PARENTS = [4294967295, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]


def fake_mano_arrays(seed: int = 0, n_verts: int = 778) -> dict:
    """Random arrays in the official MANO layout and units (metres), with a plausible joint layout."""
    return random_mano_arrays(seed, n_verts)


def write_chumpy_pickle(arrays: dict, path) -> None:
    """Write ``arrays`` as the official files do: chumpy ``Ch`` objects and ``shapedirs`` as a chumpy ``Select``."""
    ch = pytest.importorskip("chumpy", reason="writing a real chumpy pickle needs chumpy-fixed (in the dev extra)")
    from chumpy.reordering import Select

    out = dict(arrays)
    for key in ("v_template", "posedirs", "weights", "J"):
        out[key] = ch.Ch(arrays[key])
    flat = ch.Ch(np.concatenate([np.zeros(7), arrays["shapedirs"].ravel()]))  # Select picks a slice of a bigger array
    out["shapedirs"] = Select(a=flat, idxs=np.arange(7, 7 + arrays["shapedirs"].size), preferred_shape=arrays["shapedirs"].shape)
    with open(path, "wb") as fh:
        pickle.dump(out, fh, protocol=2)


@pytest.fixture(scope="module")
def mano_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mano")
    arrays = fake_mano_arrays()
    write_chumpy_pickle(arrays, folder / "MANO_RIGHT.pkl")
    plain = folder / "plain"
    plain.mkdir()
    with open(plain / "MANO_RIGHT.pkl", "wb") as fh:
        pickle.dump(arrays, fh, protocol=2)
    return arrays, folder / "MANO_RIGHT.pkl", plain / "MANO_RIGHT.pkl"


def test_chumpy_pickle_loads_without_chumpy(mano_files, monkeypatch):
    arrays, chumpy_path, _ = mano_files
    # Make chumpy un-importable, as on a stock Python 3.11 / numpy 2 install.
    for name in [m for m in sys.modules if m == "chumpy" or m.startswith("chumpy.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "chumpy", None)
    loaded = load_mano_file(chumpy_path)
    for key in ("v_template", "posedirs", "weights", "shapedirs", "hands_components", "hands_mean", "kintree_table"):
        np.testing.assert_array_equal(np.asarray(loaded[key]), np.asarray(arrays[key]), err_msg=key)
    np.testing.assert_array_equal(loaded["J_regressor"].toarray(), arrays["J_regressor"].toarray())


@pytest.mark.parametrize("use_pca,ncomps,flat", [(True, 6, False), (True, 12, True), (False, 45, False), (False, 45, True)])
def test_layer_equals_smplx(mano_files, use_pca, ncomps, flat):
    smplx = pytest.importorskip("smplx")
    arrays, chumpy_path, plain_path = mano_files
    ours = HandModel(source="mano", path=str(chumpy_path), use_pca=use_pca, num_pca_comps=ncomps, flat_hand_mean=flat)
    # smplx reads its own copy (a plain pickle) with its own loader: an independent path to the same arrays.
    ref = smplx.MANO(str(plain_path), use_pca=use_pca, num_pca_comps=ncomps if use_pca else 45, flat_hand_mean=flat,
                     is_rhand=True, batch_size=8)  # fmt: skip
    g = torch.Generator().manual_seed(1)
    pose = torch.randn(8, ncomps if use_pca else 45, generator=g) * (1.0 if use_pca else 0.4)
    orient = torch.randn(8, 3, generator=g)
    betas = torch.randn(8, 10, generator=g)
    out = ours(orient, pose, betas)
    with torch.no_grad():
        r = ref(global_orient=orient, hand_pose=pose, betas=betas)
    np.testing.assert_allclose(out.vertices.detach().numpy(), r.vertices.numpy() * 1000.0, atol=1e-4)
    np.testing.assert_allclose(out.joints16.detach().numpy(), r.joints[:, :16].numpy() * 1000.0, atol=1e-4)
    # the 21 joints are the 16 MANO joints plus the tip vertices, reordered to the canonical order
    mano21 = torch.cat([out.joints16, out.vertices[:, [744, 320, 443, 554, 671]]], dim=1)
    np.testing.assert_allclose(out.joints.detach().numpy(), mano21[:, list(skeleton.MANO_TO_CANONICAL)].detach().numpy())


def test_rotation_matrix_input_matches_axis_angle(mano_files):
    from smplx.lbs import batch_rodrigues

    _, path, _ = mano_files
    model = HandModel(source="mano", path=str(path), use_pca=True, num_pca_comps=6)
    orient = torch.randn(4, 3)
    pose = torch.randn(4, 6)
    a = model(orient, pose).joints
    b = model(batch_rodrigues(orient), pose).joints
    torch.testing.assert_close(a, b, atol=1e-3, rtol=0)


def test_wrong_path_names_path_and_download(tmp_path):
    missing = tmp_path / "nowhere" / "MANO_RIGHT.pkl"
    with pytest.raises(HandModelFileError, match="does not exist.*mano.is.tue.mpg.de"):
        HandModel(source="mano", path=str(missing))
    with pytest.raises(HandModelFileError, match="hand_model.path"):
        HandModel(source="mano", path=None)


def test_missing_key_is_named(tmp_path):
    arrays = fake_mano_arrays(n_verts=100)
    arrays["f"] = arrays["f"] % 100
    del arrays["posedirs"]
    path = tmp_path / "MANO_RIGHT.pkl"
    with open(path, "wb") as fh:
        pickle.dump(arrays, fh)
    with pytest.raises(HandModelFileError, match=r"missing key\(s\) \['posedirs'\].*135"):
        load_mano_file(path)


def test_wrong_shape_is_named(tmp_path):
    arrays = fake_mano_arrays(n_verts=100)
    arrays["f"] = arrays["f"] % 100
    arrays["weights"] = arrays["weights"][:, :15]
    path = tmp_path / "bad.pkl"
    with open(path, "wb") as fh:
        pickle.dump(arrays, fh)
    with pytest.raises(HandModelFileError, match="'weights' has shape"):
        load_mano_file(path)


def test_corrupt_file_names_path(tmp_path):
    path = tmp_path / "MANO_RIGHT.pkl"
    path.write_bytes(b"not a pickle at all")
    with pytest.raises(HandModelFileError, match="could not read hand model file"):
        load_mano_file(path)


def test_npz_roundtrip(mano_files, tmp_path):
    from handpose.hand.mano_io import save_npz

    arrays, path, _ = mano_files
    save_npz(load_mano_file(path), tmp_path / "m.npz")
    again = load_mano_file(tmp_path / "m.npz")
    np.testing.assert_array_equal(again["shapedirs"], arrays["shapedirs"])
