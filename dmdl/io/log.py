"""Run logs: CSV (one row per control sample) and JSON lines (rows and transitions).

Every row is flushed as it is written, so a run killed at any point (even by SIGKILL) leaves
a log that parses, with every sample before the kill.
"""

from __future__ import annotations

__all__ = ["RunLog", "open_log"]

import csv
import json
import math
import os
from pathlib import Path
from typing import IO, Any

from dmdl.errors import DmdlError


class LogError(DmdlError, OSError):
    """The log file cannot be written."""


def _num(v: float) -> float | None:
    return v if math.isfinite(v) else None


class RunLog:
    """Writes ``t,j,mode,atom,u,<states>`` rows (``u1,u2,...`` for several inputs)."""

    def __init__(self, path: str | os.PathLike, state_names: list[str], input_names: list[str]):
        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if suffix not in (".csv", ".jsonl"):
            raise LogError(f"log {self.path}: expected a .csv or .jsonl file name, got {suffix or 'no suffix'!r}")
        self.kind = suffix[1:]
        self.u_cols = ["u"] if len(input_names) == 1 else [f"u{i + 1}" for i in range(len(input_names))]
        self.state_names = list(state_names)
        try:
            self._fh: IO[str] = open(self.path, "w", newline="", encoding="utf-8", buffering=1)
        except OSError as exc:
            raise LogError(f"cannot write log {self.path}: {exc.strerror}") from None
        self.rows = 0
        if self.kind == "csv":
            self._csv = csv.writer(self._fh)
            self._csv.writerow(["t", "j", "mode", "atom", *self.u_cols, *self.state_names])
            self._fh.flush()

    def row(self, t: float, j: int, mode: str, atom: str, u: Any, x: Any) -> None:
        if self.kind == "csv":
            self._csv.writerow(
                [f"{t:.6f}", j, mode, atom, *(f"{float(v):.9g}" for v in u), *(f"{float(v):.12g}" for v in x)]
            )
        else:
            rec = {"type": "sample", "t": round(t, 9), "j": j, "mode": mode, "atom": atom}
            rec.update({c: _num(float(v)) for c, v in zip(self.u_cols, u)})
            rec.update({n: _num(float(v)) for n, v in zip(self.state_names, x)})
            self._fh.write(json.dumps(rec) + "\n")
        self._fh.flush()
        self.rows += 1

    def transition(self, record: dict[str, Any]) -> None:
        if self.kind == "jsonl":
            self._fh.write(json.dumps({"type": "transition", **record}) + "\n")
            self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.flush()
            self._fh.close()


def open_log(path: str | os.PathLike | None, state_names: list[str], input_names: list[str]) -> RunLog | None:
    return None if path is None else RunLog(path, state_names, input_names)
