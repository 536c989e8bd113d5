"""The notebooks of ``notebooks/``: each runs top to bottom at a tiny budget, and none is committed with outputs.

Execution (``slow``): every notebook is run with nbclient in a fresh kernel whose working directory is a temporary
folder, with ``HANDPOSE_ROOT`` there (so its runs, ``outputs/`` and the stage index never land in the checkout) and
the session's render cache as ``HANDPOSE_CACHE``. Its ``parameters`` cell is replaced by :data:`TINY`. A cell that
raises fails the test, and so does a notebook that shows no figure or prints a path into the checkout's ``outputs/``.

Measured on the project's 2-core CPU machine (``pytest tests/test_notebooks.py --durations=0``, 2026-12-18; kernel
start and imports included, about 9 s of each; a ``python -m handpose.bench`` run shared the machine for most of it):
01 17.4 s, 02 10.0 s, 03 11.8 s, 04 55.1 s, 05 29.0 s; the whole file 124 s. Most of it is the tiny training runs
(01: stages I-III on 16 renders; 04: a Table 3 row at the smoke budget, since a data-size override would make the
run a variant that handpose.tables leaves out of the table, and two one-stage sweep jobs; 05: stage I and the ONNX
export).
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = REPO / "notebooks"
STRIP_HINT = "strip it with: python notebooks/strip_outputs.py (then git add the notebook again)"

#: The parameter cell of each notebook at the test's tiny budget (it replaces the cell tagged ``parameters``).
TINY: dict[str, str] = {
    "01_quickstart.ipynb": (
        'OVERRIDES = ["+experiment=smoke", "data.num_samples={train:16,val:8,test:8}"]\n'
        "EVAL_STAGE = None\n"
    ),
    "02_data.ipynb": (
        'DATA = "synthetic"\n'
        "DATA_OVERRIDES = []\n"
        'NUM_SAMPLES = {"train": 24, "val": 8, "test": 8}\n'
        "PER_SPLIT = 2\n"
    ),
    # both branches in one run: the embedded model and, as the official MANO (licensed, cannot ship), a random
    # MANO-layout pickle (the mano_file fixture; MANO_FILE below is replaced by its path)
    "03_hand_model.ipynb": (
        "MANO_PATH = MANO_FILE\n"
        "N_DIRECTIONS = 2\n"
        "RENDER_SIZE = 96\n"
    ),
    "04_results.ipynb": (
        "RUNS = None\n"
        'TABLE_RUNS = [["+experiment=[smoke,table3/fc]"]]\n'
        'SWEEP_BASE = ["+experiment=smoke", "stages=[prior]", "data.num_samples={train:16,val:8,test:8}"]\n'
        'SWEEP = {"loss.lambda_len": [0.0, 0.1]}\n'
    ),
    "05_your_images.ipynb": (
        "CKPT = None\n"
        "IMAGES = None\n"
        "BOXES = None\n"
        "N_IMAGES = 3\n"
        'TRAIN_OVERRIDES = ["+experiment=smoke", "stages=[prior]", "data.num_samples={train:16,val:8,test:8}"]\n'
    ),
}

#: The notebooks that train runs of their own at these budgets.
TRAINS = {"01_quickstart.ipynb", "04_results.ipynb", "05_your_images.ipynb"}


def _tracked_notebooks() -> list[str]:
    """``notebooks/*.ipynb`` as tracked by git; a placeholder entry (skipped) outside a checkout or before the first."""
    try:
        out = subprocess.run(["git", "ls-files", "--", "notebooks/*.ipynb"], cwd=REPO, capture_output=True, text=True,
                             check=True).stdout  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return ["(not a git checkout)"]
    return sorted(out.split()) or ["(no notebook tracked by git yet)"]


def _assigned(source: str) -> set[str]:
    """The names a cell assigns at top level."""
    import ast

    return {t.id for node in ast.parse(source).body if isinstance(node, ast.Assign) for t in node.targets
            if isinstance(t, ast.Name)}  # fmt: skip


def _parameter_cells(nb) -> list:
    return [c for c in nb.cells if c.cell_type == "code" and "parameters" in c.get("metadata", {}).get("tags", [])]


def test_every_notebook_has_a_tiny_budget():
    """A new notebook needs its tiny parameter cell here; each has exactly one cell tagged ``parameters``."""
    import nbformat

    found = sorted(p.name for p in NOTEBOOKS.glob("*.ipynb"))
    assert found == sorted(TINY), f"notebooks/ holds {found}; TINY in {__file__} lists {sorted(TINY)}"
    for name in found:
        nb = nbformat.read(NOTEBOOKS / name, as_version=4)
        cells = _parameter_cells(nb)
        assert len(cells) == 1, f"{name}: {len(cells)} cells tagged 'parameters'; expected exactly one"
        # the tiny cell sets the same names as the notebook's own (a renamed parameter would otherwise go unnoticed)
        names, tiny = _assigned(cells[0].source), _assigned(TINY[name])
        assert names == tiny, f"{name}: its parameter cell sets {sorted(names)}, TINY sets {sorted(tiny)}"


@pytest.mark.parametrize("path", _tracked_notebooks())
def test_committed_notebook_has_no_outputs(path):
    """The notebook as stored in git (the index: what is or will be committed) has no outputs or execution counts."""
    import nbformat

    if path.startswith("("):
        pytest.skip(f"{path}: nothing committed to check")
    text = subprocess.run(["git", "show", f":{path}"], cwd=REPO, capture_output=True, text=True, check=True).stdout
    nb = nbformat.reads(text, as_version=4)
    nbformat.validate(nb)
    dirty = [i for i, c in enumerate(nb.cells) if c.cell_type == "code" and (c.get("outputs") or c.get("execution_count") is not None)]
    assert not dirty, f"{path} is stored with outputs or execution counts in cells {dirty}; {STRIP_HINT}"
    timing = [i for i, c in enumerate(nb.cells) if "execution" in c.get("metadata", {})]
    assert not timing, f"{path} is stored with execution timestamps in cells {timing}; {STRIP_HINT}"


def test_strip_outputs_removes_what_a_run_adds(tmp_path):
    """The strip script turns an executed notebook back into its committed form, and --check tells them apart."""
    import importlib.util

    import nbformat
    from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook, new_output

    spec = importlib.util.spec_from_file_location("strip_outputs", NOTEBOOKS / "strip_outputs.py")
    strip_outputs = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(strip_outputs)
    clean = new_notebook(cells=[new_markdown_cell("# t"), new_code_cell("x = 1", metadata={"tags": ["parameters"]})],
                         metadata={"language_info": {"name": "python"}})
    run = nbformat.from_dict(json.loads(json.dumps(clean)))
    run.metadata["language_info"].update(version="3.11.7", pygments_lexer="ipython3")
    run.cells[1].outputs = [new_output("stream", name="stdout", text="1\n")]
    run.cells[1].execution_count = 3
    run.cells[1].metadata["execution"] = {"iopub.execute_input": "2026-01-01T00:00:00Z"}
    path = tmp_path / "a.ipynb"
    nbformat.write(run, path)
    assert strip_outputs.main(["--check", str(path)]) == 1
    assert nbformat.read(path, as_version=4) == run  # --check changes nothing
    assert strip_outputs.main([str(path)]) == 0
    assert nbformat.read(path, as_version=4) == clean
    assert strip_outputs.main(["--check", str(path)]) == 0


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(TINY))
def test_notebook_runs(name, tmp_path, cache_dir, monkeypatch, request):
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    (params,) = _parameter_cells(nb)
    params.source = TINY[name]
    if "MANO_FILE" in params.source:
        params.source = params.source.replace("MANO_FILE", repr(request.getfixturevalue("mano_file")))
    # The kernel inherits this environment: runs go below tmp_path, renders into the session's cache.
    monkeypatch.setenv("HANDPOSE_ROOT", str(tmp_path / "root"))
    monkeypatch.setenv("HANDPOSE_CACHE", cache_dir)
    monkeypatch.setenv("WANDB_MODE", "disabled")
    monkeypatch.setenv("TMPDIR", str(tmp_path))  # the notebooks' temporary folders (05's image folder)
    work = tmp_path / "cwd"
    work.mkdir()
    client = NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(work)}})
    client.execute()  # raises CellExecutionError (with the cell and its traceback) if a cell fails

    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert images, f"{name}: no figure was displayed"
    text = json.dumps(outputs)
    assert str(REPO / "outputs") not in text, f"{name} wrote into the checkout's outputs/ (HANDPOSE_ROOT ignored?)"
    if name in TRAINS:  # its runs are where HANDPOSE_ROOT put them, each with a completed summary.json
        summaries = [json.loads(p.read_text()) for p in (tmp_path / "root" / "outputs").rglob("summary.json")]
        assert summaries and all(s["status"] == "completed" for s in summaries), f"{name}: runs {summaries}"
