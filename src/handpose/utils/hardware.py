"""Settings chosen for the machine: the training precision (``trainer.precision``) and the data-loader workers
(``data.num_workers``).

**Precision.** The precision this machine runs fastest without losing accuracy.

bf16 autocast pays off only where the hardware computes in bf16 natively: on CPUs with AMX or AVX-512 BF16 (Intel
Sapphire Rapids and later, AMD Zen 4 and later) a step of the default model took 0.71x the fp32 time (a 2-core Xeon
with AMX; EPE after the same 200 steps 47.3 vs 48.1 mm) and 0.85x on a 2-vCPU AMD EPYC with AVX-512 BF16 (Zen 5;
46.29 vs 46.38 mm; larger batches gain more there: benchmarks/bench_batch_precision.py), while on a CPU with AVX2
only (most laptops, many cloud VMs) oneDNN has no bf16 kernels and autocast falls back to emulation: on a 2-vCPU AMD EPYC with AVX2, side by side,
the default's ResNet-18 training step (batch 32, 64 px, channels-last) took 3428 ms in bf16 against 304 ms in fp32,
and a 2048×2048 matmul ran at 0.30 against 183 GFLOP/s. On a GPU, bf16 needs compute capability 8.0 or newer
(``torch.cuda.is_bf16_supported``).

``${handpose_precision:ACCELERATOR}`` (the trainer configs' ``precision``) resolves to ``bf16-mixed`` where bf16 is
native on that accelerator and to ``32-true`` elsewhere; any Lightning precision given explicitly
(``trainer.precision=bf16-mixed``) is used as it is.

**Data-loader workers.** ``${handpose_workers:MAX}`` (``data.num_workers``) is 0 — load in the training process —
on a machine where this process may use at most 2 cores, else ``min(MAX, cores // 2)``. Worker processes are worth
their cost only where cores are left over: on 2 cores they take CPU time from the two compute threads, and the
default run's stage I trained, side by side with an in-memory plain loop (``python -m handpose.bench --only
end_to_end.prior data.num_workers=W``, 2-vCPU AMD EPYC, fp32), at 0.919x the plain loop's images/s with 0 workers,
0.880x with 1 and 0.859x with 2 (92.3, 84.7 and 87.1 img/s). The rule above 2 cores is not measured here; set
``data.num_workers`` to choose.
"""

from __future__ import annotations

import os
from typing import Any

import torch

#: What the precision resolves to where bf16 is native, and elsewhere.
NATIVE, FALLBACK = "bf16-mixed", "32-true"


def cpu_has_native_bf16() -> bool:
    """True when this CPU has AMX tiles or AVX-512 BF16 instructions (oneDNN's native bf16 kernels)."""
    cpu = getattr(torch, "cpu", None)
    checks = [getattr(cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    checks = [c for c in checks if c is not None]
    if checks:
        return any(bool(c()) for c in checks)
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())  # older torch: oneDNN's own check


def autocast_dtype(precision: str) -> torch.dtype | None:
    """The ``torch.autocast`` dtype of a Lightning ``precision`` (``bf16-*``: bfloat16, ``16-*``: float16; None for
    anything else: full precision)."""
    p = str(precision)
    return torch.bfloat16 if p.startswith("bf16") else torch.float16 if p.startswith("16") else None


def autocast_for(precision: str, device_type: str) -> Any:
    """The ``torch.autocast`` context that a forward pass runs in under the Lightning ``precision`` (disabled where
    :func:`autocast_dtype` is None)."""
    dtype = autocast_dtype(precision)
    return torch.autocast(device_type=device_type, dtype=dtype or torch.float32, enabled=dtype is not None)


def gpu_has_native_bf16() -> bool:
    """True when a CUDA device is present and supports bf16 natively (compute capability ≥ 8.0)."""
    return torch.cuda.is_available() and torch.cuda.is_bf16_supported(including_emulation=False)


def auto_precision(accelerator: str = "cpu") -> str:
    """``bf16-mixed`` when ``accelerator`` (Lightning's name: cpu, gpu, cuda, auto) runs bf16 natively, else
    ``32-true``.

    ``auto`` follows Lightning's choice: a CUDA GPU when one is visible, else the CPU.
    """
    name = str(accelerator).lower()
    if name == "auto":
        name = "gpu" if torch.cuda.is_available() else "cpu"
    if name in ("gpu", "cuda"):
        return NATIVE if gpu_has_native_bf16() else FALLBACK
    if name == "cpu":
        return NATIVE if cpu_has_native_bf16() else FALLBACK
    return FALLBACK  # mps, tpu, ...: full precision unless the user chooses otherwise


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, e.g. a SLURM or container limit), else ``os.cpu_count``."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not on Linux
        return max(1, os.cpu_count() or 1)


def auto_workers(max_workers: int | str = 4) -> int:
    """Data-loader workers for this machine: 0 with ≤ 2 usable cores, else ``min(max_workers, cores // 2)``."""
    cores = usable_cores()
    return 0 if cores <= 2 else min(int(max_workers), cores // 2)
