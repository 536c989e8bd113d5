"""How much of the annotation gap can stage II's deformation remove, as a function of how good the prior is?

``python benchmarks/deformation_headroom.py RUN [--angles 0,10,20,40] [--epochs 20] [--out FILE.json]
[--deformation gcn|fc] [--option KEY=VALUE ...] [--seed S]``

RUN is a finished ``python -m handpose.train`` run on the synthetic data (its ``.hydra/config.yaml`` and its stage-I
checkpoint ``prior/checkpoints/best.ckpt``). The script renders nothing new: it reads the run's synthetic cache with
both label sets (``labels=annotated``, the keypoints as a dataset annotates them, and ``labels=model``, the hand
model's own joints), runs the stage-I network once over the un-augmented train and test splits, and then trains the
run's own deformation module (``model.deformation`` with ``model.deformation_options``, L_pose, Adam) on frozen
inputs, target = the annotated keypoints, for these inputs (``--deformation`` and ``--option`` change the module's
kind and options, YAML values, e.g. ``--option node_identity=true``; ``--seed`` its initialisation and batch order):

- ``rotated θ``: the hand model's exact joints turned about the wrist by θ degrees about a random axis (one draw per
  sample, fixed): a prior whose only error is its global orientation, the largest part of a weak prior's error
  (its Procrustes-aligned error is far below its root-relative one), and still an exact hand; ``θ = 0`` is an
  exact prior, where the deformation only has to learn the annotation convention. No image feature.
- ``prior``: the real stage-I prior with its image feature.

For each input it prints the test EPE against the annotated keypoints before and after the deformation, its
orientation error against the model joints (10th/50th/90th percentile of the angle of the rotation about the wrist
that best aligns each hand, and the EPE left once that rotation is applied), its EPE against the model joints, and
the EPE an exact correction of the convention alone reaches (the convention applied to the input hand,
:mod:`handpose.oracle`; for a turned exact hand, the annotated keypoints turned alike). The convention's cost is
before − that, the deformation's gain before − after; a gain above the cost means the deformation also removes part
of the input's own error. An exact correction does not reach the input's EPE against the model joints: the
annotated keypoints lie farther from their root (the wrist crease), so the same orientation error costs more there. It answers whether the embedded benchmark's refinement is too weak or its
prior too poor to show the paper's mechanism (He & Hu, Table 2: the deformation takes STB from 24.15 to 5.12 mm).
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

import numpy as np
import torch
import yaml
from hydra.utils import instantiate
from omegaconf import OmegaConf
from smplx.lbs import batch_rodrigues

from handpose.data.datamodule import HandDataset
from handpose.errors import ConfigError
from handpose.losses import pose_loss
from handpose.metrics.functional import epe_mean, joint_errors
from handpose.metrics.protocols import proper_rotation
from handpose.models.deformation import build_deformation
from handpose.oracle import annotate_hands, convention_of, prior_outputs
from handpose.utils.config import register_resolvers


def _labels(cfg, labels: str, split: str) -> tuple[HandDataset, torch.Tensor]:
    data_cfg = copy.deepcopy(cfg.data)
    data_cfg.reader_options.labels = labels
    dm = instantiate(data_cfg, _convert_="all")
    ds = HandDataset(dm._main_records(split), dm._builder(False), False)
    return ds, torch.stack([ds[i]["joints3d"] for i in range(len(ds))])


def _random_turns(n: int, degrees: float, seed: int) -> torch.Tensor:
    """``n`` rotations ``(n, 3, 3)`` by ``degrees`` about uniformly random axes."""
    axis = torch.randn(n, 3, generator=torch.Generator().manual_seed(seed))
    axis = axis / axis.norm(dim=-1, keepdim=True)
    return batch_rodrigues(axis * (degrees * np.pi / 180.0))


def _epe(a: torch.Tensor, b: torch.Tensor) -> float:
    """The benchmark's EPE (mean over joints of each joint's mean error, every joint counted), mm."""
    return float(epe_mean(joint_errors(a, b)))


def orientation_errors(x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per hand, the angle (degrees) of the rotation about the root that best turns ``x`` onto ``y`` (Kabsch, proper
    rotations; both ``(N, 21, 3)`` root-relative), and the EPE (mm) of ``x`` after that turn: how much of an error is
    orientation."""
    x, y = x.double() - x[:, :1].double(), y.double() - y[:, :1].double()
    rot, _ = proper_rotation(y.mT @ x)
    cos = ((rot.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    turned = x @ rot.mT
    return torch.rad2deg(torch.arccos(cos)), torch.linalg.vector_norm(turned - y, dim=-1).mean(-1)


def fit(cfg, train: dict, test: dict, epochs: int, lr: float, use_features: bool, seed: int = 0) -> float:
    """Train the run's deformation on frozen (input, feature) → annotated; the test EPE after."""
    torch.manual_seed(seed)
    net = build_deformation(str(cfg.model.deformation), train["f"].shape[1],
                            **OmegaConf.to_container(cfg.model.deformation_options, resolve=True))  # fmt: skip
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    valid = torch.ones(64, 21, dtype=torch.bool)

    def forward(part: dict, idx: torch.Tensor) -> torch.Tensor:
        x = part["x"][idx]
        f = part["f"][idx] if use_features else torch.zeros_like(part["f"][idx])
        out = x + net(x, f)
        return out - out[:, :1]

    n = len(train["x"])
    for _ in range(epochs):
        net.train()
        perm = torch.randperm(n)
        for i in range(0, n - 63, 64):
            idx = perm[i : i + 64]
            loss = pose_loss(forward(train, idx), train["y"][idx], valid)
            opt.zero_grad()
            loss.backward()
            opt.step()
    net.eval()
    with torch.no_grad():
        return _epe(forward(test, torch.arange(len(test["x"]))), test["y"])


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--angles", default="0,10,20,40", help="orientation errors θ in degrees")
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--seed", type=int, default=0, help="the deformation's initialisation and batch order")
    parser.add_argument("--deformation", default=None, help="the deformation's kind (default: the run's)")
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                        help="a deformation option over the run's (repeatable; the value is YAML)")  # fmt: skip
    args = parser.parse_args(argv)
    register_resolvers()
    cfg = OmegaConf.load(args.run / ".hydra" / "config.yaml")
    if args.deformation:
        cfg.model.deformation = args.deformation
    for item in args.option:
        key, sep, value = item.partition("=")
        if not sep or not key:
            sys.exit(f"deformation_headroom: --option {item!r} must be KEY=VALUE (e.g. node_identity=true)")
        cfg.model.deformation_options[key] = yaml.safe_load(value)
    try:  # the kind and options checked now, with the check fit() meets, not after the minutes of the prior pass
        build_deformation(str(cfg.model.deformation), 1,
                          **OmegaConf.to_container(cfg.model.deformation_options, resolve=True))  # fmt: skip
    except ConfigError as err:
        sys.exit(f"deformation_headroom: {err}")
    if cfg.data.name != "synthetic":
        sys.exit(f"deformation_headroom: {args.run} trained on {cfg.data.name!r}; it needs the synthetic data "
                 "(both label sets)")
    ckpt = args.run / "prior" / "checkpoints" / "best.ckpt"
    if not ckpt.is_file():
        sys.exit(f"deformation_headroom: no stage-I checkpoint at {ckpt} (a finished run with stage prior)")
    module = instantiate(cfg.stage.prior.module, _convert_="all")
    module.load_weights_from(str(ckpt))
    module.eval()
    convention = convention_of(OmegaConf.to_container(cfg.data.reader_options, resolve=True) or {})
    parts = {}
    for split in ("train", "test"):
        ds, annotated = _labels(cfg, "annotated", split)
        _, model = _labels(cfg, "model", split)
        out = prior_outputs(module, ds)
        feats, prior = out["features"], out["joints3d"]
        # the prior's hands with the convention applied exactly (handpose.oracle)
        hands = annotate_hands(prior.double().numpy(), out["vertices"].double().numpy(), out["betas"].double().numpy(),
                               convention)  # fmt: skip
        parts[split] = {"f": feats, "p": prior, "y": annotated, "m": model, "o": torch.from_numpy(hands).float()}
    rows = []
    inputs = [f"rotated {float(a):g}" for a in args.angles.split(",") if a.strip()] + ["prior"]
    for name in inputs:
        for k, part in enumerate(parts.values()):
            if name == "prior":
                part["x"], part["x_exact"] = part["p"], part["o"]
            else:
                turn = _random_turns(len(part["m"]), float(name.split()[1]), seed=k)
                # the convention commutes with a turn about the root: the exact correction of a turned exact hand
                # is the annotated keypoints turned
                part["x"], part["x_exact"] = part["m"] @ turn.mT, part["y"] @ turn.mT
        te = parts["test"]
        before, ideal = _epe(te["x"], te["y"]), _epe(te["x"], te["m"])
        oracle = _epe(te["x_exact"], te["y"])
        after = fit(cfg, parts["train"], te, args.epochs, args.lr, use_features=name == "prior", seed=args.seed)
        angles, turned = orientation_errors(te["x"], te["m"])
        q = [float(v) for v in torch.quantile(angles, torch.tensor([0.1, 0.5, 0.9], dtype=angles.dtype))]
        rows.append({"input": name, "input_vs_model_joints": ideal, "before": before, "after": after,
                     "exact_convention": oracle, "convention_cost": before - oracle, "gain": before - after,
                     # its orientation error against the model joints, and its EPE there once that is turned away
                     "orientation_deg_p10_p50_p90": q, "orientation_over_90deg": float((angles > 90).double().mean()),
                     "turned_vs_model_joints": float(turned.mean())})  # fmt: skip
        print(f"{name:>12}: input vs model joints {ideal:6.2f} mm | vs annotated: before {before:6.2f}, "
              f"after the deformation {after:6.2f}, with the convention applied exactly {oracle:6.2f} | "
              f"convention's cost {before - oracle:5.2f}, "
              f"gain {before - after:5.2f} | orientation error p10/p50/p90 {q[0]:.1f}/{q[1]:.1f}/{q[2]:.1f} deg, "
              f"turned onto the model joints {float(turned.mean()):.2f} mm", flush=True)  # fmt: skip
    result = {"run": str(args.run), "epochs": args.epochs, "lr": args.lr, "seed": args.seed,
              "deformation": str(cfg.model.deformation),
              "deformation_options": OmegaConf.to_container(cfg.model.deformation_options, resolve=True),
              "label_gap_test_mm": _epe(parts["test"]["y"], parts["test"]["m"]), "rows": rows}  # fmt: skip
    if args.out:
        args.out.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
