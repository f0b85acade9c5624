"""Reading and writing a run folder's JSON files, so that a killed run leaves them readable.

``metrics.jsonl`` is appended one flushed line per row; a row that a kill cut short is dropped when
the log is opened again, and a resumed phase first removes the rows it is about to write again.
``metrics.csv`` and the TensorBoard event files (:mod:`training.metric_views`) follow every row and
are rebuilt from ``metrics.jsonl`` when it is reopened or rewritten.
(JSON files are written atomically with ``cerl_deploy.cli.write_json``.) A file that does not
parse is reported in one line that names it, and the line for the metrics.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

from cerl_deploy import safe_json
from cerl_deploy.cli import new_file_mode
from cerl_deploy.errors import CerlError


def read_json(path: str | Path) -> Any:
    """A run folder's JSON file (config, report, expert usage)."""
    path = Path(path)
    try:
        return safe_json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise CerlError(f"{path}: not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise CerlError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None


def read_metrics(path: str | Path) -> list[dict]:
    """The rows of a ``metrics.jsonl``."""
    path = Path(path)
    return [row for _, row in safe_json.jsonl_rows(path.read_text(encoding="utf-8"), path)]


class MetricsLog:
    """Appends one JSON object per line and flushes it (a killed run keeps its metrics); mirrors
    every row into ``metrics.csv`` and, with ``tensorboard``, TensorBoard event files."""

    def __init__(self, path: Path, start: float, tensorboard: bool = False):
        from training.metric_views import CSV_NAME, TENSORBOARD_DIR, CsvView, TensorBoardView

        self.path, self.start = path, start
        _drop_partial_last_line(path)
        self.rows = read_metrics(path) if path.exists() else []
        self.csv = CsvView(path.with_name(CSV_NAME))
        self.tensorboard = TensorBoardView(path.with_name(TENSORBOARD_DIR), start) if tensorboard else None
        self._rebuild_views()
        self._fh = path.open("a", encoding="utf-8")

    def write(self, **row) -> None:
        row = {"wall_time_s": round(time.time() - self.start, 3), **row}
        self._fh.write(json.dumps(row) + "\n")
        self._fh.flush()
        self.rows.append(json.loads(json.dumps(row)))  # as read back: tuples become lists
        self.csv.append(self.rows[-1], self.rows)
        if self.tensorboard is not None:
            self.tensorboard.add(self.rows[-1])

    def _rebuild_views(self) -> None:
        self.csv.rebuild(self.rows)
        if self.tensorboard is not None:
            self.tensorboard.rebuild(self.rows)

    def drop(self, repeated: Callable[[dict], bool]) -> None:
        """Remove the rows a resumed phase is about to write again (rewritten atomically)."""
        self._fh.close()
        rows = read_metrics(self.path)
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.writelines(json.dumps(row) + "\n" for row in rows if not repeated(row))
        os.chmod(tmp, new_file_mode())  # mkstemp made it 0600
        os.replace(tmp, self.path)
        self.rows = [row for row in rows if not repeated(row)]
        self._rebuild_views()
        self._fh = self.path.open("a", encoding="utf-8")

    def close(self) -> None:
        self._fh.close()
        if self.tensorboard is not None:
            self.tensorboard.close()


def _drop_partial_last_line(path: Path) -> None:
    if not path.exists():
        return
    with path.open("rb+") as fh:
        data = fh.read()
        if data and not data.endswith(b"\n"):
            fh.truncate(data.rfind(b"\n") + 1)
