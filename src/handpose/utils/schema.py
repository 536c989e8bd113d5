"""Typed validation of a composed training config, before anything is read or built.

The schema is derived, not written out a second time: every node with a ``_target_`` is checked against the
signature and type hints of the class it names (``inspect.signature``, ``typing.get_type_hints``), so a key that is
not a parameter of the target, or a value of the wrong type, is reported with the key's full dotted path, the value,
what is allowed and (for an unknown key) the closest allowed key. The dicts a stage passes on to its models
(``deformation_options``, ``critic_options``, ``hand_model``; the data module's ``augment``) are checked against the
classes that receive them in the same way. On top of the types, :data:`RULES` holds the ranges and choices that a
type hint cannot say (sizes ≥ 1, λ ≥ 0, learning rates > 0, protocol names...), plus a few rules that join keys
(the crop the encoder can train on, the manual-optimisation trainer of stage III).

Only what a run uses is validated: the data module (and ``test_data`` when the run tests), ``stage.<s>`` for each
``s`` in ``stages`` (its module, ``trainer`` merged with ``stage.<s>.trainer``, ``select``, ``max_batches``,
``monitor``), the loss weights, the callbacks and loggers, and the root keys. Interpolations are resolved first, and a
value that comes from an interpolation is reported under the key it was set at (``data.image_size=0 (used as
stage.prior.module.image_size)``), once. Mandatory values left unset (``???``) are not reported here (Hydra names them
when the node is built; :func:`handpose.utils.config.check_hand_model` explains ``hand_model.path``).

Types are checked strictly (the value is passed on as it is, so ``'32'`` is not an ``int``), except that a YAML list
stands for a tuple and a string for a path.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import difflib
import enum
import functools
import inspect
import logging
import os
import pathlib
import re
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from handpose.errors import ConfigError, InputFileError

log = logging.getLogger(__name__)

#: ``stage.<name>.select``: which checkpoint of a stage is tested and handed to the next stage.
SELECT = ("best", "last")
#: ``keep_checkpoints``: what a finished stage keeps on disk.
KEEP = ("selected", "all")
#: The keys of a ``stage.<name>`` node.
STAGE_KEYS = ("module", "trainer", "monitor", "max_batches", "select")
#: Hydra's marker of a mandatory value that is not set.
MISSING = "???"

# -- a target's parameters ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Param:
    """One keyword parameter of a target: its type hint (None when it has none or it cannot be evaluated) and the
    class or function that declares it."""

    name: str
    hint: Any
    owner: str
    default: Any = inspect.Parameter.empty


@dataclasses.dataclass(frozen=True)
class Signature:
    """The keyword parameters a target takes; ``open`` when it also takes any other key (``**kwargs``)."""

    target: str
    params: Mapping[str, Param]
    open: bool


def _hints(fn: Callable[..., Any]) -> dict[str, Any]:
    """``typing.get_type_hints(fn)``; where that fails (a name only imported for type checkers), each annotation that
    evaluates on its own."""
    try:
        return typing.get_type_hints(fn)
    except Exception:  # noqa: BLE001 - any evaluation error: fall back to one annotation at a time
        pass
    namespace = dict(vars(typing))
    namespace.update(getattr(inspect.unwrap(fn), "__globals__", {}))
    out = {}
    for name, ann in getattr(fn, "__annotations__", {}).items():
        try:
            # the library's own annotation, evaluated as typing.get_type_hints would
            out[name] = eval(ann, namespace) if isinstance(ann, str) else ann  # noqa: S307
        except Exception:  # noqa: BLE001 - leave this parameter's type unchecked
            continue
    return out


def _params_of(fn: Callable[..., Any], owner: str, skip_first: bool) -> tuple[list[Param], bool]:
    """The keyword-capable parameters of ``fn`` and whether it takes ``**kwargs``."""
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return [], True
    hints = _hints(fn)
    params, var_kw = [], False
    for i, p in enumerate(sig.parameters.values()):
        if skip_first and i == 0 and p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD):
            continue  # self
        if p.kind == p.VAR_KEYWORD:
            var_kw = True
        elif p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY):
            params.append(Param(p.name, hints.get(p.name), owner, p.default))
    return params, var_kw


@functools.lru_cache(maxsize=None)
def signature_of(target: Any) -> Signature:
    """The parameters ``target`` (a class or a function) takes by keyword, with their type hints.

    For a class, ``__init__`` is read along the MRO: a ``handpose`` class whose ``__init__`` takes ``**kwargs``
    forwards them to its base class (the stages do: ``GeneratorStage(deformation=..., **kwargs)`` →
    ``HandPoseStage``), so the base's parameters are added and the set stays closed; any other ``**kwargs`` makes the
    target accept every key.
    """
    name = f"{getattr(target, '__module__', '?')}.{getattr(target, '__qualname__', repr(target))}"
    if not isinstance(target, type):
        params, var_kw = _params_of(target, getattr(target, "__qualname__", name), skip_first=False)
        return Signature(name, {p.name: p for p in params}, var_kw)
    found: dict[str, Param] = {}
    open_ = False
    following = True
    for cls in target.__mro__:
        if cls is object or "__init__" not in vars(cls):
            continue
        if not following:
            break
        params, var_kw = _params_of(cls.__init__, cls.__qualname__, skip_first=True)
        for p in params:
            found.setdefault(p.name, p)
        if not var_kw:
            following = False
        elif not cls.__module__.startswith("handpose."):
            open_, following = True, False
    return Signature(name, found, open_)


# -- messages ----------------------------------------------------------------------------------------------------------


def show(value: Any, limit: int = 80) -> str:
    """A value as the messages quote it: ``repr``, shortened."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 4] + "...]"


def closest(key: str, allowed: Iterable[str]) -> str | None:
    """The allowed key closest to ``key`` (``difflib``; also the same words in another order: ``lr_critic`` →
    ``critic_lr``), or None."""
    allowed = list(allowed)
    match = difflib.get_close_matches(key, allowed, n=1)
    if match:
        return match[0]
    words = "_".join(sorted(key.lower().split("_")))
    by_words = {"_".join(sorted(a.lower().split("_"))): a for a in allowed}
    match = difflib.get_close_matches(words, list(by_words), n=1)
    return by_words[match[0]] if match else None


def unknown_key_message(
    path: str, value: Any, allowed: Iterable[str], owner: str, notes: Mapping[str, str] | None = None, set_at: str = ""
) -> str:
    """``<path>=<value>: unknown key ...; did you mean ...? Allowed keys: ...`` (``notes`` annotate allowed keys;
    ``set_at`` is the key the value was set at, when an interpolation brought it to ``path``)."""
    key = path.rsplit(".", 1)[-1]
    allowed = sorted(allowed)
    near = closest(key, allowed)
    listed = ", ".join(f"{a} ({notes[a]})" if notes and a in notes else a for a in allowed)
    origin = f" (set as {set_at})" if set_at and set_at != path else ""
    return (
        f"{path}={show(value)}{origin}: unknown key, {owner} takes no {key!r}"
        + (f"; did you mean {near!r}?" if near else ".")
        + f" Allowed keys: {listed}"
    )


def hint_text(hint: Any) -> str:
    """A type hint as a person reads it: ``int``, ``float | None``, ``list[str]``, ``'a' | 'b'``."""
    if hint is type(None) or hint is None:
        return "None"
    if hint is Any:
        return "any value"
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " | ".join(dict.fromkeys(hint_text(a) for a in args))
    if origin is typing.Literal:
        return " | ".join(repr(a) for a in args)
    if origin is typing.Annotated:
        return hint_text(args[0])
    if origin is not None:
        name = getattr(origin, "__name__", str(origin).replace("typing.", ""))
        return f"{name}[{', '.join('...' if a is Ellipsis else hint_text(a) for a in args)}]" if args else name
    if isinstance(hint, type):
        return hint.__name__
    return str(hint).replace("typing.", "")


# -- values against type hints ----------------------------------------------------------------------------------------


def _list_to_tuple(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


def _yaml_hint(hint: Any) -> Any:
    """``hint`` as a YAML value can meet it: a list for a tuple, a string for a path or an enum member."""
    from pydantic import BeforeValidator

    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return typing.Union[tuple(_yaml_hint(a) for a in args)]
    if origin is tuple:
        inner = tuple[tuple(a if a is Ellipsis else _yaml_hint(a) for a in args)] if args else tuple
        return typing.Annotated[inner, BeforeValidator(_list_to_tuple)]
    if origin is typing.Annotated:
        return typing.Annotated[(_yaml_hint(args[0]), *hint.__metadata__)]
    if origin in (list, collections.abc.Sequence, collections.abc.Iterable) and args:
        return origin[_yaml_hint(args[0])]
    if origin in (dict, collections.abc.Mapping) and len(args) == 2:
        return origin[_yaml_hint(args[0]), _yaml_hint(args[1])]
    if isinstance(hint, type) and issubclass(hint, pathlib.PurePath):
        return typing.Union[str, hint]
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        names = tuple(m.name for m in hint) + tuple(m.value for m in hint if isinstance(m.value, (str, int)))
        return typing.Union[typing.Literal[names], hint] if names else hint
    return hint


def _build_adapter(hint: Any) -> Any:
    from pydantic import ConfigDict, TypeAdapter

    return TypeAdapter(_yaml_hint(hint), config=ConfigDict(strict=True, arbitrary_types_allowed=True))


_cached_adapter = functools.lru_cache(maxsize=None)(_build_adapter)


def type_problem(value: Any, hint: Any) -> str | None:
    """Why ``value`` is not a ``hint`` (strictly, but a list passes for a tuple), or None when it is one (or the hint
    is not one pydantic can check)."""
    if hint is None or hint is Any or hint is inspect.Parameter.empty:
        return None
    try:
        try:
            adapter = _cached_adapter(hint)
        except TypeError:  # an unhashable hint
            adapter = _build_adapter(hint)
    except Exception:  # noqa: BLE001 - a hint pydantic cannot build a validator for: leave it unchecked
        return None
    from pydantic import ValidationError

    try:
        adapter.validate_python(value)
    except ValidationError as exc:
        detail = ""
        for e in sorted(exc.errors(), key=lambda e: -len(e.get("loc") or ())):
            # loc: items (int) and dict keys (str); pydantic's union-branch and validator tags contain brackets
            where = [f"item {x}" if isinstance(x, int) else f"key {x!r}" for x in e.get("loc") or ()
                     if isinstance(x, int) or ("[" not in x and "(" not in x)]  # fmt: skip
            if where:
                detail = f" ({', '.join(where)}: {show(e.get('input'), 40)} is not valid)"
            break
        return f"expected {hint_text(hint)}, got {type(value).__name__}{detail}"
    except Exception:  # noqa: BLE001 - a validator that cannot run on this value: not the user's problem
        return None
    return None


# -- rules a type hint cannot say --------------------------------------------------------------------------------------

Rule = Callable[[Any], "str | None"]


def at_least(n: float, why: str = "") -> Rule:
    def rule(v: Any) -> str | None:
        return None if not _number(v) or v >= n else f"must be ≥ {n}{why}"

    return rule


def above(n: float, why: str = "") -> Rule:
    def rule(v: Any) -> str | None:
        return None if not _number(v) or v > n else f"must be > {n}{why}"

    return rule


def within(lo: float, hi: float, why: str = "", hi_open: bool = False) -> Rule:
    def rule(v: Any) -> str | None:
        ok = not _number(v) or (lo <= v < hi if hi_open else lo <= v <= hi)
        return None if ok else f"must be in [{lo}, {hi}{')' if hi_open else ']'}{why}"

    return rule


def one_of(choices: Callable[[], Iterable[Any]] | Iterable[Any], why: str = "") -> Rule:
    def rule(v: Any) -> str | None:
        allowed = list(choices() if callable(choices) else choices)
        if v in allowed:
            return None
        near = closest(v, [str(a) for a in allowed]) if isinstance(v, str) else None
        return f"must be one of {allowed}{why}" + (f"; did you mean {near!r}?" if near else "")

    return rule


def each(rule: Rule) -> Rule:
    """``rule`` applied to every item of a list (or value of a dict)."""

    def check(v: Any) -> str | None:
        items = v.values() if isinstance(v, Mapping) else v if isinstance(v, (list, tuple)) else ()
        for item in items:
            problem = rule(item)
            if problem:
                return f"item {show(item, 40)} {problem}"
        return None

    return check


def if_str(rule: Rule) -> Rule:
    """``rule`` for a string value only (a list or None passes to the type check)."""
    return lambda v: rule(v) if isinstance(v, str) else None


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _protocols() -> list[str]:
    from handpose.metrics.protocols import PROTOCOLS

    return sorted(PROTOCOLS)


def _presets(dim: int) -> Callable[[], list[str]]:
    def names() -> list[str]:
        from handpose.metrics.functional import THRESHOLD_PRESETS

        return sorted(THRESHOLD_PRESETS[dim])

    return names


def _datasets() -> tuple[str, ...]:
    from handpose.data.registry import DATASETS

    return DATASETS


def _backbones() -> list[str]:
    from handpose.models.backbone import FEATURE_DIMS

    return sorted(FEATURE_DIMS)


def _map_layers() -> tuple[str, ...]:
    from handpose.models.backbone import MAP_LAYERS

    return MAP_LAYERS


def _eval_counts() -> tuple[str, ...]:
    from handpose.stages.base import EVAL_COUNTS

    return EVAL_COUNTS


def _deformation_frames() -> tuple[str, ...]:
    from handpose.stages.generator import DEFORMATION_FRAMES

    return DEFORMATION_FRAMES


def _deformation_kinds() -> tuple[str, ...]:
    from handpose.models.deformation import DEFORMATION_KINDS

    return DEFORMATION_KINDS


def _critic_kinds() -> tuple[str, ...]:
    from handpose.models.critic import CRITIC_KINDS

    return CRITIC_KINDS


def _graph(name: str) -> Callable[[], tuple[str, ...]]:
    def names() -> tuple[str, ...]:
        from handpose.models import graph

        return getattr(graph, name)

    return names


#: The keys of a ``data.mix`` entry (:meth:`handpose.data.datamodule.HandDataModule._mix_records`).
MIX_KEYS = ("name", "root", "split", "reader_options")


def _mix_entry(v: Any) -> str | None:
    if not isinstance(v, Mapping):
        return None
    unknown = [k for k in v if k not in MIX_KEYS]
    if unknown:
        near = closest(str(unknown[0]), MIX_KEYS)
        return (f"has unknown key {unknown[0]!r}" + (f" (did you mean {near!r}?)" if near else "")
                + f"; an entry takes {', '.join(MIX_KEYS)}")  # fmt: skip
    missing = [k for k in ("name", "root") if k not in v]
    if missing:
        return f"lacks {', '.join(missing)}; e.g. {{name: rhd, root: /data/RHD_published_v2, split: train}}"
    return one_of(_datasets, " (the entry's dataset name)")(v["name"])


POSITIVE_INT = at_least(1)
NON_NEGATIVE = at_least(0)
PROBABILITY = within(0, 1, hi_open=True)

#: Range and choice rules by scope and key (``fnmatch`` patterns); a value of the wrong type is reported by its type
#: hint first and never reaches these. ``None`` passes every rule (the hint says whether it may be None).
RULES: dict[str, dict[str, Rule]] = {
    "data": {
        "name": one_of(_datasets),
        "batch_size": at_least(1, " (samples per training batch)"),
        "eval_batch_size": at_least(1, " (samples per evaluation batch)"),
        "num_workers": at_least(0, " (0 loads in the main process)"),
        "image_size": at_least(1, " (the crop side in px)"),
        "scale_factor": above(0, " (crop side / hand box side)"),
        "num_samples": each(at_least(1)),
        "mix": each(_mix_entry),
        "protocol": one_of(_protocols, " (handpose.metrics.protocols.PROTOCOLS)"),
        "eval_protocols": each(one_of(_protocols, " (handpose.metrics.protocols.PROTOCOLS)")),
        "eval_count": one_of(_eval_counts),
        "thresholds": if_str(one_of(_presets(3), " (a 3D threshold preset, or a list of mm)")),
        "thresholds_2d": if_str(one_of(_presets(2), " (a 2D threshold preset, or a list of px)")),
    },
    "module": {
        "lambda_*": at_least(0, " (a loss weight)"),
        "lr": above(0, " (a learning rate)"),
        "critic_lr": above(0, " (a learning rate)"),
        "deformation_lr": above(0, " (a learning rate; null = lr)"),
        "weight_decay": at_least(0),
        "betas": each(within(0, 1, " (Adam's betas)", hi_open=True)),
        "critic_betas": each(within(0, 1, " (Adam's betas)", hi_open=True)),
        "scheduler": one_of(("none", "cosine")),
        "warmup_epochs": at_least(0, " (epochs of linear learning-rate warm-up; 0: none)"),
        "backbone": one_of(_backbones),
        "head_hidden": POSITIVE_INT,
        "dropout": PROBABILITY,
        "image_size": at_least(1, " (the crop side in px)"),
        "scale_factor": above(0),
        "headline_protocol": one_of(_protocols, " (handpose.metrics.protocols.PROTOCOLS)"),
        "eval_protocols": each(one_of(_protocols, " (handpose.metrics.protocols.PROTOCOLS)")),
        "thresholds": if_str(one_of(_presets(3), " (a 3D threshold preset, or a list of mm)")),
        "thresholds_2d": if_str(one_of(_presets(2), " (a 2D threshold preset, or a list of px)")),
        "deformation": one_of(_deformation_kinds),
        "deformation_frame": one_of(_deformation_frames),
        "joint_features": each(one_of(_map_layers, " (an encoder stage whose maps are read at the joints)")),
        "critic": one_of(_critic_kinds),
        "n_critic": at_least(1, " (critic steps per batch)"),
        "gradient_clip": at_least(0, " (0 disables clipping)"),
        "max_bad_steps": at_least(0, " (non-finite losses in a row that are skipped)"),
        "coord_scale_mm": above(0),
        "small_map_wgrad": at_least(0, " (output positions; 0: the library's weight gradient everywhere)"),
        "init_rotation": one_of(("identity", "data")),
    },
    "deformation_options": {
        "hidden": POSITIVE_INT,
        "num_blocks": POSITIVE_INT,
        "num_layers": at_least(2, " (hidden layers + the output layer)"),
        "feature_reduce": POSITIVE_INT,
        "joint_feature_reduce": POSITIVE_INT,
        "coord_scale_mm": above(0),
        "dropout": PROBABILITY,
        "norm": one_of(_graph("NORMS")),
        "adjacency": one_of(_graph("ADJACENCY_MODES")),
        "activation": one_of(_graph("ACTIVATIONS")),
    },
    "critic_options": {
        "hidden": POSITIVE_INT,
        "kcs_hidden": POSITIVE_INT,
        "feature_hidden": POSITIVE_INT,
        "n_power_iterations": POSITIVE_INT,
        "coord_scale_mm": above(0),
    },
    "hand_model": {
        "source": one_of(("embedded", "mano")),
        "num_pca_comps": within(1, 45),
        "side": one_of(("right", "left")),
    },
    "augment": {
        "rotation_deg": NON_NEGATIVE,
        "translation": NON_NEGATIVE,
        "blur_prob": within(0, 1),
        "noise_std": NON_NEGATIVE,
        "scale_range": each(above(0)),
        "color_jitter": each(NON_NEGATIVE),
    },
    "trainer": {
        "max_steps": lambda v: None if not _number(v) or v == -1 or v >= 1 else "must be ≥ 1 (or -1: no step limit)",
        "log_every_n_steps": POSITIVE_INT,
        "accumulate_grad_batches": POSITIVE_INT,
        "check_val_every_n_epoch": POSITIVE_INT,
        "num_sanity_val_steps": at_least(-1),
    },
    "stage": {
        "select": one_of(SELECT, " (the checkpoint tested and handed on)"),
        "max_batches": at_least(1, " (the stage's budget in batches; null = trainer.max_epochs)"),
    },
    "root": {
        "seed": within(0, 2**32 - 1, " (a numpy/torch seed)"),
        "keep_checkpoints": one_of(KEEP),
    },
    "loss": {"lambda_*": at_least(0, " (a loss weight)")},
}

#: Root keys and their types (``init_from``: a checkpoint; ``resume``: a run folder), checked where the config has them.
ROOT_TYPES: dict[str, Any] = {
    "seed": int,
    "stages": list[str],
    "reuse_stages": bool,
    "test": bool,
    "verbose": bool,
    "report_mean_pose_baseline": bool,
    "init_from": typing.Optional[str],
    "resume": typing.Optional[str],
    "keep_checkpoints": str,
    "test_data": typing.Optional[dict[str, Any]],
}


def _rule(scope: str, key: str) -> Rule | None:
    import fnmatch

    rules = RULES.get(scope, {})
    if key in rules:
        return rules[key]
    return next((r for pattern, r in rules.items() if fnmatch.fnmatchcase(key, pattern)), None)


# -- option dicts: the keyword arguments a stage passes on to a model --------------------------------------------------


def _deformation_classes() -> dict[str, type]:
    from handpose.models.deformation import DEFORMATION_CLASSES

    return DEFORMATION_CLASSES


def _critic_classes() -> dict[str, type]:
    from handpose.models.critic import CRITIC_CLASSES

    return CRITIC_CLASSES


def _hand_model_class() -> dict[str, type]:
    from handpose.hand.hand_model import HandModel

    return {"": HandModel}


def _augment_class() -> dict[str, type]:
    from handpose.data.sample import AugmentConfig

    return {"": AugmentConfig}


#: A target's parameter that is a dict of keyword arguments for another class: (the parameter naming the kind, or
#: None for one class; the classes by kind; the arguments the receiver fills in itself).
OPTION_DICTS: dict[str, tuple[str | None, Callable[[], dict[str, type]], tuple[str, ...]]] = {
    "deformation_options": ("deformation", _deformation_classes, ("feature_dim", "joint_feature_dim")),
    "critic_options": ("critic", _critic_classes, ("feature_dim",)),
    "hand_model": (None, _hand_model_class, ()),
    "augment": (None, _augment_class, ()),
}


def option_keys(classes: Mapping[str, type], fixed: Iterable[str] = ()) -> dict[str, dict[str, Param]]:
    """``{kind: {key: Param}}``: the keys each class takes (its signature minus the ``fixed`` arguments)."""
    fixed = set(fixed)
    return {
        kind: {k: p for k, p in signature_of(cls).params.items() if k not in fixed} for kind, cls in classes.items()
    }


def _kind_notes(keys: Mapping[str, Mapping[str, Param]]) -> dict[str, str]:
    """Allowed keys that only some kinds take, annotated with those kinds (``num_layers`` → ``fc only``)."""
    if len(keys) < 2:
        return {}
    notes = {}
    for key in set().union(*keys.values()):
        kinds = [k for k, params in keys.items() if key in params]
        if len(kinds) < len(keys):
            notes[key] = f"{'/'.join(kinds)} only"
    return notes


def select_options(
    options: Mapping[str, Any] | None,
    classes: Mapping[str, type],
    kind: str,
    path: str,
    fixed: Iterable[str] = (),
) -> dict[str, Any]:
    """The keyword arguments of ``classes[kind]`` in ``options`` (an option dict at config key ``path``).

    Keys that only another kind takes are dropped, so one config serves every kind of an ablation (``num_layers`` of
    the FC deformation in a GCN run); they are logged. Any other key is a :class:`ConfigError` naming
    ``<path>.<key>``, the allowed keys and the closest one.
    """
    keys = option_keys(classes, fixed)
    own = keys[kind]
    allowed = set().union(*keys.values())
    options = dict(options or {})
    unknown = [k for k in options if k not in allowed]
    if unknown:
        owner = " or ".join(c.__name__ for c in classes.values())
        notes = _kind_notes(keys)
        messages = [unknown_key_message(f"{path}.{k}", options[k], allowed, owner, notes) for k in unknown]
        raise ConfigError("; ".join(messages))
    dropped = sorted(k for k in options if k not in own)
    if dropped:
        log.info("%s: %s only apply to other kinds than %r; ignored", path, ", ".join(dropped), kind)
    return {k: v for k, v in options.items() if k in own}


# -- the image sizes the encoder can train on --------------------------------------------------------------------------


@functools.lru_cache(maxsize=None)
def encoder_feature_size(backbone: str, image_size: int) -> int | None:
    """Side of the encoder's last feature map (ResNet ``layer4``, before pooling) for a square crop of ``image_size``
    px, measured by running :class:`~handpose.models.backbone.ResNetEncoder` on the meta device (no memory, no
    compute); None when the encoder cannot take the crop at all.

    Measured: every size ≥ 1 px passes (each stride-2 layer pads, so the map never falls below 1×1; it is 1×1 up to
    32 px, 2×2 from 33 px, 7×7 at 224 px) and a 0 px crop fails in the first convolution.
    """
    import torch

    from handpose.models.backbone import ResNetEncoder

    with torch.device("meta"):
        encoder = ResNetEncoder(backbone)
    seen: list[int] = []
    hook = encoder.net.layer4.register_forward_hook(lambda _m, _i, out: seen.append(int(out.shape[-1])))
    try:
        encoder.eval()(torch.empty(1, 3, image_size, image_size, device="meta"))
    except RuntimeError:
        return None
    finally:
        hook.remove()
    return seen[0] if seen else None


def _crop_problem(backbone: str, image_size: int, batch_size: int | None) -> str | None:
    """Why the encoder cannot train on ``image_size`` px crops in batches of ``batch_size``, or None."""
    side = encoder_feature_size(backbone, image_size)
    if side is None:
        return f"the {backbone} encoder cannot take a {image_size} px crop (its first 7×7 convolution needs ≥ 1 px)"
    if batch_size is not None and batch_size >= 1 and batch_size * side * side <= 1:
        return (
            f"with data.batch_size={batch_size} the {backbone} encoder cannot train on it: its last feature map is "
            f"{side}×{side} for crops up to 32 px, and BatchNorm in training needs more than one value per channel "
            "(batch size × feature-map cells); use data.image_size ≥ 33 or data.batch_size ≥ 2"
        )
    return None


# -- the checker -------------------------------------------------------------------------------------------------------

#: ``${key}`` and ``${oc.select:key,default}``: interpolations whose value is another key's.
_REF = re.compile(r"\$\{(?:oc\.select:)?([A-Za-z_][\w\-]*(?:\.[\w\-]+)*)(?:,[^}]*)?\}")


def locate(dotted: str) -> Any:
    """The object a ``_target_`` names (``package.module.Class``; a class attribute after the module works too)."""
    import importlib

    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError as exc:
            if exc.name is not None and not ".".join(parts[:i]).startswith(exc.name):
                raise  # the module exists but imports something that does not
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(f"no module named {parts[0]!r}")


def _is_target(value: Any) -> bool:
    return isinstance(value, Mapping) and "_target_" in value


def _hydra_key(key: Any) -> bool:
    return isinstance(key, str) and key.startswith("_") and key.endswith("_")


class _Checker:
    """Collects every problem of one config (each reported once, at the key it was set at)."""

    def __init__(self, cfg: DictConfig) -> None:
        self.cfg = cfg
        self.raw = OmegaConf.to_container(cfg, resolve=False)
        self.problems: list[str] = []
        self.reported: set[str] = set()

    # where a value was set: interpolations followed back to their key
    def source(self, path: str) -> str:
        parts, node, i, hops = path.split("."), self.raw, 0, 0
        while hops < 20:
            if isinstance(node, str):
                m = _REF.fullmatch(node.strip())
                if m:
                    parts, node, i, hops = m.group(1).split(".") + parts[i:], self.raw, 0, hops + 1
                    continue
            if i == len(parts) or not isinstance(node, dict) or parts[i] not in node:
                break
            node, i = node[parts[i]], i + 1
        return ".".join(parts)

    def add(self, path: str, value: Any, text: str) -> None:
        src = self.source(path)
        if src in self.reported:
            return
        self.reported.add(src)
        used = "" if src == path else f" (used as {path})"
        self.problems.append(f"{src}={show(value)}{used}: {text}")

    def unknown(
        self, path: str, value: Any, allowed: Iterable[str], owner: str, notes: Mapping[str, str] | None = None
    ) -> None:
        self.add_text(path, unknown_key_message(path, value, allowed, owner, notes, set_at=self.source(path)))

    def add_text(self, path: str, text: str) -> None:
        src = self.source(path)
        if src not in self.reported:
            self.reported.add(src)
            self.problems.append(text)

    def resolve(self, path: str) -> Any:
        """The value at ``path`` with interpolations resolved (containers as plain dicts/lists); ``MISSING`` when
        unset, ``None`` when absent; a resolution error is recorded and gives ``MISSING``."""
        parent, _, key = path.rpartition(".")
        try:
            node = OmegaConf.select(self.cfg, parent) if parent else self.cfg
            if not isinstance(node, DictConfig) or key not in node:
                return None
            if OmegaConf.is_missing(node, key):
                return MISSING
            value = node[key]
            if isinstance(value, (DictConfig, ListConfig)):
                return OmegaConf.to_container(value, resolve=True, throw_on_missing=False)
            return value
        except OmegaConfBaseException as exc:
            self.add_text(path, f"{path}: cannot be resolved ({type(exc).__name__}: {str(exc).splitlines()[0]})")
            return MISSING

    # one value
    def value(self, path: str, value: Any, hint: Any, scope: str | None, owner: str = "") -> bool:
        """Type, then range; True when the value is fine."""
        if value == MISSING:
            return True
        problem = type_problem(value, hint)
        if problem:
            self.add(path, value, problem + (f" ({owner})" if owner else ""))
            return False
        rule = _rule(scope, path.rsplit(".", 1)[-1]) if scope else None
        problem = rule(value) if rule and value is not None else None
        if problem:
            self.add(path, value, problem)
            return False
        return True

    # a node with a _target_
    def target(
        self, path: str, node: Any, scope: str | None, key_path: Callable[[str], str] | None = None
    ) -> tuple[type | None, dict[str, Any]]:
        """Check ``node`` (resolved) against its ``_target_``; returns the target class (None for a function or an
        import failure) and the node. ``key_path`` names a key's path (default ``<path>.<key>``)."""
        if not isinstance(node, Mapping):
            if node != MISSING:
                self.add(path, node, "expected a config node with a _target_")
            return None, {}
        name = node.get("_target_")
        try:
            obj = locate(str(name))
        except Exception as exc:  # noqa: BLE001 - any import failure is the config's _target_ problem
            where = key_path("_target_") if key_path else f"{path}._target_"
            self.add(where, name, f"cannot be imported ({type(exc).__name__}: {(str(exc).splitlines() or [''])[0]})")
            return None, dict(node)
        sig = signature_of(obj)
        for key, value in node.items():
            if _hydra_key(key):
                continue
            kpath = key_path(key) if key_path else f"{path}.{key}"
            param = sig.params.get(key)
            if param is None and not sig.open:
                self.unknown(kpath, value, sig.params, f"{name}")
                continue
            if value == MISSING:
                continue
            if _is_target(value):  # built by Hydra as its own object
                self.target(kpath, value, None)
                continue
            if isinstance(value, list) and any(_is_target(v) for v in value):
                for i, item in enumerate(value):
                    if _is_target(item):
                        self.target(f"{kpath}[{i}]", item, None)
                continue
            hint = param.hint if param is not None else None
            owner = f"{param.owner}.{key}" if param is not None and hint is not None else ""
            if not self.value(kpath, value, hint, scope, owner):
                continue
            if key in OPTION_DICTS and isinstance(value, Mapping):
                self.options(kpath, value, key, node, sig)
        return obj if isinstance(obj, type) else None, dict(node)

    def options(
        self, path: str, options: Mapping[str, Any], param: str, node: Mapping[str, Any], sig: Signature
    ) -> None:
        """An option dict (:data:`OPTION_DICTS`) of ``node``, against the class of the kind ``node`` selects."""
        kind_param, classes_of, fixed = OPTION_DICTS[param]
        classes = classes_of()
        if kind_param is None:
            kind = next(iter(classes))
        else:
            default = sig.params[kind_param].default if kind_param in sig.params else None
            kind = node.get(kind_param, default)
        keys = option_keys(classes, fixed)
        allowed = set().union(*keys.values())
        owner = " or ".join(c.__name__ for c in classes.values())
        for key, value in options.items():
            kpath = f"{path}.{key}"
            if key not in allowed:
                self.unknown(kpath, value, allowed, owner, _kind_notes(keys))
                continue
            p = keys.get(kind, {}).get(key) if kind in keys else next(
                (ps[key] for ps in keys.values() if key in ps), None
            )
            if p is None:  # only another kind takes it: dropped when the model is built
                continue
            self.value(kpath, value, p.hint, param, f"{p.owner}.{key}" if p.hint else "")


def _merge(base: Any, over: Any) -> dict[str, Any]:
    merged = OmegaConf.merge(base if isinstance(base, dict) else {}, over if isinstance(over, dict) else {})
    return OmegaConf.to_container(merged)  # type: ignore[return-value]


def validate_train_config(cfg: DictConfig) -> None:
    """Check the parts of a composed ``train.yaml`` config that a run uses, before anything is read or built.

    Raises:
        ConfigError: one message listing every problem found (wrong types, out-of-range or unknown values, unknown
            keys of a ``_target_`` or of an option dict), each naming the dotted key, the value and what is allowed.
        InputFileError: ``init_from`` names a file that does not exist (checked once the config itself is valid).
    """
    c = _Checker(cfg)
    root: dict[str, Any] = {}
    for key, hint in ROOT_TYPES.items():
        value = c.resolve(key)
        root[key] = value
        if key in cfg:
            c.value(key, value, hint, "root")

    stage_node = c.resolve("stage") or {}
    stage_names = list(stage_node) if isinstance(stage_node, dict) else []
    stages = root["stages"] if isinstance(root["stages"], list) else []
    if "stages" in cfg and isinstance(root["stages"], list) and not stages:
        c.add("stages", root["stages"], f"names no stage; choose from {stage_names}")
    for name in stages:
        if isinstance(name, str) and name not in stage_names:
            near = closest(name, stage_names)
            guess = f" (did you mean {near!r}?)" if near else ""
            c.add("stages", root["stages"], f"no stage config for {name!r}{guess}; configured stages: {stage_names}")
    stages = [s for s in stages if isinstance(s, str) and s in stage_names]

    # loss weights (set here, used by the stage modules)
    loss = c.resolve("loss")
    if isinstance(loss, dict):
        for key, value in loss.items():
            if key.startswith("lambda_"):
                c.value(f"loss.{key}", value, float, "loss")

    _, data = c.target("data", c.resolve("data"), "data")
    if root.get("test") is not False and isinstance(root.get("test_data"), dict):
        for name in root["test_data"]:
            c.target(f"test_data.{name}", c.resolve(f"test_data.{name}"), "data")
    batch_size = data.get("batch_size") if isinstance(data.get("batch_size"), int) else None

    for name in stages:
        _check_stage(c, name, data, batch_size)

    for group in ("callbacks", "logger"):
        nodes = c.resolve(group)
        if isinstance(nodes, dict):
            for name, node in nodes.items():
                if _is_target(node):
                    c.target(f"{group}.{name}", node, None)

    if c.problems:
        head = "" if len(c.problems) == 1 else f"{len(c.problems)} problems in the config (nothing was built):\n  - "
        raise ConfigError(head + "\n  - ".join(c.problems))
    path = root.get("init_from")
    if isinstance(path, str) and path and not os.path.isfile(os.path.expanduser(path)):
        raise InputFileError(
            f"init_from={path!r}: no such file; pass a stage checkpoint of an earlier run (e.g. "
            "RUN/prior/checkpoints/best.ckpt) or init_from=null"
        )


def _check_stage(c: _Checker, name: str, data: Mapping[str, Any], batch_size: int | None) -> None:
    base = f"stage.{name}"
    node = c.resolve(base)
    if not isinstance(node, dict):
        c.add(base, node, "expected a stage config node")
        return
    for key, value in node.items():
        if key not in STAGE_KEYS:
            c.unknown(f"{base}.{key}", value, STAGE_KEYS, "a stage config")
    c.value(f"{base}.select", node.get("select", "best"), str, "stage")
    c.value(f"{base}.max_batches", node.get("max_batches"), typing.Optional[int], "stage")
    c.value(f"{base}.monitor", node.get("monitor", "val/epe"), str, "stage")
    cls, module = c.target(f"{base}.module", node.get("module"), "module")

    # joined rules on the module
    mpath = f"{base}.module"
    size = module.get("image_size")
    if isinstance(size, int) and not isinstance(size, bool) and size >= 1:
        data_size = data.get("image_size")
        if isinstance(data_size, int) and data_size != size:
            c.add(f"{mpath}.image_size", size, f"differs from data.image_size={data_size}: the model is sized for the "
                  "crops the data module makes; set both to the same value")  # fmt: skip
        backbone = module.get("backbone", "resnet18")
        if backbone in _backbones():
            problem = _crop_problem(backbone, size, batch_size)
            if problem:
                c.add(f"{mpath}.image_size", size, problem)
    options = module.get("deformation_options")
    if (
        module.get("deformation") == "fc" and isinstance(options, dict) and options.get("norm") == "batch"
        and batch_size == 1
    ):  # fmt: skip
        c.add(f"{mpath}.deformation_options.norm", "batch", "the FC deformation's BatchNorm1d needs training batches "
              "of ≥ 2 samples, but data.batch_size=1; use norm=layer or none, or a larger batch")  # fmt: skip

    # the stage's trainer: trainer with stage.<name>.trainer merged on
    over = node.get("trainer") if isinstance(node.get("trainer"), dict) else {}
    base_trainer = c.resolve("trainer")
    trainer = _merge(base_trainer, over)

    def tpath(key: str) -> str:
        return f"{base}.trainer.{key}" if key in over else f"trainer.{key}"

    _check_trainer(c, tpath, trainer, has_batches=node.get("max_batches") is not None)
    manual = False
    if cls is not None:
        from handpose.stages.adversarial import AdversarialStage

        manual = issubclass(cls, AdversarialStage)
    if manual:
        clip = trainer.get("gradient_clip_val")
        if clip not in (None, 0, 0.0):
            c.add(tpath("gradient_clip_val"), clip, f"stage {name} optimises manually and clips its own gradients "
                  f"({mpath}.gradient_clip); set {base}.trainer.gradient_clip_val=null")  # fmt: skip
        acc = trainer.get("accumulate_grad_batches", 1)
        if acc not in (None, 1):
            c.add(tpath("accumulate_grad_batches"), acc, f"stage {name} optimises manually: Lightning cannot "
                  f"accumulate its batches; set {base}.trainer.accumulate_grad_batches=1")  # fmt: skip


def _check_trainer(c: _Checker, tpath: Callable[[str], str], trainer: dict[str, Any], has_batches: bool) -> None:
    """The merged trainer node, each key named where it was set (``trainer.*`` or ``stage.<name>.trainer.*``)."""
    c.target("trainer", trainer, "trainer", key_path=tpath)
    epochs, steps = trainer.get("max_epochs"), trainer.get("max_steps", -1)
    if not has_batches and _number(epochs) and epochs < 1 and not (epochs == -1 and _number(steps) and steps > 0):
        c.add(tpath("max_epochs"), epochs, "must be ≥ 1 (or -1 together with trainer.max_steps > 0, or set the "
              "stage's max_batches)")  # fmt: skip


__all__ = [
    "validate_train_config", "signature_of", "select_options", "unknown_key_message", "type_problem",
    "encoder_feature_size", "SELECT", "KEEP", "RULES",
]  # fmt: skip
