"""Install-time byte-compilation (handpose.utils.precompile): what it compiles, that it writes where bytecode writing
is switched off, and that its module list covers what a run imports."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from handpose.utils.precompile import compile_all

#: Prints, as JSON, every module a run imported from a ``.py`` file of the environment or the project, and whether
#: its bytecode exists (in the cache this process uses: ``PYTHONPYCACHEPREFIX`` when set).
_DUMP = """
import importlib.util, json, os, sys, sysconfig
def modules():
    roots = tuple(os.path.realpath(sysconfig.get_paths()[k]) for k in ("purelib", "platlib")) + (os.path.realpath({src!r}),)
    out = {{}}
    for name, module in list(sys.modules.items()):
        path = getattr(module, "__file__", None)
        if path and path.endswith(".py") and os.path.isfile(path) and os.path.realpath(path).startswith(roots):
            out[name] = os.path.exists(importlib.util.cache_from_source(path))
    return out
"""


def _src() -> str:
    import handpose

    return str(Path(handpose.__file__).resolve().parents[1])


@pytest.mark.slow
def test_run_modules_are_compiled_with_writing_off_and_cover_a_smoke_run(tmp_path, cache_dir):
    """The precompile step, run where ``PYTHONDONTWRITEBYTECODE`` is set and with an empty bytecode cache
    (``PYTHONPYCACHEPREFIX``), leaves bytecode for every module it loaded; a smoke run of the entry point loads no
    module of the environment or the project that the step did not load (a new lazy import would fail here)."""
    dump = _DUMP.format(src=_src())
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "PYTHONPYCACHEPREFIX": str(tmp_path / "pyc"),
           "HANDPOSE_CACHE": cache_dir, "WANDB_MODE": "disabled"}  # fmt: skip
    pre = subprocess.run(
        [sys.executable, "-c", dump + textwrap.dedent("""
            from handpose.utils.precompile import import_run_modules
            import_run_modules()
            print(json.dumps(modules()))
        """)],
        check=False, capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip
    assert pre.returncode == 0, pre.stderr[-2000:]
    compiled = json.loads(pre.stdout.strip().splitlines()[-1])
    assert "handpose.train" in compiled and "torch" in compiled and len(compiled) > 1000
    assert [name for name, ok in compiled.items() if not ok] == []
    assert any((tmp_path / "pyc").rglob("*.pyc"))  # written to the prefix, although writing is off in that process

    run = subprocess.run(
        [sys.executable, "-c", dump + textwrap.dedent(f"""
            import atexit, runpy
            atexit.register(lambda: print("MODULES " + json.dumps(sorted(modules()))))
            sys.argv = ["handpose.train", "+experiment=smoke", "stages=[prior,generator,adversarial]",
                        "stage.prior.max_batches=2", "hydra.run.dir={tmp_path / 'run'}"]
            runpy.run_module("handpose.train", run_name="__main__")
        """)],
        check=False, capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    line = next(x for x in run.stdout.splitlines() if x.startswith("MODULES "))
    imported = json.loads(line.removeprefix("MODULES "))
    assert len(imported) > 1000
    assert sorted(set(imported) - set(compiled)) == []


def test_compile_all_compiles_and_skips_what_does_not_compile(tmp_path):
    """``--all``: every file under a root gets bytecode; a file this Python cannot compile is skipped and counted."""
    good, bad = tmp_path / "pkg" / "good.py", tmp_path / "pkg" / "sub" / "bad.py"
    bad.parent.mkdir(parents=True)
    good.write_text("X = 1\n")
    bad.write_text("def f(:\n")  # a syntax error, as a file written for a newer Python is here
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "fine.py").write_text("Y = 2\n")
    roots, failed = compile_all([tmp_path / "pkg", tmp_path / "other"], workers=1)
    assert (roots, failed) == (2, 1)
    cached = {p.name.split(".")[0] for p in tmp_path.rglob("*.pyc")}
    assert cached == {"good", "fine"}
