"""Image encoders: torchvision ResNets without their classifier, returning the global feature F."""

from __future__ import annotations

import torch
import torchvision
from torch import Tensor, nn

from handpose.models.conv import DEFAULT_MAX_POSITIONS, use_small_map_wgrad

FEATURE_DIMS = {"resnet18": 512, "resnet34": 512, "resnet50": 2048}
#: The residual stages whose output maps :meth:`ResNetEncoder.forward_maps` can return, in order.
MAP_LAYERS = ("layer1", "layer2", "layer3", "layer4")
#: Channels of each stage's output map (BasicBlock ResNets; the Bottleneck ResNet-50 has 4×), strides 4, 8, 16, 32.
MAP_CHANNELS = {
    "resnet18": dict(zip(MAP_LAYERS, (64, 128, 256, 512))),
    "resnet34": dict(zip(MAP_LAYERS, (64, 128, 256, 512))),
    "resnet50": dict(zip(MAP_LAYERS, (256, 512, 1024, 2048))),
}


class ResNetEncoder(nn.Module):
    """``(B, 3, H, W)`` normalised image → ``(B, F)`` global average-pooled feature.

    Args:
        name: ``resnet18``, ``resnet34`` or ``resnet50``.
        weights: torchvision weights name (e.g. ``"IMAGENET1K_V1"``) to load from the local torch hub cache, or None
            for random initialisation (the paper's setting and the default; nothing is downloaded).
        small_map_wgrad: convolutions whose output map has at most this many positions (H × W) compute their weight
            gradient as one matrix product on the CPU in fp32 (:mod:`handpose.models.conv`: oneDNN's kernel is
            several times slower there); 0 keeps the library's kernel everywhere. The parameters are the same, the
            gradients equal to float rounding.
    """

    def __init__(
        self, name: str = "resnet18", weights: str | None = None, small_map_wgrad: int = DEFAULT_MAX_POSITIONS
    ) -> None:
        super().__init__()
        if name not in FEATURE_DIMS:
            raise ValueError(f"model.backbone must be one of {sorted(FEATURE_DIMS)}, got {name!r}")
        try:
            net = getattr(torchvision.models, name)(weights=weights)
        except Exception as exc:  # no cached weights and no network: say what to do instead of a urllib traceback
            raise RuntimeError(
                f"could not load {name} weights {weights!r} ({type(exc).__name__}: {exc}); put the file in the torch hub "
                f"cache ({torch.hub.get_dir()}/checkpoints) or set model.weights=null for random initialisation"
            ) from exc
        net.fc = nn.Identity()
        use_small_map_wgrad(net, small_map_wgrad)
        self.net = net
        self.name = name
        self.feature_dim = FEATURE_DIMS[name]

    def forward(self, image: Tensor) -> Tensor:
        return self.net(image)

    def forward_maps(self, image: Tensor, layers: tuple[str, ...]) -> tuple[Tensor, dict[str, Tensor]]:
        """The global feature ``(B, F)`` and the output maps ``(B, C, h, w)`` of the residual stages ``layers``
        (names from :data:`MAP_LAYERS`): torchvision's ResNet forward written out, the same operations in the same
        order, so the feature is the one :meth:`forward` returns."""
        unknown = [name for name in layers if name not in MAP_LAYERS]
        if unknown:
            raise ValueError(f"ResNetEncoder.forward_maps: unknown layers {unknown}; expected names from {MAP_LAYERS}")
        net = self.net
        x = net.maxpool(net.relu(net.bn1(net.conv1(image))))
        maps = {}
        for name in MAP_LAYERS:
            x = getattr(net, name)(x)
            if name in layers:
                maps[name] = x
        return net.fc(torch.flatten(net.avgpool(x), 1)), maps
