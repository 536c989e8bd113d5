"""``python -m handpose.bench``: run the benchmarks, write ``performance.json`` and ``performance.md``.

    python -m handpose.bench                         # everything (CPU) in a few minutes, into outputs/bench/<time>/
    python -m handpose.bench --full                  # the full repeats and 200-step trainings (15-30 min)
    python -m handpose.bench --docs                  # the full size (--full), into docs/performance.{json,md}
    python -m handpose.bench --only framework,limit  # a subset: groups, units or figure-id prefixes
    python -m handpose.bench --quick                 # a few iterations of everything (smoke numbers)
    python -m handpose.bench --gpu                   # the paper configuration on one GPU (performance_gpu.json)
    python -m handpose.bench --report docs/performance.json   # regenerate the Markdown from a JSON
    python -m handpose.bench --list                  # the units
    python -m handpose.bench --only framework model=resnet50  # trailing Hydra overrides of conf/train.yaml

Exit status 0 when every selected unit ran (skipped figures included), 1 when one failed (its error is in the
JSON and the Markdown), 2 for a bad command line.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shutil
import sys
import tempfile
import time
import traceback
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from handpose.bench import UNITS, select_units
from handpose.bench.core import SCHEMA_VERSION, Context, run_size, skipped

#: ``--quick`` on the CPU: the smoke experiment (48 training images of 64 px, one stage epoch) with batch 4.
QUICK_OVERRIDES = ["+experiment=smoke", "data.batch_size=4"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m handpose.bench",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    p.add_argument("overrides", nargs="*", help="Hydra overrides of conf/train.yaml for every unit (KEY=VALUE)")
    p.add_argument("--only", default=None, help="comma-separated groups, units or figure ids (see --list)")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="a few iterations of every benchmark (smoke numbers)")
    size.add_argument(
        "--full",
        action="store_true",
        help="the full repeats and 200-step precision trainings (the documented figures; about 15-30 min on 2 cores)",
    )
    p.add_argument("--out", type=Path, default=None, help="output folder (default outputs/bench/<time>)")
    p.add_argument(
        "--docs",
        action="store_true",
        help="also write docs/performance.json and docs/performance.md (at the full size unless --quick)",
    )
    p.add_argument("--gpu", action="store_true", help="the GPU mode: the paper configuration on one GPU")
    p.add_argument(
        "--device",
        default="cuda",
        choices=["cuda", "cpu"],
        help="--gpu only: cpu runs the GPU mode's code on the CPU (a check where there is no GPU)",
    )
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's own)")
    p.add_argument(
        "--steps", type=int, default=None, help="training steps of the precision group (default 40, --full 200)"
    )
    p.add_argument(
        "--cache-dir", default=None, help="synthetic render cache (default: paths.cache_dir, HANDPOSE_CACHE)"
    )
    p.add_argument("--report", type=Path, default=None, metavar="JSON", help="only write the Markdown of this JSON")
    p.add_argument("--list", action="store_true", help="list the units and exit")
    return p


def machine_info() -> dict[str, Any]:
    import torch

    from handpose.utils.hardware import auto_precision

    cpu, flags = platform.processor() or "?", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and cpu in ("?", "", "x86_64"):
                cpu = line.split(":", 1)[1].strip()
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    versions: dict[str, str | None] = {"python": platform.python_version(), "torch": torch.__version__}
    for name in ("lightning", "torchvision", "onnxruntime", "torch_geometric", "smplx", "mediapipe"):
        try:
            import importlib.metadata as md

            versions[name] = md.version(name.replace("_", "-")) if name != "torch_geometric" else md.version(name)
        except Exception:  # noqa: BLE001 - not installed
            versions[name] = None
    info = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "platform": platform.platform(),
        "cpu_features": " ".join(
            sorted(f for f in flags if f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile"))
        ),
        # what trainer.precision resolves to on this machine (handpose.utils.hardware)
        "default_precision": auto_precision("cpu"),
        "versions": {k: v for k, v in versions.items() if v},
    }
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name()
    return info


def _size(args: argparse.Namespace) -> str:
    """The run's size; ``--docs`` measures at the full size unless ``--quick`` says otherwise, so that the documented
    figures are always full-size ones and a partial ``--docs`` run merges into them (a run of another size would
    replace them)."""
    return "quick" if args.quick else "full" if args.full or args.docs else "standard"


def _load(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _merge(old: dict[str, Any] | None, new: dict[str, Any], ran: list[str]) -> dict[str, Any]:
    """``new``'s figures replace those of the units that ran in ``old`` (a partial ``--docs`` run), when both runs are
    of the same mode and configuration (the page then lists the rerun under the first run); otherwise ``new``."""
    if not old or run_size(old) != run_size(new) or old.get("overrides") != new.get("overrides"):
        return new
    order = [u.id for u in UNITS]

    def unit_of(fig: dict[str, Any]) -> str:
        return next(
            (u for u in sorted(order, key=len, reverse=True) if fig["id"] == u or fig["id"].startswith(u + ".")),
            fig["id"],
        )

    kept = [f for f in old.get("figures", []) if unit_of(f) not in ran]
    figures = sorted(
        kept + new["figures"], key=lambda f: order.index(unit_of(f)) if unit_of(f) in order else len(order)
    )
    errors = [e for e in old.get("errors", []) if e["unit"] not in ran] + new.get("errors", [])
    rerun = {"command": new["command"], "started": new["started"], "seconds": new["seconds"], "units": ran}
    return {
        **old,
        "figures": figures,
        "errors": errors,
        "units": {**old.get("units", {}), **new.get("units", {})},
        "reruns": [*old.get("reruns", []), rerun],
    }


def _one_line(fig: dict[str, Any]) -> str:
    if fig.get("skipped"):
        return f"  {fig['id']:<44} {fig['skipped']}"
    a, b = fig["a"], fig["b"]
    if fig.get("ratio") is None or a.get("value") is None or b.get("value") is None:
        return f"  {fig['id']:<44} no ratio ({a.get('value')} {a['unit']} vs {b.get('value')} {b['unit']})"
    target = ""
    if fig.get("target"):
        t = fig["target"]
        target = f"  target {t['op']} {t['value']}: {'met' if fig['meets_target'] else 'NOT met'}"
        r = fig.get("repeat_ratios") or {}
        if r.get("ci_low") is not None:
            undecided = "undecided: " if fig.get("target_within_ci") else ""
            target += f" ({undecided}95 % interval {r['ci_low']:.3g}–{r['ci_high']:.3g})"
        elif fig.get("target_within_spread"):
            target += " (within the repeats' spread)"
    return (
        f"  {fig['id']:<44} {fig['ratio']:>8.3f}x   {a['value']:.4g} {a['unit']} vs {b['value']:.4g} {b['unit']}"
        f"{target}"
    )


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    args.argv = argv
    from handpose.bench import report
    from handpose.utils.config import PROJECT_ROOT

    docs = PROJECT_ROOT / "docs"
    if args.report is not None:
        result = _load(args.report)
        if result is None:
            print(f"error: --report {args.report}: not a readable benchmark JSON", file=sys.stderr)
            return 2
        gpu = _load(args.report.with_name("performance_gpu.json"))
        target = docs / "performance.md" if args.docs else args.report.with_suffix(".md")
        report.write(target, result, gpu, intro_from=docs / "performance.md")
        print(f"wrote {target}")
        return 0

    pool = [u for u in UNITS if u.gpu == args.gpu]
    if args.list:
        for u in pool:
            print(f"{u.id:<30} {u.about}")
        return 0
    try:
        units = select_units(pool, args.only)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    import torch

    os.environ.setdefault("WANDB_MODE", "disabled")
    if args.threads:
        torch.set_num_threads(args.threads)
    with _quiet_console():
        return _run(args, units, docs)


@contextlib.contextmanager
def _quiet_console() -> Iterator[None]:
    """The training entry point's quiet console (Lightning's info lines and known-harmless warnings dropped) for the
    duration of the run, then the caller's settings back (``main`` also runs inside test processes)."""
    import logging

    from handpose.train import configure_console

    names = ("lightning.pytorch", "lightning.fabric")
    levels = {n: logging.getLogger(n).level for n in names}
    with warnings.catch_warnings():
        configure_console(False)
        try:
            yield
        finally:
            logging.captureWarnings(False)
            for n, level in levels.items():
                logging.getLogger(n).setLevel(level)


def _run(args: argparse.Namespace, units: list[Any], docs: Path) -> int:
    from handpose.bench import report
    from handpose.utils.config import PROJECT_ROOT

    if args.gpu:
        from handpose.bench.gpu import PAPER

        base = list(PAPER)
    else:
        base = list(QUICK_OVERRIDES) if args.quick else []
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = args.out or PROJECT_ROOT / "outputs" / "bench" / (stamp + ("-gpu" if args.gpu else ""))
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="handpose-bench-"))
    ctx = Context(
        size=_size(args),
        overrides=base,
        extra_overrides=list(args.overrides),
        cache_dir=args.cache_dir or os.environ.get("HANDPOSE_CACHE"),
        work_dir=work,
        device=args.device if args.gpu else "cpu",
        steps=args.steps,
    )
    command = " ".join(["python -m handpose.bench", *args.argv])
    result: dict[str, Any] = {
        "schema": SCHEMA_VERSION,
        "command": command,
        "quick": args.quick,
        "size": ctx.size,
        "gpu": args.gpu,
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
        "overrides": [*base, *args.overrides],
        "machine": machine_info(),
        "load_average": {"start": round(os.getloadavg()[0], 2)},
        "units": {},
        "errors": [],
        "figures": [],
    }
    started = time.perf_counter()
    print(f"handpose.bench: {len(units)} unit(s), {ctx.size} size, output {out}", flush=True)
    try:
        for i, unit in enumerate(units, 1):
            t0 = time.perf_counter()
            print(f"[{i}/{len(units)}] {unit.id}: {unit.about}", flush=True)
            try:
                figures = unit.run(ctx)
                error = None
            except Exception as e:  # noqa: BLE001 - one failing unit must not lose the others' numbers
                error = f"{type(e).__name__}: {e}"
                result["errors"].append({"unit": unit.id, "error": error, "traceback": traceback.format_exc()})
                figures = [skipped(ctx, unit.id, unit.about, f"failed: {error.splitlines()[0][:300]}", gpu=unit.gpu)]
            seconds = time.perf_counter() - t0
            result["units"][unit.id] = {
                "seconds": round(seconds, 1),
                "figures": [f["id"] for f in figures],
                "error": error,
            }
            result["figures"].extend(figures)
            for f in figures:
                print(_one_line(f), flush=True)
            print(f"  ({seconds:.1f} s)", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    result["seconds"] = round(time.perf_counter() - started, 1)
    result["load_average"]["end"] = round(os.getloadavg()[0], 2)

    name = "performance_gpu.json" if args.gpu else "performance.json"
    (out / name).write_text(json.dumps(result, indent=1, default=str) + "\n")
    cpu_result = _load(out / "performance.json") if args.gpu else result
    gpu_result = result if args.gpu else _load(out / "performance_gpu.json")
    if cpu_result is not None:
        report.write(out / "performance.md", cpu_result, gpu_result, intro_from=docs / "performance.md")
    print(f"wrote {out / name}" + (f" and {out / 'performance.md'}" if cpu_result is not None else ""))
    if args.docs:
        ran = [u.id for u in units]
        if args.gpu:
            (docs / "performance_gpu.json").write_text(json.dumps(result, indent=1, default=str) + "\n")
            print(f"wrote {docs / 'performance_gpu.json'}")
            cpu_docs = _load(docs / "performance.json")
            if cpu_docs is not None:
                report.write(docs / "performance.md", cpu_docs, result)
                print(f"wrote {docs / 'performance.md'}")
        else:
            merged = _merge(_load(docs / "performance.json"), result, ran) if args.only else result
            (docs / "performance.json").write_text(json.dumps(merged, indent=1, default=str) + "\n")
            report.write(docs / "performance.md", merged, _load(docs / "performance_gpu.json"))
            print(f"wrote {docs / 'performance.json'} and {docs / 'performance.md'}")
    print(f"done in {result['seconds']:.0f} s; {len(result['errors'])} unit(s) failed")
    return 1 if result["errors"] else 0


if __name__ == "__main__":
    sys.exit(main())
