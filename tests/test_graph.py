"""Graph layers and deformation modules: Kipf layer vs a hand-written reference, block structure, zero start."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest
import torch
from torch import nn

from handpose.hand import skeleton
from handpose.models.deformation import DeformationFC, DeformationGCN, build_deformation
from handpose.models.graph import GraphConv, GraphResBlock


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _neighbours_from_parents() -> list[list[int]]:
    """Neighbour lists built from the parent list alone (independent of skeleton.adjacency)."""
    nbrs: list[list[int]] = [[] for _ in range(21)]
    for child, parent in enumerate(skeleton.PARENTS):
        if parent >= 0:
            nbrs[child].append(parent)
            nbrs[parent].append(child)
    return nbrs


def _reference_graph_conv(
    x: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor,
    mode: str,
    edge_weight: Callable[[int, int], torch.Tensor] | None = None,
) -> torch.Tensor:
    """out_i = Σ_{j ∈ N(i) ∪ {i}} w_ij (x_j W_ij) + b, with w_ij from the degrees (self-loop included), node by
    node; W_ij = ``edge_weight(i, j)`` where given, else ``weight`` on every edge."""
    nbrs = _neighbours_from_parents()
    deg = [len(n) + 1 for n in nbrs]
    out = torch.zeros(x.shape[0], 21, weight.shape[1], dtype=x.dtype)
    for i in range(21):
        for j in [i] + nbrs[i]:
            w = 1.0 / math.sqrt(deg[i] * deg[j]) if mode == "symmetric" else 1.0 / deg[i]
            out[:, i] += w * (x[:, j] @ (edge_weight(i, j) if edge_weight is not None else weight))
    return out + bias


def _kipf_layer(weight: torch.Tensor, bias: torch.Tensor, mode: str) -> GraphConv:
    """Kipf's layer (float64) with the given W and b."""
    layer = GraphConv(weight.shape[0], weight.shape[1], adjacency=mode).double()
    with torch.no_grad():
        layer.weight.copy_(weight)
        layer.bias.copy_(bias)
    return layer


def test_hand_degrees_known():
    # Wrist joins 5 fingers, fingertips have only their parent, every other joint a parent and a child.
    deg = [len(n) for n in _neighbours_from_parents()]
    assert deg[0] == 5
    assert all(deg[t] == 1 for t in skeleton.FINGERTIPS)
    assert sum(deg) == 2 * 20


@pytest.mark.parametrize("mode", ["symmetric", "row"])
def test_graph_conv_matches_hand_written_reference(mode):
    # float64 everywhere except Â, which the skeleton gives in float32: hence the 1e-6 tolerance.
    layer = GraphConv(5, 7, adjacency=mode).double()
    with torch.no_grad():
        layer.bias.normal_()
    x = torch.randn(3, 21, 5, dtype=torch.float64)
    expected = _reference_graph_conv(x, layer.weight.detach(), layer.bias.detach(), mode)
    torch.testing.assert_close(layer(x), expected, rtol=1e-6, atol=1e-6)
    # The other matmul order (used when the width grows) must give the same answer.
    wide = GraphConv(5, 11, adjacency=mode).double()
    torch.testing.assert_close(
        wide(x), _reference_graph_conv(x, wide.weight.detach(), wide.bias.detach(), mode), rtol=1e-6, atol=1e-6
    )


@pytest.mark.parametrize("mode", ["symmetric", "row"])
def test_a_self_weight_acts_on_the_self_loops_alone(mode):
    """``self_weight``: ``D X W_self + (Â − D) X W + b`` against the hand-written loop; with ``W_self = W`` it is
    Kipf's layer; with ``W = 0`` each node's output is its own input alone, scaled by its self-loop's weight."""
    layer = GraphConv(5, 7, adjacency=mode, self_weight=True).double()
    with torch.no_grad():
        layer.bias.normal_()
    x = torch.randn(3, 21, 5, dtype=torch.float64)
    w, w_self, b = layer.weight.detach(), layer.weight_self.detach(), layer.bias.detach()
    deg = [len(n) + 1 for n in _neighbours_from_parents()]
    own = 1.0 / torch.tensor(deg, dtype=torch.float64)[:, None]  # Â's diagonal, symmetric and row alike
    # the reference layer with W on every edge, minus its self-loop term, plus the self-loop term with W_self
    want = _reference_graph_conv(x, w, b, mode) - own * (x @ w) + own * (x @ w_self)
    torch.testing.assert_close(layer(x), want, rtol=1e-6, atol=1e-6)
    with torch.no_grad():
        layer.weight_self.copy_(w)
    torch.testing.assert_close(layer(x), _kipf_layer(w, b, mode)(x), rtol=1e-6, atol=1e-6)
    with torch.no_grad():
        layer.weight.zero_()
    y = layer(x)
    x2 = x.clone()
    x2[:, 1:] = torch.randn_like(x2[:, 1:])  # every node but the wrist changed: the wrist's output is not
    torch.testing.assert_close(layer(x2)[:, 0], y[:, 0], rtol=0, atol=0)


@pytest.mark.parametrize("mode", ["symmetric", "row"])
@pytest.mark.parametrize("self_weight", [False, True])
def test_directed_gives_the_children_their_own_weight(mode, self_weight):
    """``directed``: the edges from a joint to its children (from ``skeleton.PARENTS``) take W_child, the parent's
    edge (and the self-loop, unless ``self_weight``) W, node by node against a hand-written loop; with every weight
    equal it is Kipf's layer; with W = W_self = 0 a joint's output no longer depends on its parent's input."""
    layer = GraphConv(5, 7, adjacency=mode, self_weight=self_weight, directed=True).double()
    with torch.no_grad():
        layer.bias.normal_()
    x = torch.randn(3, 21, 5, dtype=torch.float64)
    w, w_child, b = layer.weight.detach(), layer.weight_child.detach(), layer.bias.detach()
    w_self = layer.weight_self.detach() if self_weight else w
    def edge_weight(i: int, j: int) -> torch.Tensor:
        return w_self if j == i else (w_child if skeleton.PARENTS[j] == i else w)

    want = _reference_graph_conv(x, w, b, mode, edge_weight)
    torch.testing.assert_close(layer(x), want, rtol=1e-6, atol=1e-6)
    with torch.no_grad():
        layer.weight_child.copy_(w)
        if self_weight:
            layer.weight_self.copy_(w)
    torch.testing.assert_close(layer(x), _kipf_layer(w, b, mode)(x), rtol=1e-6, atol=1e-6)
    with torch.no_grad():
        layer.weight.zero_()
        if self_weight:
            layer.weight_self.zero_()
    y = layer(x)
    x2 = x.clone()
    x2[:, 5] = torch.randn_like(x2[:, 5])  # index MCP, the parent of index PIP (6) and a child of the wrist (0)
    y2 = layer(x2)
    torch.testing.assert_close(y2[:, 6], y[:, 6], rtol=0, atol=0)  # its child's output: untouched
    assert (y2[:, 0] - y[:, 0]).abs().max() > 1e-3  # its parent's output: moved


def test_normalisations_as_specified():
    # Â is float32 (from the skeleton module): tolerances are float32-level.
    sym = GraphConv(1, 1, adjacency="symmetric").adj.double()
    row = GraphConv(1, 1, adjacency="row").adj.double()
    deg = torch.tensor([len(n) + 1 for n in _neighbours_from_parents()], dtype=torch.float64)
    # Row: D̃^-1(A+I) has rows summing to 1 (a weighted mean of the neighbourhood); not symmetric.
    torch.testing.assert_close(row.sum(dim=1), torch.ones(21, dtype=torch.float64), rtol=0, atol=1e-6)
    assert not torch.allclose(row, row.T)
    # Symmetric: D̃^-½(A+I)D̃^-½ is symmetric with top eigenvalue 1 and eigenvector √deg.
    torch.testing.assert_close(sym, sym.T)
    torch.testing.assert_close(sym @ deg.sqrt(), deg.sqrt(), rtol=1e-6, atol=1e-6)
    assert torch.linalg.eigvalsh(sym).max().item() == pytest.approx(1.0, abs=1e-6)
    # Wrist self-weight: 1/6 in both (degree 5 + self-loop).
    assert sym[0, 0].item() == pytest.approx(1 / 6) and row[0, 0].item() == pytest.approx(1 / 6)
    # The adjacency is not saved in checkpoints.
    assert "adj" not in GraphConv(2, 2).state_dict()


def test_graph_conv_rejects_wrong_shape():
    with pytest.raises(ValueError, match=r"\(\.\.\., 21, 4\)"):
        GraphConv(4, 2)(torch.randn(2, 20, 4))
    with pytest.raises(ValueError, match="adjacency"):
        GraphConv(4, 2, adjacency="laplacian")


@pytest.mark.parametrize("norm", ["batch", "layer", "group", "none"])
def test_res_block_shapes_and_skip(norm):
    proj = GraphResBlock(12, 16, norm=norm)
    same = GraphResBlock(16, 16, norm=norm, dropout=0.1)
    assert isinstance(proj.skip, GraphConv) and (proj.skip.in_features, proj.skip.out_features) == (12, 16)
    assert isinstance(same.skip, nn.Identity)
    x = torch.randn(4, 21, 12)
    assert proj(x).shape == (4, 21, 16)
    assert same(proj(x)).shape == (4, 21, 16)


def test_res_block_order_of_operations():
    # With norm "none" the block must be σ(g₂(σ(g₁ x))) + skip(x): activation inside the branch, none after the sum.
    block = GraphResBlock(6, 8, norm="none")
    x = torch.randn(2, 21, 6)
    expected = torch.relu(block.conv2(torch.relu(block.conv1(x)))) + block.skip(x)
    torch.testing.assert_close(block(x), expected)
    assert (block(x) < 0).any()  # the skip can be negative: no ReLU after the addition


def test_batch_norm_is_over_channels():
    # In train mode, BatchNorm's output has zero mean per channel over the batch *and* the 21 nodes.
    block = GraphResBlock(4, 4, norm="batch")
    h = block.norm1(block.conv1(torch.randn(5, 21, 4) * 3 + 2))
    torch.testing.assert_close(h.mean(dim=(0, 1)), torch.zeros(4), atol=1e-5, rtol=0)
    assert block.norm1.norm.num_features == 4


def _inputs(batch: int = 4, feature_dim: int = 32) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.randn(batch, 21, 3) * 60.0, torch.randn(batch, feature_dim).relu()


@pytest.mark.parametrize(
    "module",
    [
        lambda: DeformationGCN(32, hidden=32, num_blocks=2, feature_reduce=16),
        lambda: DeformationGCN(32, hidden=32, num_blocks=1, feature_reduce=None, norm="layer"),
        lambda: DeformationGCN(32, hidden=32, num_blocks=2, feature_reduce=16, self_weight=True, directed=True),
        lambda: DeformationFC(32, hidden=64, num_layers=3, feature_reduce=16),
    ],
)
def test_deformation_starts_at_prior_and_last_layer_learns(module):
    model = module()
    prior, features = _inputs()
    delta = model(prior, features)
    assert delta.shape == (4, 21, 3)
    assert torch.equal(delta, torch.zeros_like(delta))
    assert torch.equal(prior + delta, prior)
    target = prior + torch.randn_like(prior)
    ((prior + delta - target) ** 2).mean().backward()
    assert model.head.weight.grad.abs().sum() > 0
    assert model.head.bias.grad.abs().sum() > 0


@pytest.mark.parametrize("kind", ["gcn", "fc"])
def test_deformation_can_fit_a_toy_target(kind):
    # Target Δ: pull every joint 10 mm towards the wrist plus a feature-dependent x offset.
    model = build_deformation(kind, 8, hidden=32, feature_reduce=8)
    prior, features = _inputs(batch=16, feature_dim=8)
    target = -0.1 * (prior - prior[:, :1]) + 5.0 * features[:, :1, None] * torch.tensor([1.0, 0.0, 0.0])
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(60):
        loss = ((model(prior, features) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]
    assert max(losses) < 2.0 * losses[0]  # the zero-initialised head does not overshoot on the first steps


def test_deformation_gcn_depends_on_features_and_checks_shapes():
    model = DeformationGCN(8, hidden=16, num_blocks=1, feature_reduce=4)
    with torch.no_grad():
        model.head.weight.normal_()  # leave the zero start so the output can depend on anything
    model.eval()
    prior, features = _inputs(feature_dim=8)
    assert not torch.allclose(model(prior, features), model(prior, features + 1.0))
    with pytest.raises(ValueError, match="feature_dim"):
        model(prior, torch.randn(4, 9))
    with pytest.raises(ValueError, match=r"\(B, 21, 3\)"):
        model(prior[:, :20], features)


def test_build_deformation_rejects_unknown_kind():
    assert isinstance(build_deformation("gcn", 8, hidden=16, num_blocks=1), DeformationGCN)
    assert isinstance(build_deformation("fc", 8), DeformationFC)
    with pytest.raises(ValueError, match=r"'gcn', 'fc'.*'mlp'"):
        build_deformation("mlp", 8)


def test_node_identity_tells_equivalent_joints_apart():
    # The five fingers are the same chain on the graph (wrist → 4 joints), and the image feature is the same at every
    # node: with the same coordinates at every joint, a graph convolution that shares its weights over the nodes
    # gives every finger the same output, so it cannot learn finger-specific offsets; the one-hot joint index can.
    prior = torch.zeros(8, 21, 3)
    features = torch.randn(8, 16)
    target = torch.zeros(8, 21, 3)
    target[:, list(skeleton.FINGERTIPS), 0] = torch.tensor([-20.0, -10.0, 0.0, 10.0, 20.0])  # mm, one per finger
    fitted = {}
    for identity in (False, True):
        torch.manual_seed(0)
        model = DeformationGCN(16, hidden=32, num_blocks=2, feature_reduce=8, norm="layer", node_identity=identity)
        assert torch.equal(model(prior, features), torch.zeros(8, 21, 3))  # still starts at the prior exactly
        opt = torch.optim.Adam(model.parameters(), lr=1e-2)
        for _ in range(300):
            loss = ((model(prior, features) - target) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            fitted[identity] = model(prior, features)[:, list(skeleton.FINGERTIPS), 0]
    # without it the tips are one output, exactly (to float rounding), whatever the training: the best it can do is
    # their mean offset, 0 mm
    assert (fitted[False] - fitted[False][:, :1]).abs().max() < 1e-3
    assert fitted[False].abs().max() < 1.0
    # with it every tip reaches its own offset (the mean |offset| is 12 mm)
    assert (fitted[True] - target[:, list(skeleton.FINGERTIPS), 0]).abs().mean() < 3.0


def test_node_identity_is_a_gcn_option_the_fc_ablation_ignores():
    model = build_deformation("gcn", 8, hidden=16, num_blocks=1, node_identity=True)
    assert model.node_identity and model.blocks[0].conv1.in_features == 3 + 64 + 21
    assert "node_ids" not in model.state_dict()  # fixed, not a checkpointed weight
    assert isinstance(build_deformation("fc", 8, node_identity=True), DeformationFC)


def test_a_gcn_learns_bone_directions_with_the_spatial_partition():
    """Target Δ_j = 10 mm along the unit bone vector from j's parent to j (random joints, no image feature). Kipf's
    layer sums a joint's parent and child with one weight, so a middle joint's output cannot separate the two
    directions; with the self-loops and the children on weights of their own (``self_weight`` + ``directed``,
    ST-GCN's spatial partition) the two-block GCN learns it (measured: 0.71 of the offset left for Kipf's layer,
    0.24 with ``self_weight``, 0.31 with ``directed``, 0.07 with both)."""
    parents = torch.tensor([max(p, 0) for p in skeleton.PARENTS])
    gen = torch.Generator().manual_seed(0)

    def data(n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = torch.randn(n, 21, 3, generator=gen) * 30
        bone = x - x[:, parents]
        unit = bone / bone.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        unit[:, 0] = 0.0
        return x, torch.zeros(n, 8), 10.0 * unit

    def fit(**options: bool) -> float:
        torch.manual_seed(0)
        net = DeformationGCN(8, hidden=64, num_blocks=2, feature_reduce=4, norm="none", **options)
        opt = torch.optim.Adam(net.parameters(), lr=3e-3)
        for _ in range(400):
            x, f, y = data(64)
            loss = (net(x, f) - y).norm(dim=-1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
        x, f, y = data(512)
        with torch.no_grad():
            return float((net(x, f) - y).norm(dim=-1)[:, 1:].mean() / 10.0)

    assert fit() > 0.5
    assert fit(directed=True, self_weight=True) < 0.15


def test_pose_context_reaches_joints_beyond_the_receptive_field():
    """One block and the head are three graph convolutions: the thumb tip is eight edges from the little-finger
    tip, so without ``pose_context`` its Δ cannot depend on that tip's coordinate, and with it (the whole pose at
    every node) it does; the zero start holds either way."""
    prior, features = _inputs(feature_dim=8)
    moved = prior.clone()
    moved[:, 20] += 25.0  # the little-finger tip
    for context in (False, True):
        model = DeformationGCN(8, hidden=16, num_blocks=1, feature_reduce=4, pose_context=context).eval()
        assert torch.equal(model(prior, features), torch.zeros(4, 21, 3))
        with torch.no_grad():
            model.head.weight.normal_()
        thumb_tip = (model(moved, features) - model(prior, features))[:, 4]
        assert (thumb_tip.abs().max() > 1e-4) == context
    assert model.blocks[0].conv1.in_features == 3 + 4 + 63
