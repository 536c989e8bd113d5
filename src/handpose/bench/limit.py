"""The limit: the encoder's achieved GFLOP/s (forward + backward) as a fraction of this machine's dense-kernel peaks.

FLOPs are counted once with ``torch.utils.flop_counter.FlopCounterMode`` (matmuls and convolutions, forward and
backward; the cheap element-wise ops are not counted, so the achieved figure is if anything an underestimate).
A precision's peak is the faster of two large dense kernels, timed interleaved with the encoder steps in the same
run: a square ``torch.matmul`` (``2·n³`` FLOPs; on the CPU it runs in MKL) and a 1 × 1 convolution over a
64 × 64 map with ``n/2`` channels in and out, which is one GEMM of ``4096 × n/2 × n/2`` (``2·4096·(n/2)²`` FLOPs)
run by oneDNN, the library the encoder's convolutions run in. Both are needed: MKL takes its AVX2 code on AMD CPUs,
so on a Zen 5 EPYC the fp32 matmul reaches 105-170 GFLOP/s while oneDNN's fp32 GEMM reaches 330-390, and a matmul
alone would put the fp32 encoder above "the peak". Where bf16 is emulated (a CPU without AMX or AVX-512 BF16: a
2048² bf16 matmul takes about a minute there), the bf16 kernels are 512² and ``n/8`` channels instead, and its
figures say so.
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
    cl = torch.channels_last
    channels = {torch.bfloat16: n // 8 if emulated else n // 2, torch.float32: n // 2}
    convs = {  # a 1 x 1 convolution = one GEMM (4096 x c x c) in oneDNN
        dt: (torch.randn(1, c, 64, 64, device=device, dtype=dt).contiguous(memory_format=cl),
             torch.randn(c, c, 1, 1, device=device, dtype=dt).contiguous(memory_format=cl))
        for dt, c in channels.items()
    }  # fmt: skip
    steps = {"bf16": encoder_step(encoder, image, torch.bfloat16), "fp32": encoder_step(encoder, image, None)}
    flops = {k: count_flops(f) for k, f in steps.items()}
    mm_flops = {dt: 2.0 * m**3 for dt, m in sizes.items()}
    conv_flops = {dt: 2.0 * 64 * 64 * c**2 for dt, c in channels.items()}
    conv2d = torch.nn.functional.conv2d
    fns = {
        "encoder_bf16": steps["bf16"],
        "encoder_fp32": steps["fp32"],
        "matmul_bf16": lambda: torch.matmul(*mats[torch.bfloat16]),
        "matmul_fp32": lambda: torch.matmul(*mats[torch.float32]),
        "conv_bf16": lambda: conv2d(*convs[torch.bfloat16]),
        "conv_fp32": lambda: conv2d(*convs[torch.float32]),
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
        "conv_bf16": gflops("conv_bf16", conv_flops[torch.bfloat16]),
        "conv_fp32": gflops("conv_fp32", conv_flops[torch.float32]),
    }

    def s(name: str, label: str, total: float) -> dict[str, Any]:
        return side(label, median(rate[name]), "GFLOP/s", rate[name], ms=median(times[name]), gflop=total / 1e9)

    enc_bf16 = s("encoder_bf16", f"{backbone} fwd+bwd, bf16 autocast", flops["bf16"])
    enc_fp32 = s("encoder_fp32", f"{backbone} fwd+bwd, fp32", flops["fp32"])
    nb, cb, cf = sizes[torch.bfloat16], channels[torch.bfloat16], channels[torch.float32]
    matmul = {
        "bf16": s("matmul_bf16", f"torch.matmul {nb}×{nb} bf16", mm_flops[torch.bfloat16]),
        "fp32": s("matmul_fp32", f"torch.matmul {n}×{n} fp32", mm_flops[torch.float32]),
    }
    conv = {
        "bf16": s("conv_bf16", f"1×1 conv2d, 64×64 map, {cb} channels, bf16 (one GEMM)", conv_flops[torch.bfloat16]),
        "fp32": s("conv_fp32", f"1×1 conv2d, 64×64 map, {cf} channels, fp32 (one GEMM)", conv_flops[torch.float32]),
    }
    # a precision's peak: the faster of its two dense kernels, labelled as what it is
    peak_bf16, peak_fp32 = (max(matmul[p], conv[p], key=lambda x: x["value"]) for p in ("bf16", "fp32"))
    settings = {
        "backbone": backbone,
        "batch": bs,
        "image_size": size,
        "matmul_n": n,
        "matmul_n_bf16": nb,
        "conv_channels": cf,
        "conv_channels_bf16": cb,
        "peak_kernel": {"bf16": peak_bf16["label"], "fp32": peak_fp32["label"]},
        "bf16_native": not emulated,
        "device": device.type,
        "threads": torch.get_num_threads(),
    }
    common_args = dict(repeats=repeats, better="higher", settings=settings, unit_id="limit", warmup=warmup)
    bf16_notes = (
        [
            (
                f"bf16 is emulated on this CPU (no AMX or AVX-512 BF16): its peak is measured at {nb}² and "
                f"{cb} channels instead of {n}² and {cf}"
            )
        ]
        if emulated
        else []
    )
    return [
        figure(
            ctx,
            "limit.encoder_bf16_of_bf16_peak",
            "encoder GFLOP/s (bf16) / bf16 peak (the faster of a matmul and a 1×1 conv)",
            enc_bf16,
            peak_bf16,
            meaning="fraction of the bf16 dense-kernel peak the encoder reaches",
            notes=bf16_notes,
            **common_args,
        ),
        figure(
            ctx,
            "limit.encoder_bf16_of_fp32_peak",
            "encoder GFLOP/s (bf16) / fp32 peak (the faster of a matmul and a 1×1 conv)",
            enc_bf16,
            peak_fp32,
            meaning="the bf16 encoder step against the fp32 dense-kernel peak",
            **common_args,
        ),
        figure(
            ctx,
            "limit.encoder_fp32_of_fp32_peak",
            "encoder GFLOP/s (fp32) / fp32 peak (the faster of a matmul and a 1×1 conv)",
            enc_fp32,
            peak_fp32,
            meaning="fraction of the fp32 dense-kernel peak the fp32 encoder reaches",
            **common_args,
        ),
        figure(
            ctx,
            "limit.bf16_peak_of_fp32_peak",
            "bf16 peak / fp32 peak",
            peak_bf16,
            peak_fp32,
            meaning="what bf16 can give on this machine at most",
            notes=bf16_notes,
            **common_args,
        ),
        *(
            figure(
                ctx,
                f"limit.conv_vs_matmul_{p}",
                f"{p} GFLOP/s: a 1×1 convolution (one GEMM in oneDNN) / a square torch.matmul",
                conv[p],
                matmul[p],
                meaning=f"how far the {p} matmul alone would misplace the peak (> 1: the convolution is faster)",
                notes=bf16_notes if p == "bf16" else [],
                **common_args,
            )
            for p in ("bf16", "fp32")
        ),
    ]


UNITS = [Unit("limit", run_limit, "encoder GFLOP/s vs measured bf16/fp32 dense-kernel peaks")]
