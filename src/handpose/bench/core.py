"""What every benchmark shares: the run context, interleaved timing and the figure record.

A *figure* is one ratio ``a / b`` of two things measured side by side in the same run (the project's way of doing
something, ``a``, against a reference, ``b``), never an absolute time alone. Timed sides are called in interleaved
repeats whose order rotates every repeat (A B, B A, A B, ...), so a burst of load from another process hits both
sides alike; each side's value is the median of its repeats after the warm-up repeats.

A *unit* is the smallest thing ``--only`` selects (``framework.prior``, ``limit``...); it returns one or more
figures whose ids start with the unit's id.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: Version of the JSON layout (``performance.json``); bump when a field changes meaning. 2: the run's ``size``
#: (``quick``, ``standard`` or ``full``) beside ``quick``; a version-1 run without ``--quick`` measured what
#: ``--full`` measures now.
SCHEMA_VERSION = 2

#: The sizes of a run (:attr:`Context.size`), smallest first.
SIZES = ("quick", "standard", "full")


@dataclass
class Context:
    """Settings of one ``python -m handpose.bench`` run, handed to every unit.

    Attributes:
        size: how much each benchmark measures — ``"quick"`` (a few iterations: a smoke run, not numbers),
            ``"standard"`` (the default: every figure in a few minutes on a 2-core CPU, fewer repeats and a shorter
            training for the precision group's EPE) or ``"full"`` (``--full``: the repeats and the 200-step
            trainings the figures of ``docs/performance.md`` are measured with). :meth:`pick` chooses by it.
        overrides: Hydra overrides of ``conf/train.yaml`` for "the default run's configuration" (``--quick`` adds
            ``+experiment=smoke`` and a small batch); extra ones from the command line come last.
        cache_dir: the synthetic-render cache (``paths.cache_dir``); None keeps the config's (``.cache``).
        work_dir: scratch folder for run folders, checkpoints, exported models (deleted by the caller).
        command: the command prefix that reproduces a unit (``python -m handpose.bench [--quick] [overrides]``).
        device: ``"cpu"`` or ``"cuda"`` (the GPU mode).
        steps: overrides the training steps of the precision group (``--steps``).
    """

    size: str = "standard"
    overrides: list[str] = field(default_factory=list)
    extra_overrides: list[str] = field(default_factory=list)
    cache_dir: str | None = None
    work_dir: Path = Path(".")
    device: str = "cpu"
    steps: int | None = None
    #: Things built once and shared between units (composed configs, data batches), keyed by the unit that needs them.
    memo: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.size not in SIZES:
            raise ValueError(f"benchmark size {self.size!r}: expected one of {', '.join(SIZES)}")

    @property
    def quick(self) -> bool:
        return self.size == "quick"

    def pick(self, quick: Any, standard: Any, full: Any) -> Any:
        """The value for this run's :attr:`size`: ``quick`` under ``--quick``, ``full`` under ``--full``, else
        ``standard``."""
        return {"quick": quick, "standard": standard, "full": full}[self.size]

    def command(self, unit_id: str, gpu: bool = False) -> str:
        """The command line that measures ``unit_id`` again (with this run's mode and extra overrides)."""
        parts = [
            "python -m handpose.bench",
            "--gpu" if gpu else "",
            f"--only {unit_id}",
            "" if self.size == "standard" else f"--{self.size}",
        ]
        parts += [_quote(o) for o in self.extra_overrides]
        return " ".join(p for p in parts if p)

    def all_overrides(self, *more: str) -> list[str]:
        return [*self.overrides, *self.extra_overrides, *more]

    def cached(self, key: str, build: Callable[[], Any]) -> Any:
        if key not in self.memo:
            self.memo[key] = build()
        return self.memo[key]


def run_size(result: dict[str, Any]) -> str:
    """The size a result JSON was measured at (one of :data:`SIZES`); a schema-1 JSON, written before the standard
    size existed, measured the full one unless it was quick."""
    return result.get("size") or ("quick" if result.get("quick") else "full")


def _quote(text: str) -> str:
    return f"'{text}'" if any(c in text for c in " []{},*") else text


# ----------------------------------------------------------------------------------------------------------------
# Timing
# ----------------------------------------------------------------------------------------------------------------


def timed_ms(fn: Callable[[], Any], sync: Callable[[], None] | None = None) -> float:
    """Milliseconds ``fn()`` takes (``sync`` is called before both clock reads, e.g. ``torch.cuda.synchronize``)."""
    if sync:
        sync()
    t0 = time.perf_counter()
    fn()
    if sync:
        sync()
    return (time.perf_counter() - t0) * 1e3


def interleave(
    sides: dict[str, Callable[[], float | list[float]]], repeats: int, warmup: int = 1
) -> dict[str, list[float]]:
    """Call every side once per repeat, the order rotated each repeat; ``warmup`` leading repeats are dropped.

    A side returns its own measurement (a number, or a list of numbers whose median is taken: e.g. the step times of
    one block of training steps). Returns ``{side: [value per kept repeat]}``.
    """
    names = list(sides)
    kept: dict[str, list[float]] = {n: [] for n in names}
    for i in range(warmup + repeats):
        k = i % len(names)
        for name in names[k:] + names[:k]:
            value = sides[name]()
            if isinstance(value, (list, tuple)):
                value = statistics.median(value) if value else float("nan")
            if i >= warmup:
                kept[name].append(float(value))
    return kept


def interleave_calls(
    fns: dict[str, Callable[[], Any]], repeats: int, warmup: int = 1, sync: Callable[[], None] | None = None
) -> dict[str, list[float]]:
    """:func:`interleave` of plain callables, each timed in milliseconds."""
    return interleave({n: (lambda f=f: timed_ms(f, sync)) for n, f in fns.items()}, repeats, warmup)


def median(values: Iterable[float]) -> float:
    vals = [v for v in values if not math.isnan(v)]
    return statistics.median(vals) if vals else float("nan")


def iqr(values: list[float]) -> float:
    """Interquartile range (0 with fewer than 2 values)."""
    if len(values) < 2:
        return 0.0
    q1, q3 = _quartiles(values)
    return q3 - q1


# ----------------------------------------------------------------------------------------------------------------
# Figures
# ----------------------------------------------------------------------------------------------------------------


def side(label: str, value: float, unit: str, samples: list[float] | None = None, **extra: Any) -> dict[str, Any]:
    """One side of a figure: what it is, its value (a median), the unit, the per-repeat values and any extras."""
    out: dict[str, Any] = {"label": label, "value": _num(value), "unit": unit}
    if samples is not None:
        out["samples"] = [_num(s) for s in samples]
        out["iqr"] = _num(iqr(list(samples)))
    out.update({k: _num(v) if isinstance(v, float) else v for k, v in extra.items()})
    return out


def timed_side(label: str, samples: list[float], unit: str = "ms", **extra: Any) -> dict[str, Any]:
    """A side whose value is the median of ``samples``."""
    return side(label, median(samples), unit, samples, **extra)


def figure(
    ctx: Context,
    fig_id: str,
    title: str,
    a: dict[str, Any],
    b: dict[str, Any],
    repeats: int,
    meaning: str,
    better: str = "lower",
    target: tuple[str, float] | None = None,
    settings: dict[str, Any] | None = None,
    notes: list[str] | None = None,
    unit_id: str | None = None,
    warmup: int | None = None,
    gpu: bool = False,
    paired: bool = False,
) -> dict[str, Any]:
    """The record of one figure: ``ratio = a["value"] / b["value"]``, or with ``paired`` the median of the per-sample
    ratios (``a``'s and ``b``'s i-th samples measured as one pair, e.g. two training steps in step).

    Args:
        meaning: what the ratio says, e.g. ``"Lightning time / plain time per step"``.
        better: ``"lower"`` or ``"higher"`` (which direction of the ratio is good), or ``"none"``.
        target: ``("<=", 1.05)`` or ``(">=", 0.9)``: the project's goal for the ratio, if it has one.
        unit_id: the unit that produced it (the command measures that unit); default: ``fig_id``'s first two parts.
    """
    av, bv = a.get("value"), b.get("value")
    ratio = av / bv if isinstance(av, (int, float)) and isinstance(bv, (int, float)) and bv else None
    spread = repeat_ratios(a, b)
    if paired:
        if spread is None:
            raise ValueError(f"figure {fig_id}: paired=True needs samples of the same length on both sides")
        ratio = spread["median"]
    if ratio is not None and not math.isfinite(ratio):
        ratio = None
    meets = None
    if target is not None and ratio is not None:
        meets = ratio <= target[1] if target[0] == "<=" else ratio >= target[1]
    ci = None if spread is None else (spread.get("ci_low"), spread.get("ci_high"))
    return {
        "id": fig_id,
        "group": fig_id.split(".")[0],
        "title": title,
        "ratio": _num(ratio),
        "meaning": meaning,
        "better": better,
        "target": None if target is None else {"op": target[0], "value": target[1]},
        "meets_target": meets,
        "repeat_ratios": spread,
        "target_within_spread": (
            None if spread is None or target is None else bool(spread["q1"] <= target[1] <= spread["q3"])
        ),
        "target_within_ci": (
            None if ci is None or ci[0] is None or target is None else bool(ci[0] <= target[1] <= ci[1])
        ),
        "paired": bool(paired),
        "a": a,
        "b": b,
        "repeats": int(repeats),
        "warmup": warmup,
        "command": ctx.command(unit_id or ".".join(fig_id.split(".")[:2]), gpu=gpu),
        "settings": settings or {},
        "notes": list(notes or []),
        "skipped": None,
    }


def repeat_ratios(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any] | None:
    """The spread of a figure's ratio over its repeats: ``a``'s and ``b``'s i-th samples were measured next to each
    other (interleaved repeats, or lockstep training steps on the same batch), so their ratio is one repeat's own
    estimate of the figure, free of the load drifting between repeats. Returns the median and the quartiles of those
    per-repeat ratios (``n`` of them), or None where the sides have no samples of the same length to pair."""
    sa, sb = a.get("samples"), b.get("samples")
    if not sa or not sb or len(sa) != len(sb):
        return None
    per = [x / y for x, y in zip(sa, sb) if isinstance(x, (int, float)) and isinstance(y, (int, float)) and y]
    per = [r for r in per if math.isfinite(r)]
    if not per:
        return None
    q1, q3 = (per[0], per[0]) if len(per) < 2 else _quartiles(per)
    low, high = median_interval(per)
    return {
        "median": _num(statistics.median(per)),
        "q1": _num(q1),
        "q3": _num(q3),
        "n": len(per),
        "ci_low": _num(low),
        "ci_high": _num(high),
    }


def median_interval(values: list[float], level: float = 0.95) -> tuple[float | None, float | None]:
    """A distribution-free confidence interval of the median: the order statistics ``x_(k)`` and ``x_(n-k+1)`` with
    the largest ``k`` for which ``2 · P(Binomial(n, 1/2) < k) ≤ 1 - level`` (the sign-test interval; e.g. Conover,
    *Practical Nonparametric Statistics*, 3rd ed., 1999, §3.2). ``(None, None)`` where ``n`` is too small for the
    level (fewer than 6 values at 95 %)."""
    xs = sorted(values)
    n = len(xs)
    k, below = 0, 0.0  # below = P(B < k + 1) as k grows
    while k < n // 2:
        below += math.comb(n, k) / 2**n
        if 2 * below > 1 - level:
            break
        k += 1
    if k == 0:
        return None, None
    return xs[k - 1], xs[n - k]


def _quartiles(values: list[float]) -> tuple[float, float]:
    q = statistics.quantiles(values, n=4, method="inclusive")
    return q[0], q[2]


def skipped(
    ctx: Context,
    fig_id: str,
    title: str,
    reason: str,
    unit_id: str | None = None,
    gpu: bool = False,
    notes: list[str] | None = None,
) -> dict[str, Any]:
    """A figure that could not be measured in this run, and why (same keys as :func:`figure`, values empty)."""
    return {
        "id": fig_id,
        "group": fig_id.split(".")[0],
        "title": title,
        "ratio": None,
        "meaning": "",
        "better": "none",
        "target": None,
        "meets_target": None,
        "repeat_ratios": None,
        "target_within_spread": None,
        "target_within_ci": None,
        "paired": False,
        "a": None,
        "b": None,
        "repeats": 0,
        "warmup": None,
        "command": ctx.command(unit_id or ".".join(fig_id.split(".")[:2]), gpu=gpu),
        "settings": {},
        "notes": list(notes or []),
        "skipped": reason,
    }


def _num(x: Any) -> Any:
    """A float rounded to 6 significant digits (JSON stays readable); NaN/inf → None; anything else unchanged."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return x
    if isinstance(x, int):
        return x
    if not math.isfinite(x):
        return None
    return float(f"{x:.6g}")


@dataclass
class Unit:
    """One selectable benchmark: ``run(ctx)`` returns its figures."""

    id: str
    run: Callable[[Context], list[dict[str, Any]]]
    about: str
    gpu: bool = False
