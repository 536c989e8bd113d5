"""WGAN critics that score how anthropomorphic a 21-joint hand pose is (the paper's critic; KCS after Wandt &
Rosenhahn, CVPR 2019; WGAN after Arjovsky et al., ICML 2017; spectral normalisation after Miyato et al., ICLR 2018).

``MultiSourceCritic`` is the paper's conditional critic with three streams: the image feature, the pose, and the
bone features of a KCS layer (Wandt & Rosenhahn's RepNet); ``SingleSourceCritic`` is the pose-only ablation.
Every ``nn.Linear`` is spectrally normalised (SNGAN), which bounds the critic's Lipschitz constant through its
weights, so no gradient penalty is needed; there is no BatchNorm (it would couple the samples of a batch, which
breaks the per-sample Lipschitz argument). Spectral norm's power iteration only runs in train mode, one step
(``n_power_iterations``) per forward. Its estimate σ̂ = uᵀWv never exceeds the true σ_max, so W/σ̂ starts slightly
above norm 1 and converges from above: with the default widths and one iteration per forward the worst layer is
still at 1.004 after 60 forwards (measured), which is harmless over a training run of thousands of steps; use
more iterations when the bound has to hold early.

The output is an unbounded score ``(B,)`` (no sigmoid): larger means "more real". The loss sign convention
(critic: mean D(fake) − mean D(real); generator: −mean D(fake)) belongs to the training stage.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torch.nn.utils.parametrizations import spectral_norm

from handpose.errors import ConfigError
from handpose.hand import skeleton
from handpose.utils.schema import select_options

CRITIC_KINDS = ("multi", "single")
LEAKY_SLOPE = 0.2


def sn_linear(in_features: int, out_features: int, n_power_iterations: int = 1) -> nn.Linear:
    """``nn.Linear`` with its weight spectrally normalised (``torch.nn.utils.parametrizations.spectral_norm``)."""
    return spectral_norm(nn.Linear(in_features, out_features), n_power_iterations=n_power_iterations)


class ResidualFC(nn.Module):
    """RepNet's residual FC block ``y = σ(x + L₂(σ(L₁(x))))``, σ = LeakyReLU(0.2), both L spectrally normalised.

    With the identity path the block is at most 2-Lipschitz rather than 1: the critic stays K-Lipschitz for a
    fixed K, which is what the WGAN objective needs.

    Shapes: ``(B, width)`` → ``(B, width)``.
    """

    def __init__(self, width: int, n_power_iterations: int = 1) -> None:
        super().__init__()
        self.fc1 = sn_linear(width, width, n_power_iterations)
        self.fc2 = sn_linear(width, width, n_power_iterations)
        self.act = nn.LeakyReLU(LEAKY_SLOPE)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(x + self.fc2(self.act(self.fc1(x))))


def _stream(in_features: int, width: int, n_power_iterations: int) -> nn.Sequential:
    """One critic input stream: ``Linear(in, width) → LeakyReLU → ResidualFC(width)``, ``(B, in) → (B, width)``."""
    return nn.Sequential(
        sn_linear(in_features, width, n_power_iterations),
        nn.LeakyReLU(LEAKY_SLOPE),
        ResidualFC(width, n_power_iterations),
    )


def _head(in_features: int, hidden: int, n_power_iterations: int) -> nn.Sequential:
    """Score head ``Linear(in, hidden) → LeakyReLU → Linear(hidden, 1)``, ``(B, in) → (B, 1)``."""
    return nn.Sequential(
        sn_linear(in_features, hidden, n_power_iterations),
        nn.LeakyReLU(LEAKY_SLOPE),
        sn_linear(hidden, 1, n_power_iterations),
    )


def _check_pose(name: str, pose: torch.Tensor) -> None:
    if pose.dim() != 3 or pose.shape[1:] != (skeleton.NUM_JOINTS, 3):
        raise ValueError(f"{name}: pose must be (B, {skeleton.NUM_JOINTS}, 3) mm, got {tuple(pose.shape)}")


class KCSLayer(nn.Module):
    """Kinematic chain space: bone Gram matrix Ψ = BᵀB of a pose (RepNet's KCS layer on the hand skeleton).

    With a pose P ``(21, 3)`` per sample and C ``(21, 20)`` = ``skeleton.incidence_matrix()`` (+1 child, −1 parent),
    the bone matrix is B = Pᵀ·C ``(3, 20)`` (column k = bone k, parent → child) and Ψ = BᵀB ``(20, 20)``:
    diagonal = squared bone lengths, off-diagonal = inner products of bone pairs (their angles). Ψ is symmetric,
    invariant to translation of the pose, and in the squared units of its input.

    Shapes: ``(B, 21, 3)`` → ``(B, 20, 20)``.
    """

    def __init__(self) -> None:
        super().__init__()
        # Derived from the skeleton every time (non-persistent), like the GCN adjacency.
        self.register_buffer("incidence", torch.from_numpy(skeleton.incidence_matrix()), persistent=False)

    def forward(self, pose: torch.Tensor) -> torch.Tensor:
        """Ψ ``(B, 20, 20)`` from joints ``(B, 21, 3)``."""
        _check_pose("KCSLayer", pose)
        bones = torch.matmul(pose.transpose(1, 2), self.incidence)  # (B, 3, 20) = Pᵀ·C
        return torch.matmul(bones.transpose(1, 2), bones)


class MultiSourceCritic(nn.Module):
    """The paper's conditional, multi-source critic: image feature ⊕ pose ⊕ KCS bone features → score.

    Streams (each ``Linear → LeakyReLU(0.2) → ResidualFC``, spectrally normalised):
      - image: features ``(B, F)`` → ``(B, feature_hidden)``;
      - pose: the pose / ``coord_scale_mm`` flattened ``(B, 63)`` → ``(B, hidden)``;
      - KCS: Ψ of the scaled pose, its upper triangle with the diagonal (210 of the 400 values; the rest repeat
        them since Ψ is symmetric), or all 400 when ``kcs_triu=False`` → ``(B, kcs_hidden)``.
    Concatenated → ``Linear(·, hidden) → LeakyReLU → Linear(hidden, 1)``.

    Whether the image feature carries gradient back into the backbone is the training stage's choice (detach it
    there to keep the critic from shaping the encoder).

    Args:
        feature_dim: width F of the image feature.
        hidden: width of the pose stream and of the head.
        kcs_hidden: width of the KCS stream.
        feature_hidden: width of the image-feature stream.
        coord_scale_mm: mm per network unit for the pose (and hence Ψ in units of coord_scale_mm²).
        kcs_triu: feed only the upper triangle of Ψ.
        n_power_iterations: spectral-norm power iterations per forward in train mode.

    Shapes:
        ``forward(pose (B, 21, 3) mm, features (B, F)) → score (B,)``.
    """

    def __init__(
        self,
        feature_dim: int,
        hidden: int = 256,
        kcs_hidden: int = 512,
        feature_hidden: int = 256,
        coord_scale_mm: float = 100.0,
        kcs_triu: bool = True,
        n_power_iterations: int = 1,
    ) -> None:
        super().__init__()
        if coord_scale_mm <= 0:
            raise ValueError(f"MultiSourceCritic: coord_scale_mm must be > 0, got {coord_scale_mm}")
        self.feature_dim = feature_dim
        self.coord_scale_mm = float(coord_scale_mm)
        self.kcs = KCSLayer()
        n = skeleton.NUM_BONES
        if kcs_triu:
            rows, cols = torch.triu_indices(n, n)
            index = rows * n + cols  # positions in the row-major flattened Ψ
        else:
            index = torch.arange(n * n)
        self.register_buffer("kcs_index", index, persistent=False)
        self.feature_stream = _stream(feature_dim, feature_hidden, n_power_iterations)
        self.pose_stream = _stream(3 * skeleton.NUM_JOINTS, hidden, n_power_iterations)
        self.kcs_stream = _stream(self.kcs_index.numel(), kcs_hidden, n_power_iterations)
        self.head = _head(feature_hidden + hidden + kcs_hidden, hidden, n_power_iterations)

    def forward(self, pose: torch.Tensor, features: torch.Tensor | None = None) -> torch.Tensor:
        """Score ``(B,)`` of poses ``(B, 21, 3)`` mm conditioned on image features ``(B, F)``."""
        _check_pose("MultiSourceCritic", pose)
        if features is None:
            raise ValueError(
                "MultiSourceCritic: features (B, F) are required (it is conditioned on the image); "
                "use the single-source critic for a pose-only critic"
            )
        if features.dim() != 2 or features.shape != (pose.shape[0], self.feature_dim):
            raise ValueError(
                f"MultiSourceCritic: features must be (B, feature_dim) = ({pose.shape[0]}, {self.feature_dim}), "
                f"got {tuple(features.shape)}"
            )
        p = pose / self.coord_scale_mm
        psi = self.kcs(p).flatten(1)[:, self.kcs_index]
        h = torch.cat([self.feature_stream(features), self.pose_stream(p.flatten(1)), self.kcs_stream(psi)], dim=-1)
        return self.head(h).squeeze(-1)


class SingleSourceCritic(nn.Module):
    """Pose-only critic (the single-source ablation): the multi-source critic's pose stream and head, nothing else.

    Args:
        feature_dim: accepted for a uniform constructor (``build_critic``) and ignored.
        hidden: width of the pose stream and of the head.
        coord_scale_mm: mm per network unit for the pose.
        n_power_iterations: spectral-norm power iterations per forward in train mode.

    Shapes:
        ``forward(pose (B, 21, 3) mm, features ignored) → score (B,)``.
    """

    def __init__(
        self, feature_dim: int = 0, hidden: int = 256, coord_scale_mm: float = 100.0, n_power_iterations: int = 1
    ) -> None:
        super().__init__()
        if coord_scale_mm <= 0:
            raise ValueError(f"SingleSourceCritic: coord_scale_mm must be > 0, got {coord_scale_mm}")
        self.coord_scale_mm = float(coord_scale_mm)
        self.pose_stream = _stream(3 * skeleton.NUM_JOINTS, hidden, n_power_iterations)
        self.head = _head(hidden, hidden, n_power_iterations)

    def forward(self, pose: torch.Tensor, features: torch.Tensor | None = None) -> torch.Tensor:
        """Score ``(B,)`` of poses ``(B, 21, 3)`` mm; ``features`` is ignored."""
        _check_pose("SingleSourceCritic", pose)
        return self.head(self.pose_stream((pose / self.coord_scale_mm).flatten(1))).squeeze(-1)


#: The critic classes by kind (``model.critic``).
CRITIC_CLASSES: dict[str, type[nn.Module]] = {"multi": MultiSourceCritic, "single": SingleSourceCritic}


def build_critic(kind: str, feature_dim: int, *, options_key: str = "critic_options", **kwargs: Any) -> nn.Module:
    """The critic by name: ``"multi"`` → ``MultiSourceCritic``, ``"single"`` → ``SingleSourceCritic``.

    ``kwargs`` go to the constructor. For ``"single"`` the multi-source-only keys (``kcs_hidden``,
    ``feature_hidden``, ``kcs_triu``) are dropped, so one critic config serves both kinds of the ablation; any other
    key is a :class:`~handpose.errors.ConfigError` naming ``<options_key>.<key>`` (the stage passes the full config
    path, ``stage.adversarial.module.critic_options``), the allowed keys and the closest one.
    """
    if kind not in CRITIC_CLASSES:
        raise ConfigError(
            f"build_critic: kind must be one of {CRITIC_KINDS}, got {kind!r} "
            "(the critic kind in the model config; 'single' is the pose-only ablation)"
        )
    options = select_options(kwargs, CRITIC_CLASSES, kind, options_key, fixed=("feature_dim",))
    return CRITIC_CLASSES[kind](feature_dim, **options)
