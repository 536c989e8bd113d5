"""Deformation modules: learn the residual Δ that turns the hand-model prior into the refined pose, P̂ = P̃ + Δ.

``DeformationGCN`` is the paper's residual graph network on the skeleton; ``DeformationFC`` is the
fully connected ablation of the "GCN vs FC deformation" table. Both start at Δ = 0 exactly (zero-initialised last
layer), so stage II begins exactly at the stage-I prior (a choice of this project, not taken from the paper).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from handpose.errors import ConfigError
from handpose.hand import skeleton
from handpose.models.graph import GraphConv, GraphResBlock, NodeNorm, make_activation
from handpose.utils.schema import select_options

DEFORMATION_KINDS = ("gcn", "fc")


def sample_at_joints(maps: list[torch.Tensor], joints2d: torch.Tensor, image_size: int) -> torch.Tensor:
    """Each map's features at each joint: ``(B, 21, ΣC)`` from maps ``(B, C, h, w)`` of a square ``image_size`` px
    crop and joints ``(B, 21, 2)`` in that crop's pixels (pixel centres at integers, the image spanning
    ``[−0.5, S − 0.5)``).

    Bilinear, with the map taken to cover the crop (a map cell ``k`` of ``w`` is centred on crop pixel
    ``(k + 0.5) · S / w − 0.5``), ``grid_sample`` with ``align_corners=False`` and ``border`` padding: a joint
    outside the crop reads the nearest edge. Computed in float32; the sampling positions carry no gradient (they
    are where the prior puts the joints, not something the deformation's loss should move).
    """
    grid = ((2.0 * joints2d.detach().float() + 1.0) / float(image_size) - 1.0)[:, :, None, :]
    parts = [
        F.grid_sample(m.float(), grid, mode="bilinear", padding_mode="border", align_corners=False)[..., 0].mT
        for m in maps
    ]
    return torch.cat(parts, dim=-1)


def _check_joint_features(name: str, joint_features: torch.Tensor | None, batch: int, dim: int) -> None:
    if dim == 0:
        if joint_features is not None:
            raise ValueError(f"{name}: joint_features given to a module built with joint_feature_dim=0")
        return
    if joint_features is None or tuple(joint_features.shape) != (batch, skeleton.NUM_JOINTS, dim):
        got = None if joint_features is None else tuple(joint_features.shape)
        raise ValueError(
            f"{name}: joint_features must be (B, {skeleton.NUM_JOINTS}, joint_feature_dim) = "
            f"({batch}, {skeleton.NUM_JOINTS}, {dim}), got {got}"
        )


def _check_inputs(name: str, prior_joints: torch.Tensor, features: torch.Tensor, feature_dim: int) -> None:
    if prior_joints.dim() != 3 or prior_joints.shape[1:] != (skeleton.NUM_JOINTS, 3):
        raise ValueError(
            f"{name}: prior_joints must be (B, {skeleton.NUM_JOINTS}, 3) mm, got {tuple(prior_joints.shape)}"
        )
    if features.dim() != 2 or features.shape[1] != feature_dim or features.shape[0] != prior_joints.shape[0]:
        raise ValueError(
            f"{name}: features must be (B, feature_dim) = ({prior_joints.shape[0]}, {feature_dim}), got "
            f"{tuple(features.shape)}; feature_dim must match the backbone's output width"
        )


class DeformationGCN(nn.Module):
    """Residual graph network that predicts the deformation Δ of the prior joints.

    Each node's input is its prior coordinate divided by ``coord_scale_mm`` (so it is O(1)) concatenated with the
    image feature, optionally reduced by a ``Linear(F, feature_reduce)``, and broadcast to all 21 nodes:
    ``(B, 21, 3 + F')``. Then ``num_blocks`` ``GraphResBlock``s: the first maps ``3 + F' → hidden`` (so its skip is
    the paper's GCN projection), the rest ``hidden → hidden`` (identity skips). With ``output_norm`` the residual
    stream then goes through one more ``NodeNorm`` (no activation). An output ``GraphConv(hidden, 3)`` whose weight
    and bias are exactly zero at initialisation gives Δ / ``coord_scale_mm``; the result is scaled back to mm. The
    last layer still receives gradients at step 0 (its input is non-zero); the layers below it get theirs from the
    first update on.

    ``output_norm`` is not in the paper (which gives no widths or norms). Without it the head sees the sum of
    ``num_blocks`` non-negative ReLU branches, so its gradients tend to share a sign and Adam's first steps on the
    zero-initialised head move every joint by about ``lr · hidden · |h|`` units: with hidden 128 and lr 1e-3 a toy
    fit overshoots to 5–60× its initial loss before it recovers. Normalising the stream first keeps that within
    2× and reaches a lower loss in the same steps (on four toy targets, 60 Adam steps: e.g. a fixed per-joint
    offset falls to 0.46 instead of 0.78 of its initial loss). Set ``output_norm=False`` for the plain paper stack.

    Args:
        feature_dim: width F of the image feature (2048 for ResNet-50).
        hidden: node channels of the residual blocks.
        num_blocks: number of ``GraphResBlock``s (≥ 1).
        feature_reduce: width F' of the linear feature bottleneck, or ``None`` to feed the feature unchanged.
        norm: normalisation inside the blocks: ``"batch"``, ``"layer"``, ``"group"``, ``"none"``.
        coord_scale_mm: mm per network unit for the coordinates in and the Δ out.
        dropout: dropout inside each block.
        adjacency: Â normalisation, ``"symmetric"`` or ``"row"``.
        activation: activation inside the blocks.
        output_norm: normalise the residual stream (with ``norm``) before the output layer.
        node_identity: append a one-hot joint index (21 channels) to every node's input. A graph convolution shares
            its weights over the nodes, and the image feature is the same at every node, so without it a node tells
            which joint it is only from its prior coordinate and its neighbours'; with it the first layer has a
            learnable input per joint, and a joint-specific offset (an annotation convention's, or a joint's
            position read from the image feature) is one set of weights away. Not in the paper (which gives no
            layer details); the same limit is why SemGCN learns a weight per edge and the Modulated GCN a
            modulation vector per node (Zhao et al., CVPR 2019; Zou & Tang, ICCV 2021). Measured on this
            project's benchmark it did not help (docs/benchmark.md); off by default.
        joint_feature_dim: width C of per-joint image features (``joint_features`` of :meth:`forward`: the encoder's
            maps sampled where the prior puts each joint, :func:`sample_at_joints`), or 0 for none (the paper's
            Eq. 5 gives every node the same global feature). Set by the stage from ``model.joint_features``.
        joint_feature_reduce: width of the linear map (shared by the nodes) that each joint's features pass through
            before they join its node's input.
        self_weight: every graph convolution with its own weight for the self-loops (SemGCN's layer,
            :class:`~handpose.models.graph.GraphConv`): a joint's own input then reaches its Δ without being blended
            with its neighbours'. Not in the paper, whose graph convolution is Kipf's.
        directed: every graph convolution with its own weight for a joint's children, apart from its parent
            (:class:`~handpose.models.graph.GraphConv`; with ``self_weight`` ST-GCN's spatial partition): a joint
            can then tell the direction to its parent from the direction to its child. Not in the paper.
        pose_context: every node's input also holds the whole prior pose (its 63 coordinates / ``coord_scale_mm``,
            the same at every node, as the image feature is), so a joint's Δ can depend on where every other joint
            is without passing through the layers' neighbourhoods (the FC ablation sees the whole pose by
            construction). Not in the paper.

    Shapes:
        ``forward(prior_joints (B, 21, 3) mm, features (B, F), joint_features (B, 21, C) or None) → delta
        (B, 21, 3) mm``.
    """

    def __init__(
        self,
        feature_dim: int,
        hidden: int = 128,
        num_blocks: int = 4,
        feature_reduce: int | None = 64,
        norm: str = "batch",
        coord_scale_mm: float = 100.0,
        dropout: float = 0.0,
        adjacency: str = "symmetric",
        activation: str = "relu",
        output_norm: bool = True,
        node_identity: bool = False,
        joint_feature_dim: int = 0,
        joint_feature_reduce: int = 64,
        self_weight: bool = False,
        directed: bool = False,
        pose_context: bool = False,
    ) -> None:
        super().__init__()
        if num_blocks < 1:
            raise ValueError(f"DeformationGCN: num_blocks must be ≥ 1, got {num_blocks}")
        if coord_scale_mm <= 0:
            raise ValueError(f"DeformationGCN: coord_scale_mm must be > 0, got {coord_scale_mm}")
        self.feature_dim = feature_dim
        self.coord_scale_mm = float(coord_scale_mm)
        # A linear bottleneck: without it a 2048-d feature would dominate the 3 coordinates in every node and
        # make the first GraphConv (and its projection skip) 30× larger.
        self.feature_reduce: nn.Module = (
            nn.Linear(feature_dim, feature_reduce) if feature_reduce is not None else nn.Identity()
        )
        node_in = 3 + (feature_reduce if feature_reduce is not None else feature_dim)
        self.node_identity = bool(node_identity)
        if self.node_identity:  # a fixed one-hot per joint: the first layer's weights on it are the learnable part
            self.register_buffer("node_ids", torch.eye(skeleton.NUM_JOINTS), persistent=False)
            node_in += skeleton.NUM_JOINTS
        self.pose_context = bool(pose_context)
        if self.pose_context:
            node_in += 3 * skeleton.NUM_JOINTS
        self.joint_feature_dim = _joint_width("DeformationGCN", joint_feature_dim, joint_feature_reduce)
        self.joint_reduce: nn.Module | None = None
        if self.joint_feature_dim:
            self.joint_reduce = nn.Linear(self.joint_feature_dim, joint_feature_reduce)
            node_in += joint_feature_reduce
        widths = [node_in] + [hidden] * num_blocks
        self.blocks = nn.Sequential(
            *(
                GraphResBlock(
                    widths[i], widths[i + 1], norm=norm, activation=activation, dropout=dropout, adjacency=adjacency,
                    self_weight=self_weight, directed=directed,
                )
                for i in range(num_blocks)
            )
        )
        self.output_norm: nn.Module = NodeNorm(norm, hidden) if output_norm else nn.Identity()
        self.head = GraphConv(hidden, 3, adjacency=adjacency, self_weight=self_weight, directed=directed)
        for weight in (self.head.weight, self.head.weight_self, self.head.weight_child):
            if weight is not None:
                nn.init.zeros_(weight)
        nn.init.zeros_(self.head.bias)

    def forward(
        self, prior_joints: torch.Tensor, features: torch.Tensor, joint_features: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Δ ``(B, 21, 3)`` mm from prior joints ``(B, 21, 3)`` mm, image features ``(B, F)`` and, when the module
        has ``joint_feature_dim``, per-joint features ``(B, 21, C)``."""
        _check_inputs("DeformationGCN", prior_joints, features, self.feature_dim)
        b = prior_joints.shape[0]
        _check_joint_features("DeformationGCN", joint_features, b, self.joint_feature_dim)
        f = self.feature_reduce(features)
        coords = prior_joints / self.coord_scale_mm
        parts = [coords, f[:, None, :].expand(-1, skeleton.NUM_JOINTS, -1)]
        if self.node_identity:
            parts.append(self.node_ids.to(f.dtype)[None].expand(b, -1, -1))
        if self.pose_context:
            parts.append(coords.flatten(1)[:, None, :].expand(-1, skeleton.NUM_JOINTS, -1))
        if self.joint_reduce is not None:
            parts.append(self.joint_reduce(joint_features).to(f.dtype))
        nodes = torch.cat(parts, dim=-1)
        return self.head(self.output_norm(self.blocks(nodes))) * self.coord_scale_mm


class DeformationFC(nn.Module):
    """Fully connected ablation of ``DeformationGCN``: the same inputs and output, no graph.

    Input: the flattened prior ``(B, 63)`` / ``coord_scale_mm`` concatenated with the (optionally linearly reduced)
    image feature ``(B, F')``. Then ``num_layers`` Linear layers in all: ``num_layers - 1`` hidden layers
    ``Linear → norm → activation → dropout`` of width ``hidden`` and an output ``Linear(hidden, 63)`` whose weight
    and bias are exactly zero at initialisation, reshaped to ``(B, 21, 3)`` and scaled back to mm.

    Args:
        feature_dim: width F of the image feature.
        hidden: width of the hidden layers.
        num_layers: number of Linear layers including the output layer (≥ 2).
        feature_reduce: width F' of the linear feature bottleneck, or ``None``.
        coord_scale_mm: mm per network unit.
        norm: ``"none"`` (a plain MLP), ``"layer"`` or ``"batch"`` (BatchNorm1d needs training batches of ≥ 2).
        dropout: dropout after each hidden activation.
        activation: activation of the hidden layers.
        joint_feature_dim: width C of per-joint image features (as for :class:`DeformationGCN`), or 0 for none.
        joint_feature_reduce: each joint's features pass through one shared ``Linear(C, joint_feature_reduce)``;
            the 21 results join the input vector.

    Shapes:
        ``forward(prior_joints (B, 21, 3) mm, features (B, F), joint_features (B, 21, C) or None) → delta
        (B, 21, 3) mm``.
    """

    def __init__(
        self,
        feature_dim: int,
        hidden: int = 512,
        num_layers: int = 3,
        feature_reduce: int | None = 64,
        coord_scale_mm: float = 100.0,
        norm: str = "none",
        dropout: float = 0.0,
        activation: str = "relu",
        joint_feature_dim: int = 0,
        joint_feature_reduce: int = 64,
    ) -> None:
        super().__init__()
        if num_layers < 2:
            raise ValueError(f"DeformationFC: num_layers must be ≥ 2 (hidden + output), got {num_layers}")
        if coord_scale_mm <= 0:
            raise ValueError(f"DeformationFC: coord_scale_mm must be > 0, got {coord_scale_mm}")
        norms = {"none": nn.Identity, "layer": nn.LayerNorm, "batch": nn.BatchNorm1d}
        if norm not in norms:
            raise ValueError(f"DeformationFC: norm must be one of {tuple(norms)}, got {norm!r}")
        self.feature_dim = feature_dim
        self.coord_scale_mm = float(coord_scale_mm)
        self.feature_reduce: nn.Module = (
            nn.Linear(feature_dim, feature_reduce) if feature_reduce is not None else nn.Identity()
        )
        width = 3 * skeleton.NUM_JOINTS + (feature_reduce if feature_reduce is not None else feature_dim)
        self.joint_feature_dim = _joint_width("DeformationFC", joint_feature_dim, joint_feature_reduce)
        self.joint_reduce: nn.Module | None = None
        if self.joint_feature_dim:
            self.joint_reduce = nn.Linear(self.joint_feature_dim, joint_feature_reduce)
            width += skeleton.NUM_JOINTS * joint_feature_reduce
        layers: list[nn.Module] = []
        for _ in range(num_layers - 1):
            layers += [
                nn.Linear(width, hidden),
                norms[norm](hidden) if norm != "none" else nn.Identity(),
                make_activation(activation),
                nn.Dropout(dropout) if dropout > 0 else nn.Identity(),
            ]
            width = hidden
        self.mlp = nn.Sequential(*layers)
        self.head = nn.Linear(hidden, 3 * skeleton.NUM_JOINTS)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(
        self, prior_joints: torch.Tensor, features: torch.Tensor, joint_features: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Δ ``(B, 21, 3)`` mm from prior joints ``(B, 21, 3)`` mm, image features ``(B, F)`` and, when the module
        has ``joint_feature_dim``, per-joint features ``(B, 21, C)``."""
        _check_inputs("DeformationFC", prior_joints, features, self.feature_dim)
        _check_joint_features("DeformationFC", joint_features, prior_joints.shape[0], self.joint_feature_dim)
        f = self.feature_reduce(features)
        parts = [prior_joints.flatten(1) / self.coord_scale_mm, f]
        if self.joint_reduce is not None:
            parts.append(self.joint_reduce(joint_features).flatten(1).to(f.dtype))
        x = torch.cat(parts, dim=-1)
        delta = self.head(self.mlp(x)) * self.coord_scale_mm
        return delta.view(-1, skeleton.NUM_JOINTS, 3)


def _joint_width(name: str, joint_feature_dim: int, joint_feature_reduce: int) -> int:
    if joint_feature_dim < 0 or (joint_feature_dim and joint_feature_reduce < 1):
        raise ValueError(
            f"{name}: joint_feature_dim must be ≥ 0 and joint_feature_reduce ≥ 1, got {joint_feature_dim}, "
            f"{joint_feature_reduce}"
        )
    return int(joint_feature_dim)


#: The deformation classes by kind (``model.deformation``).
DEFORMATION_CLASSES: dict[str, type[nn.Module]] = {"gcn": DeformationGCN, "fc": DeformationFC}


def build_deformation(
    kind: str, feature_dim: int, *, options_key: str = "deformation_options", joint_feature_dim: int = 0, **kwargs: Any
) -> nn.Module:
    """The deformation module by name: ``"gcn"`` → ``DeformationGCN``, ``"fc"`` → ``DeformationFC``.

    ``kwargs`` go to the constructor (e.g. ``hidden``, ``num_blocks`` / ``num_layers``, ``norm``). Keys that only
    the other kind takes are dropped, so one config serves both sides of the ablation (as ``build_critic`` does); any
    other key is a :class:`~handpose.errors.ConfigError` naming ``<options_key>.<key>`` (the stages pass the full
    config path, e.g. ``stage.generator.module.deformation_options``), the allowed keys and the closest one.
    """
    if kind not in DEFORMATION_CLASSES:
        raise ConfigError(
            f"build_deformation: kind must be one of {DEFORMATION_KINDS}, got {kind!r} "
            "(the deformation kind in the model config; 'fc' is the FC ablation)"
        )
    options = select_options(kwargs, DEFORMATION_CLASSES, kind, options_key, fixed=("feature_dim", "joint_feature_dim"))
    return DEFORMATION_CLASSES[kind](feature_dim, joint_feature_dim=joint_feature_dim, **options)
