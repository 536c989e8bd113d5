"""Pieces: the dense GCN vs torch_geometric, the hand-model layer vs smplx, the critic step vs the generator step,
and the renderer's rasteriser vs a whole synthetic sample.

* ``pieces.gcn``: :class:`~handpose.models.deformation.DeformationGCN` (dense normalised adjacency Â, batched
  matmuls) vs the same network built from ``torch_geometric.nn.GCNConv`` on one disjoint graph of B·21 nodes (the
  way PyG batches graphs), with the dense network's weights copied; the outputs are checked to agree (float64)
  before anything is timed. Forward (eval, no grad) and a training step (forward + backward + Adam), both vs
  ``GCNConv`` and vs ``GCNConv(cached=True)``.
* ``pieces.hand_model``: :class:`~handpose.hand.hand_model.HandModel` vs ``smplx.MANO`` forward (no grad) on the
  same MANO-format file: the embedded model's arrays written as a MANO pickle, and a MANO-layout file of random
  arrays (the official file cannot ship; :func:`random_mano_arrays`, the layout of the tests' fake MANO file).
  The meshes are checked to agree before timing.
* ``pieces.critic_vs_generator``: stage III's critic update (``n_critic`` steps on detached poses) vs its generator
  update (forward of the generator + supervised and adversarial loss + backward + step), in the plain loop.
* ``pieces.render``: ``render_mesh`` alone vs a complete synthetic sample (pose, background, raster, shading, noise)
  at the configured render size, one process.
* ``pieces.adam.<stage>``: the optimiser step(s) of one training batch with the stage's Adam as it builds it (the
  fused update with its layout guard, given channels-last tensors as memory-order views,
  :func:`~handpose.stages.base.adam`) vs the same optimisers with the multi-tensor ``foreach`` update, and (in the
  notes) PyTorch's CPU default, the per-parameter loop; ``pieces.adam.<stage>.views``: the same update vs torch's
  fused Adam handed the channels-last tensors themselves. Same parameters, gradients and state (the values agree
  to float rounding, a test checks).
"""

from __future__ import annotations

import copy
import pickle
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf
from torch import nn

from handpose.bench import common
from handpose.bench.core import Context, Unit, figure, interleave, interleave_calls, median, skipped, timed_side
from handpose.hand import skeleton

# ----------------------------------------------------------------------------------------------------------------
# Dense GCN vs torch_geometric
# ----------------------------------------------------------------------------------------------------------------


def batched_edge_index(batch: int) -> torch.Tensor:
    """Edges of ``batch`` disjoint copies of the skeleton, both directions: ``(2, batch · 40)`` long."""
    child = torch.tensor([c for c, _ in skeleton.BONES])
    parent = torch.tensor([p for _, p in skeleton.BONES])
    one = torch.stack([torch.cat([child, parent]), torch.cat([parent, child])])  # (2, 40)
    offsets = torch.arange(batch).repeat_interleave(one.shape[1]) * skeleton.NUM_JOINTS
    return one.repeat(1, batch) + offsets


def _gcnconv_from(dense: nn.Module, cached: bool) -> nn.Module:
    """A ``GCNConv`` (symmetric D̃^-½(A+I)D̃^-½, self-loops added) with ``dense``'s weight and bias."""
    from torch_geometric.nn import GCNConv

    if dense.adjacency != "symmetric":
        raise ValueError("pieces.gcn: GCNConv implements the symmetric normalisation only; use adjacency='symmetric'")
    conv = GCNConv(dense.in_features, dense.out_features, cached=cached)
    with torch.no_grad():
        conv.lin.weight.copy_(dense.weight.T)  # PyG's Linear stores (out, in); GraphConv stores Kipf's (in, out)
        conv.bias.copy_(dense.bias)
    return conv


def _norm_from(dense_norm: nn.Module) -> nn.Module:
    """The inner norm of a ``NodeNorm``, copied (BatchNorm1d over the node list ``(B·21, C)`` has the same statistics
    as over ``(B, C, 21)``)."""
    inner = dense_norm.norm
    if not isinstance(inner, (nn.BatchNorm1d, nn.Identity)):
        raise TypeError(
            f"pieces.gcn: only norm='batch' or 'none' has a node-list twin here, got {type(inner).__name__}"
        )
    twin = type(inner)(inner.num_features) if isinstance(inner, nn.BatchNorm1d) else nn.Identity()
    twin.load_state_dict(inner.state_dict())
    return twin


class PygResBlock(nn.Module):
    """``GraphResBlock`` on a node list ``(N, C)`` with ``GCNConv`` layers, weights copied from a dense block."""

    def __init__(self, dense: nn.Module, cached: bool) -> None:
        from handpose.models.graph import GraphConv

        super().__init__()
        self.conv1 = _gcnconv_from(dense.conv1, cached)
        self.norm1 = _norm_from(dense.norm1)
        self.conv2 = _gcnconv_from(dense.conv2, cached)
        self.norm2 = _norm_from(dense.norm2)
        self.skip = _gcnconv_from(dense.skip, cached) if isinstance(dense.skip, GraphConv) else None

    def forward(self, x: torch.Tensor, edge_index: torch.Tensor) -> torch.Tensor:
        h = torch.relu(self.norm1(self.conv1(x, edge_index)))
        h = torch.relu(self.norm2(self.conv2(h, edge_index)))
        return h + (self.skip(x, edge_index) if self.skip is not None else x)


class PygDeformationGCN(nn.Module):
    """``DeformationGCN`` rebuilt from ``GCNConv`` on one disjoint graph of B·21 nodes, weights copied."""

    def __init__(self, dense: nn.Module, cached: bool = False) -> None:
        super().__init__()
        self.coord_scale_mm = dense.coord_scale_mm
        self.feature_reduce = nn.Linear(dense.feature_reduce.in_features, dense.feature_reduce.out_features)
        self.feature_reduce.load_state_dict(dense.feature_reduce.state_dict())
        self.blocks = nn.ModuleList(PygResBlock(b, cached) for b in dense.blocks)
        self.output_norm = (
            _norm_from(dense.output_norm) if not isinstance(dense.output_norm, nn.Identity) else nn.Identity()
        )
        self.head = _gcnconv_from(dense.head, cached)

    def forward(self, prior: torch.Tensor, features: torch.Tensor, edge_index: torch.Tensor) -> torch.Tensor:
        batch = prior.shape[0]
        f = self.feature_reduce(features).repeat_interleave(skeleton.NUM_JOINTS, dim=0)  # (B·21, F')
        x = torch.cat([prior.reshape(-1, 3) / self.coord_scale_mm, f], dim=-1)
        for block in self.blocks:
            x = block(x, edge_index)
        out = self.head(self.output_norm(x), edge_index) * self.coord_scale_mm
        return out.view(batch, skeleton.NUM_JOINTS, 3)


def have_pyg() -> str | None:
    """None when torch_geometric imports, else why not."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # PyG warns about torch.jit.script at import time
            import torch_geometric.nn  # noqa: F401
    except Exception as e:  # noqa: BLE001 - any import failure means: not usable here
        return f"torch_geometric is not importable ({type(e).__name__}: {e})"
    return None


def gcn_timings(batch: int, feature_dim: int, repeats: int, warmup: int, **options: Any) -> dict[str, Any]:
    """Forward and training-step milliseconds of the dense GCN and its PyG twins, interleaved; plus the float64
    agreement check. Used by ``pieces.gcn`` and ``benchmarks/bench_gcn.py``."""
    from handpose.models.deformation import DeformationGCN

    torch.manual_seed(0)
    dense = DeformationGCN(feature_dim, **options)
    with torch.no_grad():
        # The head starts at zero, which would make any two networks "agree": small random weights instead
        dense.head.weight.normal_(std=0.02)
        dense.head.bias.normal_(std=0.1)
    models = {"dense": dense, "pyg": PygDeformationGCN(dense), "pyg_cached": PygDeformationGCN(dense, cached=True)}
    prior = torch.randn(batch, skeleton.NUM_JOINTS, 3) * 50.0
    features = torch.randn(batch, feature_dim).relu()
    target = torch.randn(batch, skeleton.NUM_JOINTS, 3)
    edge_index = batched_edge_index(batch)

    def run(name: str, model: nn.Module | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        m, p, f = model or models[name], prior.to(dtype), features.to(dtype)
        return m(p, f) if name == "dense" else m(p, f, edge_index)

    # Same function? On float64 copies in train mode; Â is stored in float32 by the skeleton, PyG normalises in
    # float64: ~1e-7 relative, far below the 1e-4 mm allowed.
    outputs = {name: run(name, copy.deepcopy(m).double().train(), torch.float64) for name, m in models.items()}
    diffs = {}
    for name in ("pyg", "pyg_cached"):
        diffs[name] = float((outputs[name] - outputs["dense"]).abs().max())
        if diffs[name] > 1e-4:
            raise AssertionError(
                f"pieces.gcn: {name} differs from dense by {diffs[name]:.3g} mm (> 1e-4); the copy is wrong"
            )
    optimizers = {name: torch.optim.Adam(m.parameters(), lr=1e-4) for name, m in models.items()}

    def forward_only(name: str) -> None:
        models[name].eval()
        with torch.no_grad():
            run(name)

    def train_step(name: str) -> None:
        models[name].train()
        loss = ((run(name) - target) ** 2).mean()
        optimizers[name].zero_grad(set_to_none=True)
        loss.backward()
        optimizers[name].step()

    fns = {f"{n}:fwd": (lambda n=n: forward_only(n)) for n in models}
    fns.update({f"{n}:train": (lambda n=n: train_step(n)) for n in models})
    times = interleave_calls(fns, repeats, warmup)
    return {"times": times, "max_abs_diff_mm": diffs, "output_scale_mm": float(outputs["dense"].abs().max())}


def run_gcn(ctx: Context) -> list[dict[str, Any]]:
    reason = have_pyg()
    titles = {
        "train_vs_pyg": "dense GCN vs torch_geometric GCNConv, training step",
        "train_vs_pyg_cached": "dense GCN vs GCNConv(cached=True), training step",
        "fwd_vs_pyg": "dense GCN vs torch_geometric GCNConv, forward",
        "fwd_vs_pyg_cached": "dense GCN vs GCNConv(cached=True), forward",
    }
    if reason:
        return [
            skipped(ctx, f"pieces.gcn.{k}", t, f"skipped: {reason}", unit_id="pieces.gcn") for k, t in titles.items()
        ]
    cfg = common.ctx_config(ctx)
    from handpose.models.backbone import FEATURE_DIMS

    feature_dim = FEATURE_DIMS[str(cfg.model.backbone)]
    options = OmegaConf.to_container(cfg.model.deformation_options)
    batch = ctx.pick(16, 64, 64)
    repeats, warmup = ctx.pick(2, 15, 30), ctx.pick(1, 3, 5)
    res = gcn_timings(batch, feature_dim, repeats, warmup, **options)
    t = res["times"]
    settings = {"batch": batch, "feature_dim": feature_dim, **options, "threads": torch.get_num_threads()}
    notes = [
        f"same function: max |PyG − dense| = {res['max_abs_diff_mm']['pyg']:.1e} mm (float64, outputs up to "
        f"{res['output_scale_mm']:.0f} mm)"
    ]
    out = []
    for key, title in titles.items():
        what, ref = key.split("_vs_")
        kind = "fwd" if what == "fwd" else "train"
        label = "forward (eval, no grad)" if kind == "fwd" else "forward + backward + Adam"
        out.append(
            figure(
                ctx,
                f"pieces.gcn.{key}",
                title,
                timed_side(f"dense Â ({label})", t[f"dense:{kind}"], "ms"),
                timed_side(
                    f"{'GCNConv(cached=True)' if ref.endswith('cached') else 'GCNConv'} ({label})",
                    t[f"{ref}:{kind}"],
                    "ms",
                ),
                repeats,
                "dense time / torch_geometric time",
                "lower",
                settings=settings,
                notes=notes,
                unit_id="pieces.gcn",
                warmup=warmup,
            )
        )
    return out


# ----------------------------------------------------------------------------------------------------------------
# Hand-model layer vs smplx
# ----------------------------------------------------------------------------------------------------------------

from handpose.hand.mano_io import random_mano_arrays  # noqa: E402


def hand_model_timings(batch: int, repeats: int, warmup: int, source: str) -> dict[str, Any]:
    """HandModel vs smplx.MANO forward ms on one MANO-format file: ``source`` = ``"embedded"`` (the embedded model's
    arrays as a MANO pickle) or ``"random"`` (:func:`random_mano_arrays`). Used by ``pieces.hand_model`` and
    ``benchmarks/bench_hand_model.py``."""
    import smplx

    from handpose.hand.embedded import build_embedded_model
    from handpose.hand.hand_model import HandModel

    arrays = dict(build_embedded_model()) if source == "embedded" else random_mano_arrays()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "MANO_RIGHT.pkl"
        with open(path, "wb") as fh:
            pickle.dump(arrays, fh, protocol=2)
        with common.quiet():  # smplx prints a warning about the 10 shape coefficients
            ref = smplx.MANO(
                str(path), is_rhand=True, use_pca=True, num_pca_comps=10, flat_hand_mean=False, batch_size=batch
            )
            if source == "embedded":
                ours = HandModel(source="embedded", use_pca=True, num_pca_comps=10)
            else:
                ours = HandModel(source="mano", path=str(path), use_pca=True, num_pca_comps=10)
    g = torch.Generator().manual_seed(0)
    orient, pose = torch.randn(batch, 3, generator=g), torch.randn(batch, 10, generator=g)
    betas = torch.randn(batch, 10, generator=g)
    with torch.no_grad():
        diff = float(
            (
                ours(orient, pose, betas).vertices
                - ref(global_orient=orient, hand_pose=pose, betas=betas).vertices * 1000.0
            )
            .abs()
            .max()
        )
        times = interleave_calls(
            {
                "handpose": lambda: ours(orient, pose, betas),
                "smplx": lambda: ref(global_orient=orient, hand_pose=pose, betas=betas),
            },
            repeats,
            warmup,
        )
    return {"times": times, "max_vertex_diff_mm": diff, "vertices": ours.num_vertices}


def run_hand_model(ctx: Context) -> list[dict[str, Any]]:
    try:
        import smplx  # noqa: F401
    except ImportError as e:
        return [
            skipped(
                ctx,
                f"pieces.hand_model.{k}",
                "hand-model layer vs smplx.MANO",
                f"skipped: smplx not importable ({e})",
                unit_id="pieces.hand_model",
            )
            for k in ("embedded", "random_mano")
        ]
    batch = ctx.pick(16, 64, 64)
    repeats, warmup = ctx.pick(3, 25, 50), ctx.pick(1, 3, 5)
    out = []
    for key, source, what in (
        ("embedded", "embedded", "the embedded model's arrays as a MANO pickle"),
        ("random_mano", "random", "a MANO-layout file of random arrays"),
    ):
        res = hand_model_timings(batch, repeats, warmup, source)
        if res["max_vertex_diff_mm"] > 1e-2:
            raise AssertionError(
                f"pieces.hand_model: HandModel and smplx.MANO meshes differ by "
                f"{res['max_vertex_diff_mm']:.3g} mm on {what}"
            )
        out.append(
            figure(
                ctx,
                f"pieces.hand_model.{key}",
                f"hand-model layer vs smplx.MANO forward ({what})",
                timed_side("handpose HandModel", res["times"]["handpose"], "ms"),
                timed_side("smplx.MANO", res["times"]["smplx"], "ms"),
                repeats,
                "HandModel time / smplx.MANO time",
                "lower",
                settings={"batch": batch, "vertices": res["vertices"], "pca_components": 10, "grad": False},
                notes=[f"same mesh: max |difference| = {res['max_vertex_diff_mm']:.1e} mm"],
                unit_id="pieces.hand_model",
                warmup=warmup,
            )
        )
    return out


# ----------------------------------------------------------------------------------------------------------------
# Critic step vs generator step
# ----------------------------------------------------------------------------------------------------------------


def run_critic_vs_generator(ctx: Context) -> list[dict[str, Any]]:
    cfg = common.ctx_config(ctx)
    batches = common.training_batches(ctx, cfg, ctx.pick(4, 8, 8))
    precision = common.precision_of(cfg, "adversarial")
    with common.quiet():
        module = common.build_stage(cfg, "adversarial")
    loop = common.PlainLoop(module, precision)
    module.train()
    state = {"i": 0, "pred": None}

    def forward_and_generator() -> None:
        batch = batches[state["i"] % len(batches)]
        state["i"] += 1
        with loop.autocast():
            pred = module(module._image(batch))
            state["pred"], state["batch"] = pred, batch
            loop.generator_update(pred, batch)

    def critic() -> None:
        if state["pred"] is None:
            forward_and_generator()
        with loop.autocast():
            loop.critic_update(state["pred"], state["batch"])

    repeats, warmup = ctx.pick(3, 10, 20), ctx.pick(1, 2, 3)
    times = interleave_calls({"generator": forward_and_generator, "critic": critic}, repeats, warmup)
    settings = {
        "batch": common.batch_size(batches[0]),
        "n_critic": int(module.hparams.n_critic),
        "critic": str(module.hparams.critic),
        "precision": precision,
    }
    return [
        figure(
            ctx,
            "pieces.critic_vs_generator",
            "stage III: critic update vs generator update",
            timed_side(
                f"critic update ({settings['n_critic']} step(s) on detached poses, fp32)", times["critic"], "ms"
            ),
            timed_side("generator update (forward + losses + backward + step)", times["generator"], "ms"),
            repeats,
            "critic time / generator time per batch",
            "lower",
            settings=settings,
            warmup=warmup,
            notes=[
                "the generator side includes the forward pass both updates share (the critic reads its detached output)"
            ],
        )
    ]


# ----------------------------------------------------------------------------------------------------------------
# Renderer
# ----------------------------------------------------------------------------------------------------------------


def render_timings(size: int, n: int, repeats: int, warmup: int) -> dict[str, Any]:
    """Per image ms of complete synthetic samples and of ``render_mesh`` alone, interleaved (``benchmarks/
    bench_render.py`` too)."""
    from handpose.data.render import random_lighting, render_mesh
    from handpose.data.synthetic import SyntheticConfig, SyntheticGenerator

    gen = SyntheticGenerator(SyntheticConfig(image_size=size))
    rng = np.random.default_rng(0)
    bg = np.zeros((size, size, 3), np.uint8)
    with torch.no_grad():
        out = gen.model(torch.zeros(1, 3), torch.zeros(1, 45))
    verts = out.vertices[0].numpy().astype(np.float64) + [0, 0, 450.0]
    K = np.array([[350.0 * size / 256, 0, size / 2], [0, 350.0 * size / 256, size / 2], [0, 0, 1]])
    light = random_lighting(rng)
    counter = iter(range(10**9))
    masks: list[float] = []

    def samples() -> float:
        t0 = time.perf_counter()
        for _ in range(n):
            masks.append(float(gen.sample("train", next(counter))["mask"].mean()))
        return (time.perf_counter() - t0) * 1e3 / n

    def raster() -> float:
        t0 = time.perf_counter()
        for _ in range(n):
            render_mesh(verts, gen.faces, K, (size, size), bg, np.array([0.8, 0.6, 0.5]), light)
        return (time.perf_counter() - t0) * 1e3 / n

    times = interleave({"sample": samples, "raster": raster}, repeats, warmup)
    return {"times": times, "faces": int(len(gen.faces)), "mean_mask_fraction": float(np.mean(masks))}


def run_render(ctx: Context) -> list[dict[str, Any]]:
    cfg = common.ctx_config(ctx)
    size = int(cfg.data.reader_options.get("image_size", 128)) if cfg.data.name == "synthetic" else 128
    n, repeats, warmup = ctx.pick(2, 6, 10), ctx.pick(2, 3, 5), ctx.pick(0, 1, 1)
    res = render_timings(size, n, repeats, warmup)
    t = res["times"]
    return [
        figure(
            ctx,
            "pieces.render",
            f"synthetic renderer at {size} px: rasteriser alone vs a complete sample",
            timed_side("render_mesh (raster + shading of one mesh)", t["raster"], "ms/image"),
            timed_side("complete sample (pose, background, raster, shading, noise, labels)", t["sample"], "ms/image"),
            repeats,
            "render_mesh time / complete-sample time (the rasteriser's share)",
            "none",
            settings={"size": size, "faces": res["faces"], "images_per_repeat": n, "processes": 1},
            notes=[
                f"complete samples: {1e3 / median(t['sample']):.0f} images/s, render_mesh alone "
                f"{1e3 / median(t['raster']):.0f}/s; mean hand-mask fraction {res['mean_mask_fraction']:.3f}"
            ],
            warmup=warmup,
        )
    ]


# ----------------------------------------------------------------------------------------------------------------
# Adam: the stages' fused update vs the multi-tensor and per-parameter ones
# ----------------------------------------------------------------------------------------------------------------

#: The ways ``torch.optim.Adam`` updates: (figure side, group settings). ``views`` is the stages' own
#: (:func:`handpose.stages.base.adam`: the fused kernel given channels-last tensors as memory-order views).
ADAM_UPDATES = {
    "views": {"fused": True, "foreach": False},
    "fused": {"fused": True, "foreach": False},
    "foreach": {"fused": False, "foreach": True},
    "loop": {"fused": False, "foreach": False},
}


def with_update(opt: torch.optim.Optimizer, update: str) -> torch.optim.Optimizer:
    """A copy of ``opt`` on the same parameters with its state, its update set to ``update`` (:data:`ADAM_UPDATES`),
    and the layout guard of :func:`handpose.stages.base.adam` where it is fused."""
    from handpose.stages.base import _MemoryOrderAdam, match_layouts

    cls = _MemoryOrderAdam if update == "views" else torch.optim.Adam
    twin = cls([{**g, **ADAM_UPDATES[update]} for g in opt.param_groups], **ADAM_UPDATES[update])
    twin.load_state_dict(opt.state_dict())
    for group in twin.param_groups:
        group.update(ADAM_UPDATES[update])
    if ADAM_UPDATES[update]["fused"]:
        twin.register_step_pre_hook(match_layouts)
    return twin


def run_adam(ctx: Context, stage: str) -> list[dict[str, Any]]:
    cfg = common.ctx_config(ctx)
    batches = common.training_batches(ctx, cfg, 1)
    with common.quiet():
        module = common.build_stage(cfg, stage)
    loop = common.PlainLoop(module, common.precision_of(cfg, stage))
    loop.step(batches[0])  # gradients and optimiser state, as after a first step
    steps = [int(module.hparams.n_critic) if i else 1 for i in range(len(loop.optimizers))]  # stage III: n_critic
    sides = {name: [with_update(o, name) for o in loop.optimizers] for name in ADAM_UPDATES}

    def stepper(opts: list[torch.optim.Optimizer]) -> Any:
        return lambda: [o.step() for o, n in zip(opts, steps) for _ in range(n)]

    repeats, warmup = ctx.pick(3, 8, 15), ctx.pick(1, 2, 3)
    with torch.no_grad():
        times = interleave_calls({name: stepper(opts) for name, opts in sides.items()}, repeats, warmup)
    settings = {"stage": stage, "optimizers": len(loop.optimizers), "steps_per_batch": steps,
                "parameters": sum(p.numel() for o in loop.optimizers for g in o.param_groups for p in g["params"]),
                "channels_last_encoder": bool(module.hparams.channels_last)}  # fmt: skip
    ours = "fused=True, channels-last tensors as memory-order views, with the layout guard (the stages' update)"
    torchs = "fused=True with the layout guard (torch's own, which copies each channels-last gradient)"
    return [
        figure(
            ctx,
            f"pieces.adam.{stage}",
            f"stage {stage}: Adam's fused update (the stages') vs the multi-tensor (foreach) update",
            timed_side(ours, times["views"], "ms/batch"),
            timed_side("foreach=True (the stages' update under 16-mixed)", times["foreach"], "ms/batch"),
            repeats,
            "optimiser time per training batch, fused / foreach",
            "lower",
            settings=settings,
            notes=[
                (
                    f"per-parameter loop (PyTorch's CPU default): {median(times['loop']):.1f} ms/batch; the stages' "
                    f"update {median(times['views']) / median(times['loop']):.3f}× of it"
                )
            ],
            warmup=warmup,
            unit_id=f"pieces.adam.{stage}",
        ),
        figure(
            ctx,
            f"pieces.adam.{stage}.views",
            f"stage {stage}: the fused kernel given memory-order views vs given the channels-last tensors themselves",
            timed_side(ours, times["views"], "ms/batch"),
            timed_side(torchs, times["fused"], "ms/batch"),
            repeats,
            "optimiser time per training batch, views / torch's fused",
            "lower",
            settings=settings,
            warmup=warmup,
            unit_id=f"pieces.adam.{stage}",
        ),
    ]


UNITS = [
    Unit("pieces.gcn", run_gcn, "dense GCN vs torch_geometric GCNConv"),
    Unit("pieces.hand_model", run_hand_model, "HandModel vs smplx.MANO"),
    Unit("pieces.critic_vs_generator", run_critic_vs_generator, "stage III critic update vs generator update"),
    Unit("pieces.render", run_render, "renderer: rasteriser vs complete sample"),
    *[Unit(f"pieces.adam.{s}", lambda ctx, s=s: run_adam(ctx, s), f"stage {s}: Adam fused vs foreach")
      for s in common.STAGES],  # fmt: skip
]
