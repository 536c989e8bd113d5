"""Run records: what ``python -m handpose.train`` writes about a run and how runs are found again.

- :func:`write_summary` — ``summary.json`` (status, overrides, per-stage results), written atomically so a job killed
  mid-write never leaves half a file;
- :func:`command_line_overrides` — the overrides the launching Hydra job was given (a sweep's job records its own);
- :func:`stage_key` and :class:`StageStore` — the settings that determine a stage's result, hashed, and an index from
  that key to the run that trained it (``reuse_stages``);
- :func:`find_runs` — run folders below the given paths (a multirun folder expands to its jobs).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import subprocess
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from handpose.utils.io import atomic_write_json

log = logging.getLogger(__name__)

#: ``summary.json`` ``status`` values.
STATUSES = ("running", "completed", "failed")


def is_rank_zero() -> bool:
    """Whether this process is the first of its job (DDP ranks and SLURM tasks read the launcher's environment)."""
    from lightning.pytorch.utilities import rank_zero_only

    return getattr(rank_zero_only, "rank", 0) == 0


def write_summary(out_dir: str | Path, summary: dict[str, Any]) -> Path:
    """Write ``summary.json`` in ``out_dir`` atomically (temporary file + rename); other DDP ranks write nothing."""
    path = Path(out_dir) / "summary.json"
    if not is_rank_zero():
        return path
    return atomic_write_json(path, summary)


def read_summary(run_dir: str | Path) -> dict[str, Any]:
    """A run's ``summary.json``; raises ``FileNotFoundError`` naming the folder when there is none."""
    path = Path(run_dir) / "summary.json"
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir}: no summary.json (not a run folder of python -m handpose.train?)")
    return json.loads(path.read_text())


def command_line_overrides() -> list[str]:
    """The launching job's overrides (``hydra.overrides.task``), ``[]`` outside a Hydra launch."""
    try:
        from hydra.core.hydra_config import HydraConfig

        return [str(o) for o in HydraConfig.get().overrides.task]
    except Exception:  # composed without Hydra's run config (plain compose API)
        return []


def find_runs(paths: list[str | Path]) -> list[Path]:
    """Every run folder (one holding ``summary.json``) at or below ``paths``, sorted; a multirun expands to its jobs."""
    runs: set[Path] = set()
    for p in map(Path, paths):
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such run or sweep folder")
        if (p / "summary.json").is_file():
            runs.add(p.resolve())
        runs.update(f.parent.resolve() for f in p.rglob("summary.json"))
    return sorted(runs, key=lambda r: (str(r.parent), _job_order(r.name)))


def _job_order(name: str) -> tuple[int, str]:
    return (int(name), "") if name.isdigit() else (1 << 30, name)


# -- stage reuse ---------------------------------------------------------------------------------------------------
_CODE_VERSION: str | None = None


def code_version() -> str:
    """The package's git commit plus a hash of uncommitted changes (``"<commit>[+<diff hash>]"``).

    Outside a git checkout: the installed package version. Part of every stage key, so a stage trained by other code
    is never reused.
    """
    global _CODE_VERSION
    if _CODE_VERSION is None:
        from handpose import __version__
        from handpose.utils.config import PROJECT_ROOT

        def git(*args: str) -> str:
            return subprocess.run(["git", "-C", str(PROJECT_ROOT), *args], capture_output=True, text=True, timeout=30,
                                  check=True).stdout  # fmt: skip

        try:
            commit = git("rev-parse", "HEAD").strip()
            changes = git("diff", "HEAD", "--", "src", "conf") + git("ls-files", "--others", "--exclude-standard", "src", "conf")
            _CODE_VERSION = commit + (f"+{hashlib.sha256(changes.encode()).hexdigest()[:12]}" if changes else "")
        except (OSError, subprocess.SubprocessError):
            _CODE_VERSION = f"handpose-{__version__}"
    return _CODE_VERSION


def stage_key(cfg: DictConfig, name: str, parent_key: str | None, init_from: str | None) -> str:
    """Hash of everything that determines stage ``name``'s result in this run.

    The stage's resolved config (module, trainer overrides, budget, checkpoint rule), the trainer, the data, the seed,
    the code version and what the stage starts from: the key of the stage before it in this run, or the
    ``init_from`` file for the first stage. Logging, callbacks other than checkpointing and output paths do not enter.
    """
    stage = OmegaConf.to_container(cfg.stage[name], resolve=True)
    payload = {
        "stage": name,
        "config": stage,
        "trainer": OmegaConf.to_container(cfg.trainer, resolve=True),
        "data": OmegaConf.to_container(cfg.data, resolve=True),
        "seed": int(cfg.seed),
        "code": code_version(),
        "parent": parent_key,
        "init_from": None if parent_key else (str(Path(init_from).resolve()) if init_from else None),
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:20]


class StageStore:
    """Index of finished stages by :func:`stage_key`: ``<root>/<key>.json`` → the run folder and row that made it."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def find(self, key: str | None) -> dict[str, Any] | None:
        """The indexed stage for ``key`` if its checkpoint still exists (a deleted run is not reused)."""
        if key is None:
            return None
        path = self.root / f"{key}.json"
        if not path.is_file():
            return None
        try:
            entry = json.loads(path.read_text())
        except json.JSONDecodeError:
            log.warning("stage index entry %s is unreadable; the stage is trained again", path)
            return None
        if not Path(entry["row"].get("checkpoint") or "").is_file():
            return None
        return entry

    def add(self, key: str | None, row: dict[str, Any], stage_dir: str | Path) -> None:
        if key is None or not row.get("checkpoint") or not is_rank_zero():
            return
        self.root.mkdir(parents=True, exist_ok=True)
        entry = {"row": {k: v for k, v in row.items() if k != "minutes"}, "stage_dir": str(Path(stage_dir).resolve())}
        atomic_write_json(self.root / f"{key}.json", entry)
