"""Strip outputs, execution counts and what a run writes into the metadata from notebooks, in place.

    python notebooks/strip_outputs.py                  # every notebooks/*.ipynb
    python notebooks/strip_outputs.py A.ipynb B.ipynb  # these
    python notebooks/strip_outputs.py --check          # change nothing; exit status 1 if a notebook has outputs

Notebooks are committed without outputs (``tests/test_notebooks.py`` checks the versions stored in git), so diffs
show code changes only and no picture or number of one machine's run ends up in the repository.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import nbformat

HERE = Path(__file__).resolve().parent
#: Cell metadata written by running a notebook (nbclient/JupyterLab timings, collapsed/scrolled output state).
RUN_METADATA = ("execution", "collapsed", "scrolled", "ExecuteTime")


def strip(nb: nbformat.NotebookNode) -> bool:
    """Remove outputs, execution counts and run metadata from ``nb`` in place; returns whether anything changed.

    Run metadata: the cells' timings and output states, widget state, and the kernel's ``language_info`` details
    (its Python version), so that a notebook executed and stripped again equals the committed one.
    """
    changed = False
    for cell in nb.cells:
        for key in RUN_METADATA:
            if key in cell.get("metadata", {}):
                del cell.metadata[key]
                changed = True
        if cell.cell_type != "code":
            continue
        if cell.get("outputs"):
            cell.outputs = []
            changed = True
        if cell.get("execution_count") is not None:
            cell.execution_count = None
            changed = True
    if "widgets" in nb.metadata:
        del nb.metadata["widgets"]
        changed = True
    # a kernel fills in its own Python version and lexer names: keep only the language
    info = nb.metadata.get("language_info")
    if info is not None and set(info) - {"name"}:
        nb.metadata["language_info"] = {"name": info.get("name", "python")}
        changed = True
    return changed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("notebooks", nargs="*", type=Path, help="notebooks to strip (default: notebooks/*.ipynb)")
    parser.add_argument("--check", action="store_true", help="report notebooks with outputs; change nothing")
    args = parser.parse_args(argv)
    paths = args.notebooks or sorted(HERE.glob("*.ipynb"))
    dirty = []
    for path in paths:
        nb = nbformat.read(path, as_version=4)
        if strip(nb):
            dirty.append(path)
            if not args.check:
                nbformat.write(nb, path)
    verb = "has outputs" if args.check else "stripped"
    for path in dirty:
        print(f"{path}: {verb}")
    return 1 if args.check and dirty else 0


if __name__ == "__main__":
    sys.exit(main())
