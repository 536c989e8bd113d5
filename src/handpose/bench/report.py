"""The Markdown summary (``docs/performance.md``) of a benchmark run's JSON.

The file has three parts: a banner (for ``--quick`` runs: "quick smoke numbers, not the benchmark"; for standard-size
runs, what they measure less than ``--full``), the
hand-written introduction, which is kept as it is when the file is regenerated, and the generated part below the
``GENERATED`` marker: the run, a summary table and one section per figure, each with the command that measures it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from handpose.bench.core import run_size

BANNER_START = "<!-- handpose.bench:banner (rewritten by python -m handpose.bench) -->"
BANNER_END = "<!-- /handpose.bench:banner -->"
GENERATED = "<!-- handpose.bench:generated: everything below this line is written by python -m handpose.bench -->"

GROUPS = {
    "framework": "1. Framework: Lightning vs a plain PyTorch loop",
    "precision": "2. Precision and layout",
    "data": "3. Data",
    "end_to_end": "4. End to end",
    "limit": "5. The limit",
    "pieces": "6. Pieces",
    "inference": "7. Inference",
    "memory": "8. Memory",
    "gpu": "9. GPU (paper configuration)",
}

DEFAULT_INTRO = """# Performance

Every figure is a ratio of two things measured side by side in the same run (medians of interleaved repeats after
warm-up); absolute times are shown next to it only for orientation. `python -m handpose.bench` measures them
(`--only NAME` for one, `--quick` for a smoke run, `--full` for the full repeats, `--docs` to rewrite this page).
"""

GPU_NOT_RUN = (
    "**Not run: no GPU was available** when this page was written. On a machine with one GPU, "
    "`bash benchmarks/gpu_paper_config.sh` measures the paper configuration (ResNet-50 at 224 px, batch 64, bf16) in a "
    "few minutes: training img/s per stage (Lightning vs the plain loop) and the data loader's headroom. It writes "
    "`performance_gpu.json` into its output folder; copy that file next to `docs/performance.json` and run "
    "`python -m handpose.bench --report docs/performance.json` to put the numbers here, beside the CPU ones."
)


def read_intro(path: Path) -> str | None:
    """The hand-written part of an existing summary (between the banner and the generated part), or None."""
    if not path.is_file():
        return None
    text = path.read_text()
    if BANNER_END in text:
        text = text.split(BANNER_END, 1)[1]
    if GENERATED not in text:
        return None
    intro = text.split(GENERATED, 1)[0].strip("\n")
    return intro or None


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "–"
    if isinstance(x, bool):
        return str(x)
    if isinstance(x, int):
        return f"{x:,}"
    if isinstance(x, float):
        if x == 0:
            return "0"
        mag = abs(x)
        if mag >= 1000:
            return f"{x:,.0f}"
        if mag >= 100:
            return f"{x:.1f}"
        return f"{x:.{digits}g}"
    return str(x)


def _side(s: dict[str, Any] | None) -> str:
    if not s:
        return "–"
    return f"{_fmt(s.get('value'))} {s.get('unit', '')}".strip()


def _target(fig: dict[str, Any]) -> str:
    t = fig.get("target")
    if not t:
        return ""
    met = fig.get("meets_target")
    mark = "met" if met else ("**not met**" if met is False else "–")
    r = fig.get("repeat_ratios")
    if r and r.get("ci_low") is not None:  # enough repeats for a 95 % interval of their median ratio
        what = "the per-step ratios' median" if fig.get("paired") else "the per-repeat ratios' median"
        interval = f"{_fmt(r['ci_low'])}–{_fmt(r['ci_high'])}"
        if fig.get("target_within_ci"):
            mark += f" (undecided: the 95 % interval of {what}, {interval}, spans it)"
        else:
            mark += f" (the 95 % interval of {what}: {interval})"
    elif fig.get("target_within_spread") and r:
        mark += f" (undecided: the repeats' middle half, {_fmt(r['q1'])}–{_fmt(r['q3'])}, spans it)"
    return f"{'≤' if t['op'] == '<=' else '≥'} {t['value']}: {mark}"


def banner(result: dict[str, Any]) -> str:
    size = run_size(result)
    if size == "standard":
        return (
            "> **Standard-size numbers.** They come from `python -m handpose.bench` without `--full`: every figure in "
            "a few minutes, with fewer repeats per figure, 40-step trainings for the precision group's EPE and "
            "no `torch.compile` copy. Ratios are medians of fewer repeats, so their spread is "
            "wider; the documented figures come from `python -m handpose.bench --full --docs` on a quiet machine."
        )
    if size == "quick":
        return (
            "> **Quick smoke numbers, not the benchmark.** They come from `python -m handpose.bench --quick` (a few "
            "iterations of every benchmark, small batches, on a machine shared with other jobs): they show that each "
            "measurement runs and what it reports, not how fast anything is. Regenerate this page with a full run on "
            "a quiet machine: `python -m handpose.bench --full --docs`."
        )
    return (
        f"> Numbers of `{result.get('command', 'python -m handpose.bench')}` on {result['machine'].get('cpu', '?')} "
        f"({result.get('started', '')})."
    )


def render(result: dict[str, Any], gpu: dict[str, Any] | None = None, intro: str | None = None) -> str:
    """The whole Markdown page for ``result`` (and the GPU run's JSON ``gpu``, if there is one)."""
    lines = [BANNER_START, banner(result), BANNER_END, "", (intro or DEFAULT_INTRO).strip("\n"), "", GENERATED, ""]
    lines += _run_section(result, "The run")
    figures = result.get("figures", [])
    lines += ["## Summary", "", "| figure | ratio | a | b | target |", "|---|---:|---:|---:|---|"]
    for f in figures:
        ratio = f"{_fmt(f['ratio'])}×" if f.get("ratio") is not None else "skipped"
        lines.append(
            f"| [`{f['id']}`](#{_anchor(f)}) | {ratio} | {_side(f.get('a'))} | {_side(f.get('b'))} | {_target(f)} |"
        )
    lines.append("")
    for group, title in GROUPS.items():
        if group == "gpu":
            continue
        figs = [f for f in figures if f["group"] == group]
        if not figs:
            continue
        lines += [f"## {title}", ""]
        for f in figs:
            lines += _figure_section(f)
    lines += [f"## {GROUPS['gpu']}", ""]
    if gpu and gpu.get("figures"):
        lines += _run_section(gpu, "The GPU run", level=3)
        for f in gpu["figures"]:
            lines += _figure_section(f)
    else:
        lines += [GPU_NOT_RUN, ""]
    return "\n".join(lines).rstrip("\n") + "\n"


def _anchor(f: dict[str, Any]) -> str:
    return f["id"].replace(".", "-").lower()


def _run_section(result: dict[str, Any], title: str, level: int = 2) -> list[str]:
    m = result.get("machine", {})
    load = result.get("load_average") or {}
    lines = [f"{'#' * level} {title}", ""]
    lines.append(f"- command: `{result.get('command', '')}`")
    lines.append(
        f"- started {result.get('started', '?')}, {result.get('seconds', 0):.0f} s in all"
        f" ({run_size(result)} size)"
    )
    lines.append(
        f"- machine: {m.get('cpu', '?')}, {m.get('cores', '?')} cores, {m.get('torch_threads', '?')} torch "
        f"threads{', ' + m['gpu'] if m.get('gpu') else ''}; {m.get('cpu_features', '')}"
        + (f"; default precision here: {m['default_precision']}" if m.get("default_precision") else "")
    )
    if load:
        lines.append(
            f"- load average (1 min) before the run {load.get('start', '?')}, after it {load.get('end', '?')} "
            f"(the run itself adds up to about {m.get('cores', '?')}; well above 0 before it: other processes were "
            "using the cores)"
        )
    for rerun in result.get("reruns", []):
        lines.append(
            f"- rerun {rerun['started']} ({rerun['seconds']:.0f} s), its figures replace the first run's: "
            f"`{rerun['command']}`"
        )
    versions = ", ".join(f"{k} {v}" for k, v in (m.get("versions") or {}).items())
    lines.append(f"- versions: {versions}")
    if result.get("overrides"):
        lines.append(f"- configuration: `conf/train.yaml` with `{' '.join(result['overrides'])}`")
    else:
        lines.append("- configuration: `conf/train.yaml` as it is (the default run)")
    failed = list(result.get("errors", []))
    if failed:
        lines.append(f"- **{len(failed)} unit(s) failed**: " + ", ".join(f"`{e['unit']}`" for e in failed))
    lines.append("")
    return lines


def _figure_section(f: dict[str, Any]) -> list[str]:
    lines = [f'<a id="{_anchor(f)}"></a>', f"### `{f['id']}`: {f['title']}", ""]
    if f.get("skipped"):
        lines += [f"{f['skipped']}", "", f"command: `{f['command']}`", ""]
        return lines
    target = _target(f)
    lines.append(f"**ratio {_fmt(f['ratio'])}×** = {f['meaning']}{f'; target {target}' if target else ''}")
    lines.append("")
    for key in ("a", "b"):
        s = f[key]
        extra = ", ".join(
            f"{k} {_fmt(v)}" for k, v in s.items() if k not in ("label", "value", "unit", "samples", "iqr")
        )
        spread = f"; IQR {_fmt(s['iqr'])}" if "iqr" in s and len(s.get("samples", [])) > 1 else ""
        n = len(s.get("samples", [])) if "samples" in s else None
        of = f" (median of {n}{spread})" if n and n > 1 else ""
        lines.append(f"- {key}: {s['label']}: {_side(s)}{of}{'; ' + extra if extra else ''}")
    if f.get("settings"):
        lines.append(
            "- settings: "
            + ", ".join(
                f"{k} {_fmt(v) if not isinstance(v, (dict, list)) else json.dumps(v)}" for k, v in f["settings"].items()
            )
        )
    warm = f", after {f['warmup']} warm-up" if f.get("warmup") else ""
    lines.append(f"- repeats: {f['repeats']}{warm}")
    r = f.get("repeat_ratios")
    if r and r["n"] > 1:
        ci = r.get("ci_low")
        interval = f", 95 % interval of the median {_fmt(ci)}–{_fmt(r['ci_high'])}" if ci is not None else ""
        lines.append(
            f"- the ratio of each repeat's two sides (measured next to each other): median {_fmt(r['median'])}, "
            f"middle half {_fmt(r['q1'])}–{_fmt(r['q3'])} ({r['n']} repeats{interval})"
        )
    for note in f.get("notes", []):
        lines.append(f"- {note}")
    lines += ["", f"command: `{f['command']}`", ""]
    return lines


def write(
    path: Path, result: dict[str, Any], gpu: dict[str, Any] | None = None, intro_from: Path | None = None
) -> None:
    """Write the page for ``result`` to ``path``, keeping the hand-written introduction ``path`` already has, or else
    taking that of ``intro_from`` (e.g. ``docs/performance.md`` for a run's own folder)."""
    intro = read_intro(path) or (read_intro(intro_from) if intro_from is not None else None)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render(result, gpu, intro))
