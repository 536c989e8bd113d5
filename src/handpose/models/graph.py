"""Graph layers on the fixed 21-joint hand skeleton: a Kipf graph convolution and the paper's Graph Res-block.

The graph never changes (it is ``handpose.hand.skeleton``'s tree plus self-loops), so the propagation matrix Â is
a dense ``(21, 21)`` buffer and a layer is two batched matmuls. On this CPU that is about 2× faster than
``torch_geometric.nn.GCNConv`` on a disjoint batch graph (``benchmarks/bench_gcn.py``) and needs no PyG.
"""

from __future__ import annotations

import torch
from torch import nn

from handpose.hand import skeleton

ADJACENCY_MODES = ("symmetric", "row")
NORMS = ("batch", "layer", "group", "none")
ACTIVATIONS = ("relu", "leaky_relu", "elu", "gelu", "silu", "none")


class GraphConv(nn.Module):
    """Kipf & Welling graph convolution on the hand skeleton: ``X' = Â X W + b``.

    Â is ``skeleton.normalized_adjacency(adjacency)``: ``"symmetric"`` D̃^-½(A+I)D̃^-½ (Kipf) or ``"row"``
    D̃^-1(A+I) (pygcn/SemGCN); Kipf treats the choice as a hyper-parameter (tkipf/pygcn#47).
    Â is a non-persistent buffer: it follows ``.to(device)`` but stays out of checkpoints, so a checkpoint does
    not pin the graph and always loads against the current skeleton.

    With ``self_weight`` the self-loops get their own weight, as in SemGCN's graph convolution (Zhao et al., CVPR
    2019): ``X' = D X W_self + (Â − D) X W + b`` with ``D = diag(Â)``. Kipf's layer applies one W to a node and its
    neighbours alike, so every output is a fixed blend of the node's and its neighbours' (what a node alone
    carries, e.g. a feature read at its joint, cannot reach its own output undiluted); with W_self it can. At
    ``W_self = W`` the two layers are the same.

    With ``directed`` a node's children (its neighbours farther from the wrist) get a weight of their own,
    W_child, apart from its parent's (the neighbour closer to the wrist, which keeps W): ``X' = (Â − Â_c) X W +
    Â_c X W_child + b``, with Â_c the entries of Â at (joint, child of that joint); with ``self_weight`` as well
    the self-loops take W_self, so the three sets are the "spatial configuration" partition of ST-GCN (Yan et
    al., AAAI 2018: the node, its centripetal and its centrifugal neighbours). Kipf's layer sums parent and
    children with one weight, so a middle joint cannot tell the direction to its parent from the direction to its
    child (a bone's direction, along which a fingertip keypoint moves, is lost in the sum); with W_child it can.
    At ``W_child = W`` the layer is the undirected one.

    Args:
        in_features: channels C_in of every node.
        out_features: channels C_out of every node.
        adjacency: ``"symmetric"`` or ``"row"``.
        bias: add a learnable per-channel bias b ``(C_out,)``.
        self_weight: a separate weight W_self for the self-loops (above); False is Kipf's layer.
        directed: a separate weight W_child for the edges to a node's children (above); False is Kipf's layer.

    Shapes:
        input ``(..., 21, C_in)`` (usually ``(B, 21, C_in)``) → output ``(..., 21, C_out)``.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        adjacency: str = "symmetric",
        bias: bool = True,
        self_weight: bool = False,
        directed: bool = False,
    ) -> None:
        super().__init__()
        if adjacency not in ADJACENCY_MODES:
            raise ValueError(
                f"GraphConv: adjacency must be one of {ADJACENCY_MODES}, got {adjacency!r} "
                "(set model.*.adjacency in the config)"
            )
        if in_features < 1 or out_features < 1:
            raise ValueError(f"GraphConv: in_features and out_features must be ≥ 1, got {in_features}, {out_features}")
        self.in_features = in_features
        self.out_features = out_features
        self.adjacency = adjacency
        adj = torch.from_numpy(skeleton.normalized_adjacency(adjacency))
        self.self_weight = bool(self_weight)
        if self.self_weight:  # Â split into its diagonal D (the self-loops) and the rest
            self.register_buffer("adj_self", adj.diagonal().clone()[:, None], persistent=False)
            adj = adj - torch.diag(adj.diagonal())
        self.directed = bool(directed)
        if self.directed:  # the entries (joint, one of its children) of Â, apart from the rest
            children = torch.zeros_like(adj)
            for child, parent in skeleton.BONES:
                children[parent, child] = 1.0
            self.register_buffer("adj_child", adj * children, persistent=False)
            adj = adj * (1.0 - children)
        self.register_buffer("adj", adj, persistent=False)
        # W is (C_in, C_out) as in Kipf's X W; Glorot init as in Kipf's paper (pygcn#55: with it, row ≈ symmetric).
        self.weight = nn.Parameter(torch.empty(in_features, out_features))
        self.weight_self = nn.Parameter(torch.empty(in_features, out_features)) if self.self_weight else None
        self.weight_child = nn.Parameter(torch.empty(in_features, out_features)) if self.directed else None
        self.bias = nn.Parameter(torch.empty(out_features)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.xavier_uniform_(self.weight)
        if self.weight_self is not None:
            nn.init.xavier_uniform_(self.weight_self)
        if self.weight_child is not None:
            nn.init.xavier_uniform_(self.weight_child)
        if self.bias is not None:
            nn.init.zeros_(self.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., 21, C_in)`` → ``(..., 21, C_out)``."""
        if x.dim() < 2 or x.shape[-2] != skeleton.NUM_JOINTS or x.shape[-1] != self.in_features:
            raise ValueError(
                f"GraphConv: expected input (..., {skeleton.NUM_JOINTS}, {self.in_features}), got {tuple(x.shape)}"
            )
        out = self._propagate(self.adj, x, self.weight)
        if self.weight_child is not None:
            out = out + self._propagate(self.adj_child, x, self.weight_child)
        if self.weight_self is not None:
            out = out + torch.matmul(self.adj_self * x, self.weight_self)
        if self.bias is not None:
            out = out + self.bias
        return out

    def _propagate(self, adj: torch.Tensor, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        """``adj X W``, multiplying by W first when it shrinks the width (adj then acts on fewer channels)."""
        if self.out_features <= self.in_features:
            return torch.matmul(adj, torch.matmul(x, weight))
        return torch.matmul(torch.matmul(adj, x), weight)

    def extra_repr(self) -> str:
        return (
            f"{self.in_features}, {self.out_features}, adjacency={self.adjacency!r}, bias={self.bias is not None}, "
            f"self_weight={self.self_weight}, directed={self.directed}"
        )


class NodeNorm(nn.Module):
    """Normalisation of node features ``(B, 21, C)`` over channels, by kind.

    - ``"batch"``: ``BatchNorm1d(C)`` on ``(B, C, 21)``, statistics over the batch and all 21 nodes (SemGCN).
    - ``"layer"``: ``LayerNorm(C)`` per node.
    - ``"group"``: ``GroupNorm(num_groups, C)`` on ``(B, C, 21)``, statistics per sample over the group's channels
      and all nodes; independent of the batch size.
    - ``"none"``: identity.
    """

    def __init__(self, kind: str, channels: int, num_groups: int = 8) -> None:
        super().__init__()
        if kind not in NORMS:
            raise ValueError(f"NodeNorm: norm must be one of {NORMS}, got {kind!r} (set model.*.norm in the config)")
        self.kind = kind
        if kind == "batch":
            self.norm: nn.Module = nn.BatchNorm1d(channels)
        elif kind == "layer":
            self.norm = nn.LayerNorm(channels)
        elif kind == "group":
            if channels % num_groups != 0:
                raise ValueError(
                    f"NodeNorm: group norm needs channels divisible by num_groups, got {channels} channels and "
                    f"{num_groups} groups; choose a width that is a multiple of {num_groups} or another num_groups"
                )
            self.norm = nn.GroupNorm(num_groups, channels)
        else:
            self.norm = nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, 21, C)`` → ``(B, 21, C)``."""
        if self.kind in ("batch", "group"):
            # Both norms expect channels in dim 1.
            return self.norm(x.transpose(1, 2)).transpose(1, 2)
        return self.norm(x)


def make_activation(name: str) -> nn.Module:
    """An activation module by name: one of ``ACTIVATIONS`` (``leaky_relu`` uses slope 0.2)."""
    table = {
        "relu": lambda: nn.ReLU(),
        "leaky_relu": lambda: nn.LeakyReLU(0.2),
        "elu": lambda: nn.ELU(),
        "gelu": lambda: nn.GELU(),
        "silu": lambda: nn.SiLU(),
        "none": lambda: nn.Identity(),
    }
    if name not in table:
        raise ValueError(f"make_activation: activation must be one of {ACTIVATIONS}, got {name!r}")
    return table[name]()


class GraphResBlock(nn.Module):
    """The paper's Graph Res-block ``X' = N(g(N(g(X)))) + skip(X)`` on the hand skeleton.

    Exactly, with g₁, g₂ ``GraphConv`` layers, N₁, N₂ ``NodeNorm`` and σ the activation::

        h   = Dropout(σ(N₁(g₁(X))))      # C_in  → C_out
        h   = σ(N₂(g₂(h)))               # C_out → C_out
        X'  = h + skip(X)                # no activation after the sum

    i.e. the activation follows each normalisation, both inside the residual branch, as in SemGCN's
    ``_ResGraphConv`` (Zhao et al., CVPR 2019); nothing is applied after the addition, so a stack of blocks
    keeps an identity path. ``skip`` is a ``GraphConv(C_in, C_out)`` (the paper's projection skip) when the widths
    differ and ``nn.Identity`` otherwise (DeepGCNs/SemGCN).

    Args:
        in_features, out_features: node channels C_in, C_out.
        norm: ``"batch"``, ``"layer"``, ``"group"`` or ``"none"`` (see ``NodeNorm``).
        activation: a name from ``ACTIVATIONS``.
        dropout: dropout probability after the first activation.
        adjacency: Â normalisation of every GraphConv in the block (``"symmetric"`` or ``"row"``).
        num_groups: groups for ``norm="group"``.
        self_weight: every ``GraphConv`` of the block with its own self-loop weight (``GraphConv``'s ``self_weight``).
        directed: every ``GraphConv`` of the block with its own weight for the children (``GraphConv``'s
            ``directed``).

    Shapes:
        ``(B, 21, C_in)`` → ``(B, 21, C_out)``.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        norm: str = "batch",
        activation: str = "relu",
        dropout: float = 0.0,
        adjacency: str = "symmetric",
        num_groups: int = 8,
        self_weight: bool = False,
        directed: bool = False,
    ) -> None:
        super().__init__()
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"GraphResBlock: dropout must be in [0, 1), got {dropout}")
        conv = {"adjacency": adjacency, "self_weight": self_weight, "directed": directed}
        self.conv1 = GraphConv(in_features, out_features, **conv)
        self.norm1 = NodeNorm(norm, out_features, num_groups=num_groups)
        self.act1 = make_activation(activation)
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()
        self.conv2 = GraphConv(out_features, out_features, **conv)
        self.norm2 = NodeNorm(norm, out_features, num_groups=num_groups)
        self.act2 = make_activation(activation)
        self.skip: nn.Module = (
            GraphConv(in_features, out_features, **conv) if in_features != out_features else nn.Identity()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, 21, C_in)`` → ``(B, 21, C_out)``."""
        h = self.dropout(self.act1(self.norm1(self.conv1(x))))
        h = self.act2(self.norm2(self.conv2(h)))
        return h + self.skip(x)
