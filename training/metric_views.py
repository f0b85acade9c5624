"""Views of ``metrics.jsonl`` that other tools open: ``metrics.csv`` and TensorBoard event files.

``metrics.jsonl`` stays the record; these are rebuilt from it whenever it is rewritten (a resumed
phase drops the rows it writes again, see :mod:`training.run_files`) or reopened, so they never
hold a row the record lost, nor miss one a kill left unflushed.

- ``metrics.csv``: the same rows, one column per metric name (the header lists every name seen,
  in order of first appearance; a row lacking one leaves it empty; lists are JSON text, booleans
  0 or 1). When a row brings a new name, the file is rewritten with the wider header.
- ``tensorboard/<phase>/``: one TensorBoard run per phase (``bc``, ``dagger``, ``rl``, ``final``,
  ``expert_failure``), each numeric metric a scalar under its ``metrics.jsonl`` name, at the event
  time ``start + wall_time_s``. ``global_step``: env steps for ``rl`` (and ``final``: the run's
  PPO env steps, 0 without RL); the epoch for ``bc`` (0 for the collection row, the last epoch for
  the fit's row); the iteration for ``dagger``; labels spent for ``expert_failure``. Written with
  ``torch.utils.tensorboard`` when the ``tensorboard`` package is installed
  (``pip install 'cerl-deploy[tensorboard]'``); ``tensorboard --logdir RUN`` opens it.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import shutil
import tempfile
from pathlib import Path

CSV_NAME = "metrics.csv"
TENSORBOARD_DIR = "tensorboard"

_NOT_SCALARS = ("phase", "wall_time_s")
_STEP_KEY = {"rl": "env_steps", "bc": "epoch", "dagger": "iteration", "expert_failure": "labels_spent"}


def tensorboard_available() -> bool:
    """Whether event files can be written (``torch.utils.tensorboard`` needs the tensorboard package)."""
    return importlib.util.find_spec("tensorboard") is not None


class CsvView:
    """``metrics.csv`` next to ``metrics.jsonl``: the same rows, a header of every metric name."""

    def __init__(self, path: Path):
        self.path = path
        self.columns: list[str] = []

    def rebuild(self, rows: list[dict]) -> None:
        """Rewrite the whole file (atomically) from ``rows``."""
        if not rows:
            self.path.unlink(missing_ok=True)
            return
        self.columns = []
        for row in rows:
            self.columns += [k for k in row if k not in self.columns]
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            writer = csv.writer(fh, lineterminator="\n")
            writer.writerow(self.columns)
            writer.writerows(self._cells(row) for row in rows)
        os.replace(tmp, self.path)

    def append(self, row: dict, rows: list[dict]) -> None:
        """Add ``row`` (the last of ``rows``); a row with a new metric name rewrites the file."""
        if any(k not in self.columns for k in row) or not self.path.exists():
            self.rebuild(rows)
            return
        with self.path.open("a", encoding="utf-8", newline="") as fh:
            csv.writer(fh, lineterminator="\n").writerow(self._cells(row))

    def _cells(self, row: dict) -> list:
        return [_cell(row[c]) if c in row else "" for c in self.columns]


def _cell(value):
    if isinstance(value, (list, dict)):
        return json.dumps(value)
    if isinstance(value, bool):
        return int(value)
    return value


class TensorBoardView:
    """``tensorboard/<phase>/`` event files of the rows (see the module docstring for the steps)."""

    def __init__(self, folder: Path, start: float):
        self.folder, self.start = folder, start
        self._writers: dict = {}
        self._env_steps = 0  # PPO env steps so far: the step of the final row

    def rebuild(self, rows: list[dict]) -> None:
        """Remove the event files and write every row again."""
        self.close()
        shutil.rmtree(self.folder, ignore_errors=True)
        self._env_steps = 0
        for row in rows:
            self.add(row, flush=False)
        for writer in self._writers.values():
            writer.flush()

    def add(self, row: dict, flush: bool = True) -> None:
        phase = str(row.get("phase", "unknown"))
        step = self._step(phase, row)
        writer = self._writer(phase)
        walltime = self.start + float(row.get("wall_time_s", 0.0))
        for name, value in row.items():
            if name not in _NOT_SCALARS and isinstance(value, (int, float)):
                writer.add_scalar(name, float(value), global_step=step, walltime=walltime)
        if flush:
            writer.flush()  # TensorBoard shows a running job's rows as they come

    def _step(self, phase: str, row: dict) -> int:
        if phase == "rl":
            self._env_steps = int(row.get("env_steps", self._env_steps))
        if phase == "final":
            return self._env_steps
        if phase == "bc" and "epoch" not in row:
            return int(row.get("bc_epochs_run", 0))  # the fit's row at its last epoch; the collection row at 0
        return int(row.get(_STEP_KEY.get(phase, ""), 0))

    def _writer(self, phase: str):
        if phase not in self._writers:
            from torch.utils.tensorboard import SummaryWriter

            self._writers[phase] = SummaryWriter(log_dir=str(self.folder / phase))
        return self._writers[phase]

    def close(self) -> None:
        for writer in self._writers.values():
            writer.close()
        self._writers = {}
