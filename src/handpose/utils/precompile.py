"""Byte-compile the environment at install time: what the default run imports, or everything.

``python -m handpose.utils.precompile`` imports the modules that ``python -m handpose.train`` and its render workers
import, with bytecode writing switched on, so every process of the run finds them compiled. ``--all`` compiles every
Python file of the environment and of the project on all cores instead.

Why the Makefile does this instead of letting pip byte-compile: ``pip install`` compiles every file it installs, one
after another in one process — the runtime environment holds about 13 400 (torch and its CUDA-wheel dependencies,
sympy, scipy, wandb, onnx, ...), of which a run imports about 4 000. On a 2-vCPU AMD EPYC, side by side from
nothing, the Makefile's runtime install (venv, pip, the project) took 90.7 s with pip compiling and 68.1 s with
``--no-compile`` and this module (about 14 s of it), with the same import time afterwards. Compiling
nothing at all is not an option where ``PYTHONDONTWRITEBYTECODE`` is set (some containers and CI images set it):
every process then compiles what it imports in memory again — 14.5 instead of 6.4 s to import ``handpose.train``,
paid by the run and by each render worker. The test extras (``make test``) compile the rest with ``--all``.

Files that do not compile for this Python (torch ships one written for Python 3.12) are skipped, as pip skips them;
the summary line counts the folders that hold one.
"""

from __future__ import annotations

import argparse
import compileall
import importlib
import os
import sys
import sysconfig
import time
from importlib.util import cache_from_source
from pathlib import Path

#: What a default run imports beyond ``handpose.train``'s own imports: the stages, data and models it builds, the
#: renderer its workers run, pydantic's validation of the composed config, and what Hydra, Lightning and tqdm import
#: lazily while a run starts (a name a future release drops is skipped: this only saves time).
RUN_MODULES = (
    "handpose.train",
    "handpose.stages",
    "handpose.callbacks",
    "handpose.data.datamodule",
    "handpose.data.synthetic",
    "handpose.hand.embedded",
    "handpose.report",
    "handpose.tables",
    "pydantic",
    "pydantic.fields",
    "pydantic.types",
    "pydantic.type_adapter",
    "pydantic.functional_validators",
    "pydantic.json_schema",
    "pydantic.plugin._loader",
    "pydantic._internal._validators",
    "annotated_types",
    "hydra._internal.logging_config",
    "omegaconf._impl",
    "antlr4.LL1Analyzer",
    "fsspec.implementations.chained",
    "rich._emoji_codes",
    "torch.utils.serialization",
    "tqdm.auto",
)


def import_run_modules(modules: tuple[str, ...] = RUN_MODULES) -> list[str]:
    """Import ``modules`` and Hydra's plugins with bytecode writing on; returns the names loaded afterwards."""
    sys.dont_write_bytecode = False
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError:
            pass
    from hydra.core.plugins import Plugins

    Plugins.instance()  # imports every installed Hydra plugin, as composing a run's config does
    for module in list(sys.modules.values()):  # those imported before writing was on (this package's own parents)
        path = getattr(module, "__file__", None)
        if path and path.endswith(".py") and os.path.isfile(path) and not os.path.exists(cache_from_source(path)):
            compileall.compile_file(path, quiet=2)
    return sorted(sys.modules)


def compile_all(roots: list[Path], workers: int = 0) -> tuple[int, int]:
    """Compile every ``.py`` under ``roots`` (``workers=0``: one process per core); returns (roots, failures).

    A file that does not compile is skipped; the count of roots holding such a file is returned instead of raising,
    as pip's own compile step skips it.
    """
    failed = 0
    for root in roots:
        ok = compileall.compile_dir(str(root), quiet=2, workers=workers)
        failed += not ok
    return len(roots), failed


def _roots() -> list[Path]:
    paths = {Path(sysconfig.get_paths()[key]) for key in ("purelib", "platlib")}
    project = Path(__file__).resolve().parents[1]  # the handpose package (an editable install lives outside them)
    paths.add(project)
    return sorted(p for p in paths if p.is_dir())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m handpose.utils.precompile", description=__doc__.split("\n\n")[0])
    parser.add_argument("--all", action="store_true", help="compile every file of the environment, on all cores")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    if args.all:
        roots, failed = compile_all(_roots())
        note = f" ({failed} with files that do not compile for this Python, skipped)" if failed else ""
        print(f"byte-compiled {roots} folders in {time.perf_counter() - start:.1f} s{note}")
    else:
        loaded = import_run_modules()
        print(f"byte-compiled the {len(loaded)} modules a run imports in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
