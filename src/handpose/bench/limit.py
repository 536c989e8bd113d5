"""The limit: the encoder's achieved GFLOP/s (forward + backward) as a fraction of this machine's matmul peaks.

FLOPs are counted once with ``torch.utils.flop_counter.FlopCounterMode`` (matmuls and convolutions, forward and
backward; the cheap element-wise ops are not counted, so the achieved figure is if anything an underestimate).
The peaks are large square ``torch.matmul`` in bf16 and fp32 (``2·n³`` FLOPs each), timed interleaved with the
encoder steps in the same run. Where bf16 is emulated (a CPU without AMX or AVX-512 BF16: a 2048² bf16 matmul takes
about a minute there), the bf16 matmul is 512² instead, and its figures say so.
"""

from __future__ import annotations

from typing import Any

import torch

from handpose.bench import common
from handpose.bench.core import Context, Unit, figure, interleave_calls, median, side


def encoder_step(encoder: torch.nn.Module, image: torch.Tensor, dtype: torch.dtype | None) -> Any:
    """One forward + backward of the encoder (gradients of the feature sum), under autocast ``dtype``."""

    def step() -> None:
        encoder.zero_grad(set_to_none=True)
        with torch.autocast(device_type=image.device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
            out = encoder(image)
        out.float().sum().backward()

    return step


def count_flops(fn: Any) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def run_limit(ctx: Context) -> list[dict[str, Any]]:
    from handpose.models.backbone import ResNetEncoder
    from handpose.utils.hardware import cpu_has_native_bf16

    cfg = common.ctx_config(ctx)
    device = torch.device(ctx.device)
    bs, size, backbone = int(cfg.data.batch_size), int(cfg.data.image_size), str(cfg.model.backbone)
    torch.manual_seed(0)
    encoder = ResNetEncoder(backbone).to(device).to(memory_format=torch.channels_last).train()
    image = torch.randn(bs, 3, size, size, device=device).contiguous(memory_format=torch.channels_last)
    n = ctx.pick(1024, 2048, 2048)
    emulated = device.type == "cpu" and not cpu_has_native_bf16()
    sizes = {torch.bfloat16: min(n, 512) if emulated else n, torch.float32: n}
    mats = {
        dt: (torch.randn(m, m, device=device, dtype=dt), torch.randn(m, m, device=device, dtype=dt))
        for dt, m in sizes.items()
    }
    steps = {"bf16": encoder_step(encoder, image, torch.bfloat16), "fp32": encoder_step(encoder, image, None)}
    flops = {k: count_flops(f) for k, f in steps.items()}
    mm_flops = {dt: 2.0 * m**3 for dt, m in sizes.items()}
    fns = {
        "encoder_bf16": steps["bf16"],
        "encoder_fp32": steps["fp32"],
        "matmul_bf16": lambda: torch.matmul(*mats[torch.bfloat16]),
        "matmul_fp32": lambda: torch.matmul(*mats[torch.float32]),
    }
    repeats, warmup = ctx.pick(2, 6, 15), ctx.pick(1, 2, 3)
    times = interleave_calls(fns, repeats, warmup, common.sync_for(device))

    def gflops(name: str, total: float) -> list[float]:
        return [total / (t / 1e3) / 1e9 for t in times[name]]

    rate = {
        "encoder_bf16": gflops("encoder_bf16", flops["bf16"]),
        "encoder_fp32": gflops("encoder_fp32", flops["fp32"]),
        "matmul_bf16": gflops("matmul_bf16", mm_flops[torch.bfloat16]),
        "matmul_fp32": gflops("matmul_fp32", mm_flops[torch.float32]),
    }

    def s(name: str, label: str, total: float) -> dict[str, Any]:
        return side(label, median(rate[name]), "GFLOP/s", rate[name], ms=median(times[name]), gflop=total / 1e9)

    enc_bf16 = s("encoder_bf16", f"{backbone} fwd+bwd, bf16 autocast", flops["bf16"])
    enc_fp32 = s("encoder_fp32", f"{backbone} fwd+bwd, fp32", flops["fp32"])
    nb = sizes[torch.bfloat16]
    peak_bf16 = s("matmul_bf16", f"torch.matmul {nb}×{nb} bf16", mm_flops[torch.bfloat16])
    peak_fp32 = s("matmul_fp32", f"torch.matmul {n}×{n} fp32", mm_flops[torch.float32])
    settings = {
        "backbone": backbone,
        "batch": bs,
        "image_size": size,
        "matmul_n": n,
        "matmul_n_bf16": nb,
        "bf16_native": not emulated,
        "device": device.type,
        "threads": torch.get_num_threads(),
    }
    common_args = dict(repeats=repeats, better="higher", settings=settings, unit_id="limit", warmup=warmup)
    bf16_notes = (
        [f"bf16 is emulated on this CPU (no AMX or AVX-512 BF16): its matmul peak is measured at {nb}² instead of {n}²"]
        if emulated
        else []
    )
    return [
        figure(
            ctx,
            "limit.encoder_bf16_of_bf16_peak",
            "encoder GFLOP/s (bf16) / bf16 matmul peak",
            enc_bf16,
            peak_bf16,
            meaning="fraction of the bf16 matmul peak the encoder reaches",
            notes=bf16_notes,
            **common_args,
        ),
        figure(
            ctx,
            "limit.encoder_bf16_of_fp32_peak",
            "encoder GFLOP/s (bf16) / fp32 matmul peak",
            enc_bf16,
            peak_fp32,
            meaning="the bf16 encoder step against the fp32 matmul peak",
            **common_args,
        ),
        figure(
            ctx,
            "limit.encoder_fp32_of_fp32_peak",
            "encoder GFLOP/s (fp32) / fp32 matmul peak",
            enc_fp32,
            peak_fp32,
            meaning="fraction of the fp32 matmul peak the fp32 encoder reaches",
            **common_args,
        ),
        figure(
            ctx,
            "limit.bf16_peak_of_fp32_peak",
            "bf16 matmul peak / fp32 matmul peak",
            peak_bf16,
            peak_fp32,
            meaning="what bf16 can give on this machine at most",
            notes=bf16_notes,
            **common_args,
        ),
    ]


UNITS = [Unit("limit", run_limit, "encoder GFLOP/s vs measured bf16/fp32 matmul peaks")]
