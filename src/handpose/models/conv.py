"""Convolutions whose weight gradient is one matrix product where the output map is tiny.

On the CPU, PyTorch runs a convolution's backward pass through oneDNN. For maps of a few positions — the last
ResNet block at the default 64 px crops works on 2 × 2 maps — oneDNN's backward-*weights* kernel is several times
slower than the matrix product it amounts to: measured on a 2-vCPU AMD EPYC (AVX2, fp32, batch 32, channels-last),
a 512 → 512 3 × 3 convolution on 2 × 2 maps takes 40 ms forward + backward through the library and 16 ms with the
weight gradient as one product; a default stage-I step (ResNet-18) takes 0.81× as long (360 → 290 ms;
``python -m handpose.bench --only precision`` measures it per stage, figures ``precision.<stage>.small_map_wgrad``).

:class:`SmallMapConv2d` keeps everything else of :class:`torch.nn.Conv2d`: the forward pass and the input gradient
are the library's own calls, the parameters and their names are the same (checkpoints load either way), and the
weight gradient is the same sum, ``∂L/∂W = Σ_b ∂L/∂Y_b · unfold(X_b)ᵀ``, accumulated in another order (it agrees with
the library's to float rounding; tested). It takes this path only where it pays and is safe: on the CPU, in fp32 or
under the CPU's bf16 autocast (then in bf16, after the casts autocast itself would make), with gradients enabled,
``groups == 1``, zero padding given as numbers, and an output map of at most ``max_positions`` positions (H × W).
Everywhere else — inference, export, a GPU, another autocast dtype, larger maps — it is ``nn.Conv2d`` exactly.

In bf16 the library's weight gradient on small maps is slow as well: on a 2-vCPU AMD EPYC with AVX-512 BF16 (Zen 5,
batch 32, channels-last), the 512 → 512 3 × 3 convolution on 2 × 2 maps took 7.8 ms for oneDNN's bf16 weight
gradient and 1.4 ms for the bf16 matrix product (3.5 ms its forward pass), and a ResNet-18 forward + backward at
64 px took 0.88 × as long with the product on the last block's maps (187 → 160 ms, interleaved repeats).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

#: Default threshold: output maps of at most this many positions take the matrix-product weight gradient. At 2 × 2
#: (4 positions) a convolution's forward + backward was 1.4× (256 channels) to 2–2.5× (512 channels) faster with it
#: on the machine above; at 4 × 4 (16) the two were level for 256–512 channels, and for 64 channels the library was
#: faster.
DEFAULT_MAX_POSITIONS = 4


class _GemmWeightGradConv(torch.autograd.Function):
    """``F.conv2d`` forward; backward: the library's input gradient, the weight gradient as one matrix product."""

    @staticmethod
    def forward(
        ctx: Any, x: Tensor, weight: Tensor, bias: Tensor | None, stride: Any, padding: Any, dilation: Any
    ) -> Tensor:
        ctx.save_for_backward(x, weight)
        ctx.conf = (stride, padding, dilation)
        return F.conv2d(x, weight, bias, stride, padding, dilation)

    @staticmethod
    def backward(ctx: Any, grad_out: Tensor) -> tuple[Tensor | None, ...]:
        x, weight = ctx.saved_tensors
        stride, padding, dilation = ctx.conf
        grad_x = grad_w = grad_b = None
        if ctx.needs_input_grad[0]:
            grad_x = torch.ops.aten.convolution_backward(
                grad_out,
                x,
                weight,
                None,
                list(stride),
                list(padding),
                list(dilation),
                False,
                [0, 0],
                1,
                [True, False, False],
            )[0]
        if ctx.needs_input_grad[1]:
            if weight.is_contiguous(memory_format=torch.channels_last) and not weight.is_contiguous():
                grad_w = _weight_grad_channels_last(grad_out, x, weight.shape, stride, padding, dilation)
            else:
                batch, out_channels = x.shape[0], weight.shape[0]
                cols = F.unfold(x, weight.shape[2:], dilation, padding, stride)  # (B, C·kh·kw, L)
                g = grad_out.reshape(batch, out_channels, -1)  # (B, O, L)
                # Σ_b g_b · cols_bᵀ as one (O, B·L) × (B·L, C·kh·kw) product.
                grad_w = g.transpose(0, 1).reshape(out_channels, -1) @ cols.transpose(1, 2).reshape(-1, cols.shape[1])
                grad_w = grad_w.reshape(weight.shape)
        if ctx.needs_input_grad[2]:  # False where there is no bias
            grad_b = grad_out.sum(dim=(0, 2, 3))
        return grad_x, grad_w, grad_b, None, None, None


def _weight_grad_channels_last(
    grad_out: Tensor, x: Tensor, shape: torch.Size, stride: Any, padding: Any, dilation: Any
) -> Tensor:
    """The weight gradient of a channels-last weight of ``shape`` (O, C, kh, kw), computed in that layout: the input's
    patches gathered as (B·L, kh·kw·C) rows (channels innermost, a cheap gather from a channels-last input), one
    (O, B·L) × (B·L, kh·kw·C) product, and its (O, kh, kw, C) result viewed as (O, C, kh, kw) — channels-last strides
    without a reordering copy of the weight-sized result (which took about as long as the product itself)."""
    out_channels, channels, kh, kw = shape
    (sh, sw), (ph, pw), (dh, dw) = stride, padding, dilation
    ho, wo = grad_out.shape[-2:]
    padded = F.pad(x, (pw, pw, ph, ph)) if ph or pw else x
    # (B, C, Ho, Wo, kh_span, kw_span) windows as a view, then every dilation-th tap: (B, C, Ho, Wo, kh, kw).
    windows = padded.unfold(2, dh * (kh - 1) + 1, sh).unfold(3, dw * (kw - 1) + 1, sw)[..., ::dh, ::dw]
    cols = windows[:, :, :ho, :wo].permute(0, 2, 3, 4, 5, 1).reshape(-1, kh * kw * channels)  # (B·L, kh·kw·C)
    g = grad_out.permute(0, 2, 3, 1).reshape(-1, out_channels)  # (B·L, O): a view for a channels-last grad_out
    return (g.t() @ cols).view(out_channels, kh, kw, channels).permute(0, 3, 1, 2)


def output_positions(conv: nn.Conv2d, height: int, width: int) -> int:
    """H × W of ``conv``'s output map for an ``height`` × ``width`` input (numeric padding)."""
    size = 1
    for n, k, s, p, d in zip((height, width), conv.kernel_size, conv.stride, conv.padding, conv.dilation):  # type: ignore[arg-type]
        size *= max(0, (n + 2 * p - d * (k - 1) - 1) // s + 1)
    return size


class SmallMapConv2d(nn.Conv2d):
    """:class:`torch.nn.Conv2d` whose weight gradient is one matrix product where its output map is small (the
    module docstring says when). ``max_positions``: the largest output map (H × W) that takes that path; 0 never."""

    max_positions: int = DEFAULT_MAX_POSITIONS

    def _gemm_dtype(self, x: Tensor) -> torch.dtype | None:
        """The dtype this call computes in on the matrix-product path — fp32 (input and weight in fp32), or bf16 under
        the CPU's bf16 autocast — or ``None`` where it takes the library's path."""
        if not (
            self.max_positions > 0
            and x.device.type == "cpu"
            and x.dtype in (torch.float32, torch.bfloat16)
            and torch.is_grad_enabled()
            and self.weight.requires_grad
            and self.groups == 1
            and self.padding_mode == "zeros"
            and not isinstance(self.padding, str)
            and x.dim() == 4
            and output_positions(self, x.shape[-2], x.shape[-1]) <= self.max_positions
        ):
            return None
        if torch.is_autocast_enabled("cpu"):
            dtype = torch.get_autocast_dtype("cpu")
            return dtype if dtype == torch.bfloat16 else None
        return torch.float32 if x.dtype == self.weight.dtype == torch.float32 else None  # (a bf16 model: the library)

    def _conv_forward(self, input: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        dtype = self._gemm_dtype(input)
        if dtype is None:
            return super()._conv_forward(input, weight, bias)
        if not torch.is_autocast_enabled("cpu"):
            return _GemmWeightGradConv.apply(input, weight, bias, self.stride, self.padding, self.dilation)
        # Under autocast: the casts autocast would make for a convolution (input, weight and bias to its dtype), then
        # the same function outside autocast; the weight's gradient flows back through its cast to fp32.
        with torch.autocast("cpu", enabled=False):
            b = None if bias is None else bias.to(dtype)
            return _GemmWeightGradConv.apply(
                input.to(dtype), weight.to(dtype), b, self.stride, self.padding, self.dilation
            )

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, max_positions={self.max_positions}"


def use_small_map_wgrad(module: nn.Module, max_positions: int = DEFAULT_MAX_POSITIONS) -> int:
    """Replace every plain :class:`torch.nn.Conv2d` inside ``module`` by a :class:`SmallMapConv2d` with the same
    settings and the *same* parameter objects (no new initialisation, no random numbers drawn; the state dict and
    an optimiser built before keep working). ``max_positions <= 0`` changes nothing. Returns how many were replaced."""
    if max_positions <= 0:
        return 0
    replaced = 0
    for parent in list(module.modules()):
        for name, child in list(parent.named_children()):
            if type(child) is not nn.Conv2d:
                continue
            new = nn.utils.skip_init(
                SmallMapConv2d,
                child.in_channels,
                child.out_channels,
                child.kernel_size,
                stride=child.stride,
                padding=child.padding,
                dilation=child.dilation,
                groups=child.groups,
                bias=child.bias is not None,
                padding_mode=child.padding_mode,
                device=child.weight.device,
            )
            new.weight = child.weight
            new.bias = child.bias
            new.max_positions = int(max_positions)
            new.train(child.training)
            setattr(parent, name, new)
            replaced += 1
    return replaced
