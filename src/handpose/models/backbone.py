"""Image encoders: torchvision ResNets without their classifier, returning the global feature F."""

from __future__ import annotations

import torch
import torchvision
from torch import Tensor, nn

from handpose.models.conv import DEFAULT_MAX_POSITIONS, use_small_map_wgrad

FEATURE_DIMS = {"resnet18": 512, "resnet34": 512, "resnet50": 2048}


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
        self.feature_dim = FEATURE_DIMS[name]

    def forward(self, image: Tensor) -> Tensor:
        return self.net(image)
