"""The training precision this machine runs fastest without losing accuracy: what ``trainer.precision`` resolves to.

bf16 autocast pays off only where the hardware computes in bf16 natively: on CPUs with AMX or AVX-512 BF16 (Intel
Sapphire Rapids and later, AMD Zen 4 and later) a step of the default model took 0.71x the fp32 time (a 2-core Xeon
with AMX; EPE after the same 200 steps 47.3 vs 48.1 mm), while on a CPU
with AVX2 only (most laptops, many cloud VMs) oneDNN has no bf16 kernels and autocast falls back to emulation: on a
2-vCPU AMD EPYC with AVX2, side by side, the default's ResNet-18 training step (batch 32, 64 px, channels-last) took
3428 ms in bf16 against 304 ms in fp32, and a 2048×2048 matmul ran at 0.30 against 183 GFLOP/s. On a GPU, bf16
needs compute capability 8.0 or newer (``torch.cuda.is_bf16_supported``).

``${handpose_precision:ACCELERATOR}`` (the trainer configs' ``precision``) resolves to ``bf16-mixed`` where bf16 is
native on that accelerator and to ``32-true`` elsewhere; any Lightning precision given explicitly
(``trainer.precision=bf16-mixed``) is used as it is.
"""

from __future__ import annotations

import torch

#: What ``auto`` resolves to.
NATIVE, FALLBACK = "bf16-mixed", "32-true"


def cpu_has_native_bf16() -> bool:
    """True when this CPU has AMX tiles or AVX-512 BF16 instructions (oneDNN's native bf16 kernels)."""
    cpu = getattr(torch, "cpu", None)
    checks = [getattr(cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    checks = [c for c in checks if c is not None]
    if checks:
        return any(bool(c()) for c in checks)
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())  # older torch: oneDNN's own check


def gpu_has_native_bf16() -> bool:
    """True when a CUDA device is present and supports bf16 natively (compute capability ≥ 8.0)."""
    return torch.cuda.is_available() and torch.cuda.is_bf16_supported(including_emulation=False)


def auto_precision(accelerator: str = "cpu") -> str:
    """``bf16-mixed`` when ``accelerator`` (Lightning's name: cpu, gpu, cuda, auto) runs bf16 natively, else ``32-true``.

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


def resolve_precision(precision: str, accelerator: str = "cpu") -> str:
    """``precision`` unless it is ``"auto"``, which becomes :func:`auto_precision` of ``accelerator``."""
    return auto_precision(accelerator) if str(precision) == "auto" else str(precision)
