"""Loading MANO-format hand models: the official ``MANO_RIGHT.pkl``/``MANO_LEFT.pkl``, a plain ``.npz``, or the
embedded procedural model — all to one dict of plain numpy arrays.

The official files are Python-2 pickles whose arrays are chumpy objects (``chumpy.ch.Ch`` holding ``x``;
``shapedirs`` is a ``chumpy.reordering.Select`` whose value is ``a.r.ravel()[idxs]`` reshaped to
``preferred_shape``). chumpy does not import on Python 3.11 / numpy 2, so the unpickler below maps every chumpy class
to a stub and evaluates the few operations that occur in MANO files. The MANO files are licensed: never commit them.
"""

from __future__ import annotations

import io
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from handpose.errors import HandposeError
from handpose.utils.io import atomic_save

#: Keys every MANO-format model must provide, with their expected shapes (V = vertex count, free). The official
#: ``MANO_RIGHT.pkl`` / ``MANO_LEFT.pkl`` hold all of them.
REQUIRED_KEYS: dict[str, str] = {
    "v_template": "(V, 3) rest vertices, metres",
    "f": "(F, 3) triangle indices",
    "J_regressor": "(16, V) joint regressor (dense or scipy sparse)",
    "weights": "(V, 16) skinning weights",
    "kintree_table": "(2, 16) kinematic tree, row 0 = parents",
    "shapedirs": "(V, 3, 10) shape blend shapes",
    "posedirs": "(V, 3, 135) pose corrective blend shapes",
    "hands_components": "(45, 45) pose PCA basis (rows)",
    "hands_mean": "(45,) mean pose, axis-angle",
}


class HandModelFileError(HandposeError, ValueError):
    """A hand-model file is missing, unreadable or lacks a required key."""


class _ChumpyStub:
    """Stands in for every chumpy class while unpickling; keeps the pickled state for evaluation."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._state: dict[str, Any] = {}

    def __setstate__(self, state: Any) -> None:
        self._state = state if isinstance(state, dict) else {"_raw": state}


class _ChumpyFreeUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if module == "chumpy" or module.startswith("chumpy."):
            return type(f"{module}.{name}", (_ChumpyStub,), {"_chumpy_class": name})
        return super().find_class(module, name)


def _evaluate(obj: Any, key: str) -> Any:
    """Turn a stubbed chumpy object into a numpy array (Ch, Select, Reshape; anything else is an error)."""
    if not isinstance(obj, _ChumpyStub):
        return obj
    cls, st = obj._chumpy_class, obj._state  # type: ignore[attr-defined]
    if cls == "Ch" and "x" in st:
        return np.asarray(st["x"])
    if cls == "Select":
        value = np.asarray(_evaluate(st["a"], key)).ravel()[np.asarray(st["idxs"])]
        shape = st.get("preferred_shape")
        return value.reshape(shape) if shape is not None else value
    if cls == "Reshape":
        return np.asarray(_evaluate(st["a"], key)).reshape(st["newshape"])
    if cls == "Transpose":
        return np.asarray(_evaluate(st["a"], key)).transpose(st.get("axes"))
    raise HandModelFileError(
        f"key {key!r} is a chumpy {cls} object, which this loader cannot evaluate without chumpy; "
        "convert the file once with `python -m handpose.hand.convert_mano IN.pkl OUT.npz` on a machine with chumpy"
    )


def _to_array(value: Any) -> Any:
    if hasattr(value, "toarray"):  # scipy sparse
        return value
    return np.asarray(value)


def load_mano_file(path: str | os.PathLike) -> dict[str, Any]:
    """Read a MANO-format model from ``.pkl`` (official, chumpy or plain) or ``.npz``; validate keys and shapes.

    Returns a dict with at least :data:`REQUIRED_KEYS`; arrays are numpy (``J_regressor`` may stay scipy-sparse).
    Raises :class:`HandModelFileError` naming the path and the missing/broken key.
    """
    path = Path(path).expanduser()
    if path.is_dir():
        candidates = [path / "MANO_RIGHT.pkl", path / "mano" / "MANO_RIGHT.pkl"]
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            raise HandModelFileError(
                f"hand model folder {str(path)!r} holds no MANO_RIGHT.pkl (looked at {[str(c) for c in candidates]}); "
                "download the MANO model from https://mano.is.tue.mpg.de and point hand_model.path at MANO_RIGHT.pkl"
            )
        path = found
    if not path.is_file():
        raise HandModelFileError(
            f"hand model file {str(path)!r} does not exist; download MANO from https://mano.is.tue.mpg.de (free "
            "registration, licence applies), unpack it and set hand_model.path=/path/to/mano_v1_2/models/MANO_RIGHT.pkl, "
            "or use the embedded model (hand_model=embedded)"
        )
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as npz:
                data: dict[str, Any] = {k: npz[k] for k in npz.files}
        else:
            with open(path, "rb") as fh:
                raw = _ChumpyFreeUnpickler(io.BytesIO(fh.read()), encoding="latin1").load()
            if not isinstance(raw, dict):
                raise HandModelFileError(f"{str(path)!r}: expected a pickled dict of MANO arrays, got {type(raw).__name__}")
            data = {k: _to_array(_evaluate(v, k)) for k, v in raw.items()}
    except HandModelFileError:
        raise
    except Exception as exc:  # corrupt file, wrong format: say which file and what was expected
        raise HandModelFileError(
            f"could not read hand model file {str(path)!r} ({type(exc).__name__}: {exc}): it looks truncated or "
            "corrupt, or is not a MANO model. Expected the official MANO_RIGHT.pkl / MANO_LEFT.pkl or an .npz with "
            f"the keys {', '.join(REQUIRED_KEYS)}. {_FIX}"
        ) from exc
    validate_arrays(data, source=repr(str(path)))
    return data


#: What to do about a broken or incomplete model file (the config keys are those of conf/hand_model/*.yaml).
_FIX = (
    "Download the model again from https://mano.is.tue.mpg.de (mano_v1_2/models/MANO_RIGHT.pkl) and point "
    "hand_model.path at it (a converted .npz: convert it again with `python -m handpose.hand.convert_mano IN.pkl "
    "OUT.npz`), or use the embedded model (hand_model=embedded)"
)


def validate_arrays(data: dict[str, Any], source: str) -> None:
    """Check keys and mutually consistent shapes of a MANO-format dict; raise naming ``source`` and the key."""
    missing = [k for k in REQUIRED_KEYS if k not in data]
    if missing:
        expected = "; ".join(f"{k}: {REQUIRED_KEYS[k]}" for k in missing)
        found = sorted(str(k) for k in data)
        raise HandModelFileError(
            f"{source}: missing key(s) {missing} — a MANO-format model needs {expected}. The file has {found}: it "
            f"is not a complete MANO model (the official MANO_RIGHT.pkl has every key). {_FIX}"
        )
    shapes = {}
    for key in REQUIRED_KEYS:
        shape = getattr(data[key], "shape", None)
        if shape is None:
            shape = np.shape(data[key]) if isinstance(data[key], (list, tuple, int, float)) else None
        if shape is None:
            raise HandModelFileError(f"{source}: key {key!r} is a {type(data[key]).__name__}, expected an array "
                                     f"{REQUIRED_KEYS[key]}. {_FIX}")  # fmt: skip
        shapes[key] = tuple(shape)
    v = shapes["v_template"]
    if len(v) != 2 or v[1] != 3 or v[0] == 0:
        raise HandModelFileError(f"{source}: key 'v_template' must be (V, 3) with V > 0, got {v}. {_FIX}")
    n_verts = v[0]
    expect = {
        "weights": (n_verts, 16),
        "shapedirs": (n_verts, 3, None),
        "posedirs": (n_verts, 3, 135),
        "kintree_table": (2, 16),
        "hands_components": (None, 45),
        "hands_mean": (45,),
        "J_regressor": (16, n_verts),
    }
    for key, shape in expect.items():
        got = shapes[key]
        if len(got) != len(shape) or any(s is not None and s != g for s, g in zip(shape, got)):
            raise HandModelFileError(f"{source}: key {key!r} has shape {got}, expected {shape} (None = any): "
                                     f"{REQUIRED_KEYS[key]}. {_FIX}")  # fmt: skip
    faces = np.asarray(data["f"])
    if (faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0 or faces.dtype.kind not in "iu"
            or faces.max() >= n_verts or faces.min() < 0):  # fmt: skip
        raise HandModelFileError(f"{source}: key 'f' must be a non-empty (F, 3) integer array of indices into "
                                 f"{n_verts} vertices, got shape {faces.shape} dtype {faces.dtype}. {_FIX}")
    parents = np.asarray(data["kintree_table"])[0, 1:]
    if not np.issubdtype(parents.dtype, np.number) or not ((parents >= 0) & (parents < np.arange(1, 16))).all():
        raise HandModelFileError(f"{source}: key 'kintree_table' row 0 must give each joint 1..15 a parent with a "
                                 f"smaller index, got {parents.tolist()}. {_FIX}")  # fmt: skip
    for key in ("v_template", "weights", "shapedirs", "posedirs", "hands_components", "hands_mean"):
        arr = np.asarray(data[key])
        if not np.issubdtype(arr.dtype, np.number) or not np.isfinite(arr).all():
            raise HandModelFileError(f"{source}: key {key!r} must hold finite numbers, got dtype {arr.dtype}"
                                     f"{'' if not np.issubdtype(arr.dtype, np.number) else ' with NaN/Inf'}. {_FIX}")


def save_npz(data: dict[str, Any], path: str | os.PathLike) -> None:
    """Write a MANO-format dict as a chumpy-free ``.npz`` (sparse regressor densified), atomically: an interrupted
    conversion never leaves a cut file under ``path``. ``.npz`` is appended when ``path`` lacks it (as numpy does)."""
    arrays = {k: (v.toarray() if hasattr(v, "toarray") else np.asarray(v)) for k, v in data.items()}
    arrays = {k: v for k, v in arrays.items() if v.dtype != object}
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    atomic_save(path, lambda fh: np.savez_compressed(fh, **arrays))


def random_mano_arrays(seed: int = 0, n_verts: int = 778) -> dict[str, Any]:
    """Random arrays in the official MANO pickle's layout and units (metres), with a plausible joint layout: a
    stand-in for the licensed file in tests and benchmarks (the official file cannot ship)."""
    import scipy.sparse

    from handpose.hand.embedded import MANO_PARENTS

    rng = np.random.default_rng(seed)
    joints = rng.normal(0, 0.04, (16, 3))
    owner = rng.integers(0, 16, n_verts)  # vertices scattered around the joints
    v = joints[owner] + rng.normal(0, 0.008, (n_verts, 3))
    reg = np.zeros((16, n_verts))
    for j in range(16):
        idx = np.flatnonzero(owner == j)
        reg[j, idx] = rng.uniform(0.5, 1.5, len(idx))
        reg[j] /= reg[j].sum()
    weights = rng.uniform(0, 1, (n_verts, 16)) ** 4
    weights[np.arange(n_verts), owner] += 2.0
    weights /= weights.sum(1, keepdims=True)
    q, _ = np.linalg.qr(rng.normal(size=(45, 45)))
    parents = [4294967295 if p < 0 else p for p in MANO_PARENTS]  # the official file's uint32 "no parent"
    return {
        "v_template": v,
        "f": rng.integers(0, n_verts, (1538, 3)).astype(np.uint32),
        "J_regressor": scipy.sparse.csc_matrix(reg),
        "weights": weights,
        "kintree_table": np.array([parents, list(range(16))], dtype=np.int64),
        "shapedirs": rng.normal(0, 0.002, (n_verts, 3, 10)),
        "posedirs": rng.normal(0, 0.001, (n_verts, 3, 135)),
        "hands_components": q.T,
        "hands_mean": rng.normal(0, 0.2, 45),
        "hands_coeffs": rng.normal(0, 1, (20, 45)),
        "J": joints,
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }
