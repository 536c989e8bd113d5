"""``python -m handpose.bench``: the project's performance figures, each a ratio measured side by side in one run.

Groups (one module each): :mod:`~handpose.bench.framework` (Lightning vs a plain loop), :mod:`~handpose.bench.precision`
(bf16/fp32, channels-last, ``torch.compile``, with EPE), :mod:`~handpose.bench.data` (sample pipeline vs
torchvision v2, loader workers, data wait), :mod:`~handpose.bench.end_to_end` (``handpose.train.run`` vs the plain
loop), :mod:`~handpose.bench.limit` (encoder GFLOP/s vs dense-kernel peaks), :mod:`~handpose.bench.pieces` (GCN vs PyG,
hand model vs smplx, critic vs generator, renderer), :mod:`~handpose.bench.inference` (PyTorch vs ONNX Runtime vs
MediaPipe), :mod:`~handpose.bench.memory` (peak RSS, checkpoint sizes) and :mod:`~handpose.bench.gpu` (the paper
configuration on one GPU, ``--gpu``). :mod:`~handpose.bench.core` has the timing and the figure record,
:mod:`~handpose.bench.report` the Markdown. ``docs/performance.md`` describes the figures and shows the last run.
"""

from __future__ import annotations

from handpose.bench.core import Unit


def _units() -> list[Unit]:
    from handpose.bench import data, end_to_end, framework, gpu, inference, limit, memory, pieces, precision

    return [
        *framework.UNITS,
        *precision.UNITS,
        *data.UNITS,
        *end_to_end.UNITS,
        *limit.UNITS,
        *pieces.UNITS,
        *inference.UNITS,
        *memory.UNITS,
        *gpu.UNITS,
    ]


UNITS: list[Unit] = _units()


def select_units(units: list[Unit], only: str | None) -> list[Unit]:
    """The units ``--only`` names: each comma-separated name is a group (``framework``), a unit
    (``framework.prior``), a prefix of units (``data.wait``) or a figure id of a unit (``pieces.gcn.train_vs_pyg``
    selects ``pieces.gcn``). Raises ValueError for a name that matches nothing."""
    if not only:
        return list(units)
    chosen: list[Unit] = []
    for name in (n.strip() for n in only.split(",")):
        if not name:
            continue
        hits = [u for u in units if u.id == name or u.id.startswith(name + ".") or name.startswith(u.id + ".")]
        if not hits:
            known = ", ".join(sorted({u.id.split(".")[0] for u in units} | {u.id for u in units}))
            raise ValueError(f"--only {name!r} matches no benchmark; choose from: {known}")
        chosen += [u for u in hits if u not in chosen]
    return [u for u in units if u in chosen]


__all__ = ["UNITS", "Unit", "select_units"]
