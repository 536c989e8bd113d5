"""``SmallMapConv2d``: the weight gradient as one matrix product on small maps — the same gradients as the library's
convolution (checked against a float64 reference), the same forward pass and parameters, and the library's path
wherever the fast path does not apply."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from handpose.models.backbone import ResNetEncoder
from handpose.models.conv import SmallMapConv2d, output_positions, use_small_map_wgrad

GEMM_NODE = "_GemmWeightGradConvBackward"

# (in, out, kernel, stride, padding, dilation, input side, bias): the 2 x 2 maps of ResNet-18's last block at 64 px,
# its stride-2 entry and 1 x 1 shortcut, a dilated kernel and a biased one, a 3 x 3 output (9 positions), and a
# kernel, stride, padding and dilation that differ between height and width.
CASES = [
    (16, 24, 3, 1, 1, 1, 2, False),
    (12, 24, 3, 2, 1, 1, 4, False),
    (12, 24, 1, 2, 0, 1, 4, False),
    (8, 8, 3, 1, 2, 2, 2, False),
    (8, 6, 3, 1, 1, 1, 2, True),
    (8, 6, 3, 1, 1, 1, 3, True),
    (8, 6, (3, 1), (1, 2), (1, 0), (2, 1), 4, False),
]

# (weights, input) memory layouts: the encoder's (both channels-last), the contiguous one, and the two mixed ones.
LAYOUTS = [(True, True), (False, False), (True, False), (False, True)]


def _pair(case, weights_cl, input_cl=None):
    cin, cout, k, s, p, d, side, bias = case
    torch.manual_seed(0)
    ref = nn.Conv2d(cin, cout, k, s, p, d, bias=bias)
    fast = nn.Sequential(nn.Conv2d(cin, cout, k, s, p, d, bias=bias))
    fast[0].load_state_dict(ref.state_dict())
    use_small_map_wgrad(fast, max_positions=16)
    x = torch.randn(5, cin, side, side)
    if weights_cl:
        ref, fast = ref.to(memory_format=torch.channels_last), fast.to(memory_format=torch.channels_last)
    if weights_cl if input_cl is None else input_cl:
        x = x.contiguous(memory_format=torch.channels_last)
    return ref, fast[0], x


def _with_float64_reference(ref, fast, x, xr, xf, g, rounded_to=None):
    """``(name, fast path's gradient, library's gradient, float64 reference)`` for the input, the weight and any
    bias: the independent reference is the same convolution in float64 through the library, on the operands rounded
    to ``rounded_to`` first where given (what a bf16 computation starts from)."""

    def exact(t):
        return (t if rounded_to is None else t.to(rounded_to)).double()

    ref64 = nn.Conv2d(
        *[getattr(ref, a) for a in ("in_channels", "out_channels", "kernel_size", "stride", "padding", "dilation")],
        bias=ref.bias is not None,
    ).double()
    ref64.load_state_dict({k: exact(v) for k, v in ref.state_dict().items()})
    x64 = exact(x).requires_grad_()
    ref64(x64).backward(g.double())
    out = [("input", xf.grad, xr.grad, x64.grad), ("weight", fast.weight.grad, ref.weight.grad, ref64.weight.grad)]
    if ref.bias is not None:
        out.append(("bias", fast.bias.grad, ref.bias.grad, ref64.bias.grad))
    return out


@pytest.mark.parametrize("layouts", LAYOUTS, ids=lambda t: f"weights{'_cl' if t[0] else ''}-input{'_cl' if t[1] else ''}")
@pytest.mark.parametrize("case", CASES)
def test_the_gradients_are_the_library_convolutions(case, layouts):
    ref, fast, x = _pair(case, *layouts)
    xr, xf = x.clone().requires_grad_(), x.clone().requires_grad_()
    yr, yf = ref(xr), fast(xf)
    assert type(yf.grad_fn).__name__ == GEMM_NODE  # the fast path was taken
    assert torch.equal(yr, yf)  # the forward pass is the library's own call
    g = torch.randn_like(yr)
    yr.backward(g)
    yf.backward(g)
    for name, got, lib, exact in _with_float64_reference(ref, fast, x, xr, xf, g):
        scale = exact.abs().max().item()
        assert (got.double() - exact).abs().max().item() <= 1e-5 * scale, name
        assert (got - lib).abs().max().item() <= 1e-5 * scale, name
    # the weight gradient keeps the parameter's memory layout, as the library's does
    for layout in (torch.contiguous_format, torch.channels_last):
        assert fast.weight.grad.is_contiguous(memory_format=layout) == ref.weight.grad.is_contiguous(
            memory_format=layout
        )


@pytest.mark.parametrize("layouts", [(True, True), (False, False)], ids=["channels_last", "contiguous"])
@pytest.mark.parametrize("case", CASES)
def test_under_bf16_autocast_the_gradients_are_the_library_convolutions_to_bf16_rounding(case, layouts):
    """Under the CPU's bf16 autocast the fast path computes in bf16, as the library's convolution does there: the
    same forward pass (autocast's own casts, then the library's call), an output in bf16, and input and weight
    gradients as close to a float64 reference (on the same bf16-rounded operands) as the library's are."""
    ref, fast, x = _pair(case, *layouts)
    xr, xf = x.clone().requires_grad_(), x.clone().requires_grad_()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        yr, yf = ref(xr), fast(xf)
    assert type(yf.grad_fn).__name__ == GEMM_NODE and yf.dtype == yr.dtype == torch.bfloat16
    assert torch.equal(yr, yf)
    g = torch.randn_like(yr, dtype=torch.float32).to(torch.bfloat16)
    yr.backward(g)
    yf.backward(g)
    assert fast.weight.grad.dtype == torch.float32  # the parameter's gradient, through autocast's cast
    for name, got, lib, exact in _with_float64_reference(ref, fast, x, xr, xf, g, rounded_to=torch.bfloat16):
        scale = exact.abs().max().item()
        err, lib_err = (got.double() - exact).abs().max().item(), (lib.double() - exact).abs().max().item()
        assert err <= 2e-2 * scale, name  # bf16 has 8 significant bits
        assert err <= 2 * lib_err + 1e-3 * scale, name  # and the fast path is no less exact than the library
    for layout in (torch.contiguous_format, torch.channels_last):
        assert fast.weight.grad.is_contiguous(memory_format=layout) == ref.weight.grad.is_contiguous(memory_format=layout)


def test_the_library_path_wherever_the_fast_one_does_not_apply():
    conv = nn.Sequential(nn.Conv2d(8, 8, 3, padding=1))
    use_small_map_wgrad(conv, max_positions=4)
    conv = conv[0]
    small, large = torch.randn(2, 8, 2, 2), torch.randn(2, 8, 3, 3)
    assert type(conv(small).grad_fn).__name__ == GEMM_NODE
    assert type(conv(large).grad_fn).__name__ != GEMM_NODE  # 9 output positions > 4
    with torch.no_grad():
        assert conv(small).grad_fn is None
    with torch.autocast("cpu", dtype=torch.bfloat16):  # bf16 autocast takes it too (in bf16)
        out = conv(small)
        assert out.dtype == torch.bfloat16 and type(out.grad_fn).__name__ == GEMM_NODE
    with torch.autocast("cpu", dtype=torch.float16):  # but not another autocast dtype
        out = conv(small)
        assert out.dtype == torch.float16 and type(out.grad_fn).__name__ != GEMM_NODE
    assert type(conv.double()(small.double()).grad_fn).__name__ != GEMM_NODE  # nor float64
    assert type(conv.bfloat16()(small.bfloat16()).grad_fn).__name__ != GEMM_NODE  # nor a bf16 model without autocast
    conv.float()
    conv.weight.requires_grad_(False)  # a frozen encoder (freeze_prior): no weight gradient to compute
    assert type(conv(small.requires_grad_()).grad_fn).__name__ != GEMM_NODE
    conv.weight.requires_grad_(True)
    small = small.detach()
    conv.max_positions = 0
    assert type(conv(small).grad_fn).__name__ != GEMM_NODE


def test_output_positions_follow_the_convolution_arithmetic():
    for cin, cout, k, s, p, d, side, _ in CASES:
        conv = nn.Conv2d(cin, cout, k, s, p, d)
        h, w = conv(torch.zeros(1, cin, side, side + 1)).shape[-2:]
        assert output_positions(conv, side, side + 1) == h * w


def test_the_swap_keeps_the_parameters_and_draws_no_random_numbers():
    torch.manual_seed(3)
    net = ResNetEncoder("resnet18", small_map_wgrad=0).net
    params = {n: p for n, p in net.named_parameters()}
    state = {k: v.clone() for k, v in net.state_dict().items()}
    rng = torch.get_rng_state()
    assert use_small_map_wgrad(net, 4) == sum(1 for m in net.modules() if isinstance(m, nn.Conv2d)) == 20
    assert torch.equal(torch.get_rng_state(), rng)
    assert all(isinstance(m, SmallMapConv2d) for m in net.modules() if isinstance(m, nn.Conv2d))
    assert all(p is params[n] for n, p in net.named_parameters())  # an optimiser built before still holds them
    after = net.state_dict()
    assert list(after) == list(state) and all(torch.equal(after[k], v) for k, v in state.items())
    assert use_small_map_wgrad(nn.Sequential(nn.Conv2d(1, 1, 1)), 0) == 0


def test_an_encoder_trains_with_the_library_gradients():
    """ResNet-18 at 64 px (its last block on 2 x 2 maps): the same initial weights with and without the fast path give
    the same feature and, to float rounding, the same gradient for every parameter."""
    torch.manual_seed(0)
    fast = ResNetEncoder("resnet18").train()
    torch.manual_seed(0)
    lib = ResNetEncoder("resnet18", small_map_wgrad=0).train()
    assert sum(isinstance(m, SmallMapConv2d) for m in fast.modules()) == 20
    assert not any(isinstance(m, SmallMapConv2d) for m in lib.modules())
    took: dict[str, str] = {}
    hooks = [
        m.register_forward_hook(lambda mod, args, out, name=name: took.__setitem__(name, type(out.grad_fn).__name__))
        for name, m in fast.net.named_modules()
        if isinstance(m, SmallMapConv2d)
    ]
    x = torch.randn(6, 3, 64, 64)
    yf, yl = fast(x), lib(x)
    for h in hooks:
        h.remove()
    assert torch.equal(yf, yl)
    # only the last block works on 2 x 2 maps: its four 3 x 3 convolutions and its stride-2 shortcut
    assert sorted(n for n, node in took.items() if node == GEMM_NODE) == [
        "layer4.0.conv1",
        "layer4.0.conv2",
        "layer4.0.downsample.0",
        "layer4.1.conv1",
        "layer4.1.conv2",
    ]
    g = torch.randn_like(yf)
    yf.backward(g)
    yl.backward(g)
    lib_params = dict(lib.named_parameters())
    for name, p in fast.named_parameters():
        ref = lib_params[name].grad
        assert (p.grad - ref).abs().max() <= 1e-4 * ref.abs().max().clamp(min=1e-12), name
    # the state dict is the library encoder's: a checkpoint written by either loads into the other
    lib.load_state_dict(fast.state_dict())
    fast.load_state_dict(lib.state_dict())
