"""Lightning CLI entry point for evaluation: ``python -m handpose.evaluate {validate,test,predict}``.

Every training run writes ``RUN/<stage>/eval.yaml``; then

    python -m handpose.evaluate test --config RUN/prior/eval.yaml --ckpt_path RUN/prior/checkpoints/best.ckpt

reproduces that run's test numbers and writes ``results.json`` (every protocol, labelled), ``pck_<units>.{csv,png}``,
``samples.png`` (best / worst / random predictions over the image, with a 3D view) and ``predictions.npz`` into
``--out_dir`` (default ``RUN/<stage>/eval``). Options after ``--config`` override it, e.g. another dataset or protocol:
``--data.name stb --data.root /data/STB --data.protocol root_scale --data.eval_protocols '[root_scale, procrustes]'``.
A ``--data.name`` other than the config's drops the config's ``reader_options``, ``split_reader_options`` and
``num_samples`` (they belong to the other dataset's reader); give the new dataset's own after it.

``--dataset NAME`` replaces the run's data settings with ``conf/data/NAME.yaml`` (the protocols included), e.g.
``--dataset dexter_object --data.root /data/dexter+object`` evaluates a model trained elsewhere on D+O's fingertips.

``predict`` runs on ``--data.name images --data.root FOLDER`` (optionally ``--data.reader_options '{boxes: b.json}'``,
see :mod:`handpose.data.folder`) and writes ``predictions.json`` (21 joints per hand in image pixels and
root-relative camera-frame mm, and a ``skipped`` list of the files that could not be decoded or are truncated, with
the reason) and overlay PNGs. Boxes matter: the model was trained on crops around the hand's joints; without boxes
the crop is the whole picture. On the 300 synthetic test renders the default run's stage I has a mean 2D error of
7.9 px with tight boxes and 28.6 px without. Keep ``--config`` first and ``--ckpt_path`` after it: later arguments win.

The stage class is read from the checkpoint; its hyper-parameters come from the checkpoint (loaded with
``weights_only=True``). An ``eval.yaml`` written by another stage than the checkpoint's, a missing ``--config`` or
``--ckpt_path`` file, or a file that is not a handpose checkpoint stops the command before LightningCLI parses
anything, with one ``error: ...`` line (exit status 2; ``HANDPOSE_VERBOSE=1`` shows the traceback).
"""

from __future__ import annotations

import inspect
import re
import sys
from pathlib import Path
from typing import Any

from lightning.pytorch.cli import LightningCLI

from handpose.data.datamodule import HandDataModule
from handpose.errors import ConfigError, InputFileError
from handpose.stages import STAGES, HandPoseStage, read_checkpoint, stage_class_for, stage_name
from handpose.utils.cli import run_cli
from handpose.utils.config import register_resolvers

register_resolvers()

#: Reader settings that belong to one dataset, and their empty values: set when ``--data.name`` switches dataset.
READER_RESET = {"reader_options": {}, "split_reader_options": {}, "num_samples": None}


def checkpoint_stage(path: str) -> tuple[type[HandPoseStage], dict[str, Any]]:
    """The stage class that wrote ``path`` and its hyper-parameters (one ``weights_only`` load); a missing file or
    one that is not a handpose stage checkpoint raises :class:`~handpose.stages.CheckpointError`."""
    return read_checkpoint(path, "--ckpt_path")


def _arg(argv: list[str], name: str) -> str | None:
    """The value of the last ``name VALUE`` / ``name=VALUE`` in ``argv`` (later arguments win)."""
    found = None
    for i, a in enumerate(argv):
        if a == name and i + 1 < len(argv):
            found = argv[i + 1]
        elif a.startswith(name + "="):
            found = a.split("=", 1)[1]
    return found


def _configs(argv: list[str]) -> list[tuple[int, str]]:
    """``(position, value)`` of every ``--config``/``-c`` in ``argv``."""
    out = []
    for i, a in enumerate(argv):
        if a in ("--config", "-c") and i + 1 < len(argv):
            out.append((i, argv[i + 1]))
        elif a.startswith("--config="):
            out.append((i, a.split("=", 1)[1]))
    return out


def _inline(value: str) -> bool:
    return value.lstrip().startswith("{")


def _load_config(value: str) -> dict[str, Any]:
    """A ``--config`` value (a file, or inline YAML as jsonargparse also accepts) as a dict; a missing or broken file
    raises :class:`InputFileError` naming it."""
    import yaml

    if _inline(value):
        text = value
    else:
        path = Path(value).expanduser()
        if not path.is_file():
            raise InputFileError(
                f"--config {value!r} does not exist; pass the eval.yaml a training run wrote, RUN/<stage>/eval.yaml"
            )
        text = path.read_text()
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        first = str(exc).strip().splitlines()[0]
        raise InputFileError(f"--config {value!r} is not valid YAML ({first}); pass RUN/<stage>/eval.yaml") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise InputFileError(f"--config {value!r} holds a {type(data).__name__}, expected a mapping (an eval.yaml)")
    return data


def config_stage(value: str) -> type[HandPoseStage] | None:
    """The stage an ``eval.yaml`` was written for: the class its first line names (``# GeneratorStage of RUN/...``),
    else the one its ``model`` section's keys imply when it holds a whole stage's settings; None when unknown."""
    if not _inline(value):
        first = Path(value).expanduser().read_text().split("\n", 1)[0]
        match = re.match(r"#\s*(\w+)\s+of\s", first)
        by_class = {cls.__name__: cls for cls in STAGES.values()}
        if match and match.group(1) in by_class:
            return by_class[match.group(1)]
    model = _load_config(value).get("model")
    if isinstance(model, dict) and "backbone" in model:  # eval.yaml's model section is the stage's hparams
        return stage_class_for(model)
    return None


def _right_config(ckpt: str, stage_cls: type[HandPoseStage], config: str) -> str:
    """The eval.yaml that belongs to checkpoint ``ckpt``: the one of ``RUN/<stage>/`` for ``RUN/<stage>/checkpoints/``."""
    own = Path(ckpt).resolve().parent.parent / "eval.yaml"
    if own.is_file():
        return str(own)
    sibling = Path(config).resolve().parent.parent / stage_name(stage_cls) / "eval.yaml"
    if sibling.is_file():
        return str(sibling)
    return f"RUN/{stage_name(stage_cls)}/eval.yaml of the run that wrote the checkpoint"


def check_stage_matches(argv: list[str], ckpt: str, stage_cls: type[HandPoseStage]) -> None:
    """Raise :class:`ConfigError` when a ``--config`` was written for another stage than the checkpoint's, or its
    ``model`` section has keys the checkpoint's stage does not take (LightningCLI would reject them after a usage
    dump)."""
    params = inspect.signature(stage_cls.__init__).parameters
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    for _, value in _configs(argv):
        written = config_stage(value)
        name = "an inline --config" if _inline(value) else f"--config {value!r}"
        if written is not None and written is not stage_cls:
            raise ConfigError(
                f"{name} was written by the {stage_name(written)} stage ({written.__name__}) but --ckpt_path {ckpt!r} "
                f"is a {stage_name(stage_cls)}-stage checkpoint ({stage_cls.__name__}); use the eval.yaml of the "
                f"checkpoint's stage: --config {_right_config(ckpt, stage_cls, value)}"
            )
        model = _load_config(value).get("model")
        if isinstance(model, dict) and not takes_any:
            extra = sorted(set(model) - set(params) - {"self"})
            if extra:
                keys = ", ".join(f"model.{k}" for k in extra[:3])
                keys += f" and {len(extra) - 3} more" if len(extra) > 3 else ""
                raise ConfigError(
                    f"{name} sets {keys}, which the checkpoint's stage {stage_cls.__name__} (--ckpt_path {ckpt!r}) "
                    f"does not take; use the eval.yaml of the checkpoint's stage: "
                    f"--config {_right_config(ckpt, stage_cls, value)}"
                )


def _reset_reader_options(argv: list[str]) -> list[str]:
    """``--data.name X`` other than the configs' dataset: insert, right after the configs before it, an inline
    config that empties :data:`READER_RESET`'s keys (so e.g. the synthetic renderer's options never reach the image-folder
    reader); ``--data.reader_options`` etc. given after the configs still win."""
    name = _arg(argv, "--data.name")
    if name is None:
        return argv
    at = max(i for i, a in enumerate(argv) if a == "--data.name" or a.startswith("--data.name="))
    before = [(i, v) for i, v in _configs(argv) if i < at]
    sections = [_load_config(v).get("data") for _, v in before]
    names = [d["name"] for d in sections if isinstance(d, dict) and d.get("name") is not None]
    if not names or names[-1] == name:
        return argv
    import yaml

    i, _ = before[-1]
    insert = i + (1 if argv[i].startswith("--config=") else 2)
    reset = yaml.safe_dump({"data": READER_RESET}, default_flow_style=True, width=float("inf")).strip()
    return argv[:insert] + ["--config", reset] + argv[insert:]


class EvaluationCLI(LightningCLI):
    """LightningCLI with an ``--out_dir`` and report writing after ``test``/``predict``."""

    def add_arguments_to_parser(self, parser: Any) -> None:
        parser.add_argument("--out_dir", type=str | None, default=None, help="where the report files are written")

    def before_instantiate_classes(self) -> None:
        # an image folder's whole-picture crop is the picture only if the reader's crop_scale is the data module's
        # scale_factor (handpose.data.folder); set it unless the user did
        data = self.config[self.subcommand]["data"]
        if data["name"] == "images":
            options = dict(data.get("reader_options") or {})
            options.setdefault("crop_scale", float(data["scale_factor"]))
            data["reader_options"] = options

    def _out_dir(self) -> Path:
        cfg = self.config[self.subcommand]
        if cfg.get("out_dir"):
            return Path(cfg["out_dir"])
        ckpt = cfg.get("ckpt_path")
        return Path(ckpt).resolve().parent.parent / "eval" if ckpt else Path("eval")

    def _config_dump(self) -> dict[str, Any]:
        import yaml

        return yaml.safe_load(self.parser.dump(self.config, skip_none=False))[self.subcommand]

    def before_test(self) -> None:
        self.model.keep_test_predictions = True

    def after_test(self) -> None:
        from handpose.report import write_report

        if not self.trainer.is_global_zero:
            return
        cfg = self.config[self.subcommand]
        dm = self.datamodule.hparams
        info = {"dataset": dm.name, "root": dm.root, "split": dm.test_split, "checkpoint": cfg.get("ckpt_path"),
                "stage": type(self.model).__name__, "config": self._config_dump(),
                "processes": self.trainer.world_size}  # fmt: skip
        if self.trainer.world_size > 1:  # metrics are synced over ranks; the per-sample pictures are rank 0's shard
            info["predictions"] = f"rank 0 of {self.trainer.world_size} only"
        files = write_report(self._out_dir(), self.model.test_results, self.model.test_predictions,
                             self.model.headline, info, logger=self.trainer.logger)  # fmt: skip
        print(f"evaluation report: {files['results']}")

    def after_predict(self) -> None:
        import cv2

        from handpose.data import folder
        from handpose.data.image_io import load_image
        from handpose.utils.io import atomic_write_bytes, atomic_write_json
        from handpose.viz import draw_skeleton

        if not self.trainer.is_global_zero:
            return
        dm = self.datamodule.hparams
        out = self._out_dir()
        rows = []
        for batch in self.trainer.predict_loop.predictions or []:
            for i, path in enumerate(batch["image_path"]):
                j2, j3 = batch["joints2d"][i].numpy(), batch["joints3d"][i].numpy()
                rows.append({"image_path": path, "is_left": bool(batch["is_left"][i]),
                             "joints2d_px": j2.round(2).tolist(), "joints3d_mm_root_relative": j3.round(2).tolist()})  # fmt: skip
                image = cv2.cvtColor(draw_skeleton(load_image(path), j2), cv2.COLOR_RGB2BGR)
                name = f"{len(rows) - 1:05d}_{Path(path).stem}.png"
                atomic_write_bytes(out / "overlays" / name, cv2.imencode(".png", image)[1].tobytes())
        skipped = folder.skipped_images(dm.root) if dm.name == "images" else []
        boxes = (dm.reader_options or {}).get("boxes") if dm.name == "images" else None
        atomic_write_json(out / "predictions.json", {"hands": rows, "skipped": skipped, "boxes": boxes}, indent=1)
        if skipped:
            print(f"skipped {len(skipped)} image(s) that cannot be used:")
            for entry in skipped:
                print(f"  {entry['image_path']}: {entry['reason']}")
        print(f"predictions for {len(rows)} hands: {out / 'predictions.json'} (overlays in {out / 'overlays'})")


def dataset_preset(name: str, overrides: list[str] | None = None) -> dict[str, Any]:
    """The resolved ``data`` section of ``conf/data/<name>.yaml`` (the same settings training uses)."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf, open_dict

    from handpose.utils.config import CONFIG_DIR

    from hydra.errors import HydraException

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        try:
            cfg = compose("train", overrides=[f"data={name}", *(overrides or [])])
        except HydraException as exc:
            known = sorted(p.stem for p in (CONFIG_DIR / "data").glob("*.yaml") if p.stem != "base")
            raise ConfigError(f"--dataset {name!r}: no such data config ({str(exc).splitlines()[0]}); "
                              f"available: {known}") from exc  # fmt: skip
    with open_dict(cfg):
        cfg.paths.output_dir = "."
    data = OmegaConf.to_container(cfg.data, resolve=True)
    data.pop("_target_", None)
    return data


def _apply_dataset_preset(argv: list[str], model_hparams: dict[str, Any]) -> list[str]:
    """``--dataset NAME`` → the dataset's training config as a config file placed right after the run's ``--config``
    (so the run's own data settings are replaced, and every later ``--data.*`` still wins)."""
    name = _arg(argv, "--dataset")
    if name is None:
        return argv
    while any(a == "--dataset" or a.startswith("--dataset=") for a in argv):
        i = next(k for k, a in enumerate(argv) if a == "--dataset" or a.startswith("--dataset="))
        del argv[i : i + (1 if "=" in argv[i] else 2)]
    import yaml

    preset = dataset_preset(name)
    # crops as the model was trained on, whatever the dataset's training default
    preset.update({k: model_hparams[k] for k in ("image_size", "scale_factor") if k in model_hparams})
    inline = yaml.safe_dump({"data": preset}, default_flow_style=True, width=float("inf")).strip()
    configs = _configs(argv)
    at = configs[0][0] + (1 if argv[configs[0][0]].startswith("--config=") else 2) if configs else 1
    return argv[:at] + ["--config", inline] + argv[at:]


def main(args: list[str] | None = None) -> EvaluationCLI:
    """Run the CLI on ``args`` (default ``sys.argv[1:]``). Problems with the given files raise a
    :class:`~handpose.errors.HandposeError` before LightningCLI parses; ``python -m`` reports them in one line."""
    argv = list(sys.argv[1:] if args is None else args)
    for _, value in _configs(argv):
        _load_config(value)  # a missing or broken --config file: one clear message
    ckpt = _arg(argv, "--ckpt_path")
    stage_cls, hparams = checkpoint_stage(ckpt) if ckpt else (STAGES["prior"], {})
    if ckpt:
        check_stage_matches(argv, ckpt, stage_cls)
    argv = _apply_dataset_preset(argv, hparams)
    argv = _reset_reader_options(argv)
    return EvaluationCLI(
        stage_cls,
        HandDataModule,
        args=argv,
        save_config_callback=None,
        seed_everything_default=42,
        trainer_defaults={"logger": False, "devices": 1},
        auto_configure_optimizers=False,
    )


if __name__ == "__main__":
    run_cli(main)
