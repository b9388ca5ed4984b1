"""Run logs: CSV (one row per control sample) and JSON lines (rows and transitions).

Every row is flushed as it is written, so a run killed at any point (even by SIGKILL) leaves
a log that parses, with every sample before the kill (a kill mid-write can leave the last line
cut short; :func:`dmdl.io.logread.read_log` drops it and says so).

**The run record.**  A JSON-lines log begins with one record that says which run made it::

    {"type": "run", "dmdl": "0.1.0", "format": 1, "plant": "rotary_pendulum",
     "params": {"g": 9.81, ...}, "u_max": [20.0], "rate_hz": 60.0,
     "script": "/abs/path/swingup.chor", "script_sha256": "...", "backend": "simulated",
     "states": ["theta1", ...], "inputs": ["u"], "started": "2026-12-19T20:55:59Z"}

written before the first sample, so a killed run keeps it too.  A CSV log stays plain CSV: its
first line is the header ``t,j,mode,atom,u,<states>`` and every other line is a sample, so
``csv.DictReader``, pandas and spreadsheets read it unchanged (a comment line or a trailer would
be a bogus row to all of them).  It does not record its run: the reader infers the plant from
the state names, and where two plants share them (the rotary and the cart pendulum) from which
model's dynamics the logged samples follow (:func:`dmdl.io.logread.infer_plant`); give the
script (``--script``) or log to ``.jsonl`` when the run's bound, parameters and regions matter.
Logs written before the run record existed read the same way.

A log has a size limit (:data:`DEFAULT_MAX_BYTES`, 1 GiB: about 40 hours of a 60 Hz run in
CSV); when the next record would pass it, logging stops there, the run goes on, and
:attr:`RunLog.truncated_at` says at which time (a JSON-lines log ends with a ``"truncated"``
record saying so).  A write that fails (a full disk) raises :class:`LogError`: the run then
faults and stops the plant safely, and the log keeps every row written before.
"""

from __future__ import annotations

__all__ = ["RunLog", "open_log", "run_record", "input_columns", "LogError", "DEFAULT_MAX_BYTES", "LOG_FORMAT"]

import csv
import json
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

from dmdl.errors import DmdlError
from dmdl.io.outputs import open_output


class LogError(DmdlError, OSError):
    """The log file cannot be written."""


DEFAULT_MAX_BYTES = 1 << 30
"""The default size limit of a log (1 GiB)."""

LOG_FORMAT = 1
"""The version of the JSON-lines run record (its ``"format"`` field)."""


def input_columns(n_inputs: int) -> list[str]:
    """The log's input columns: ``u`` for one input, ``u1, u2, ...`` for several."""
    return ["u"] if n_inputs == 1 else [f"u{i + 1}" for i in range(n_inputs)]


def run_record(plan: Any, *, script: str | os.PathLike | None = None, backend: str = "simulated") -> dict[str, Any]:
    """The run record of a log (see the module doc) for a checked plan.

    ``script`` is the script's path (recorded absolute, with the SHA-256 of its text so that a
    reader can tell when it changed since); ``backend`` is "simulated" or "rig".
    """
    import datetime
    import hashlib

    from dmdl import __version__

    plant = plan.plant
    rec: dict[str, Any] = {
        "type": "run", "dmdl": __version__, "format": LOG_FORMAT, "plant": plant.name,
        "params": {k: float(v) for k, v in plant.params.items()},
        "u_max": [float(v) for v in plan.u_max], "rate_hz": float(plan.rate_hz),
    }
    if script is not None:
        path = Path(script)
        rec["script"] = str(path.resolve())
        try:
            rec["script_sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
        except OSError:
            pass
    rec["backend"] = backend
    rec["started"] = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    return rec


class _Counting:
    """A text stream that counts the characters written (the csv module writes through it)."""

    def __init__(self, fh: IO[str]) -> None:
        self.fh, self.count = fh, 0

    def write(self, text: str) -> int:
        self.count += len(text)
        return self.fh.write(text)


def _num(v: float) -> float | None:
    return v if math.isfinite(v) else None


class RunLog:
    """Writes ``t,j,mode,atom,u,<states>`` rows (``u1,u2,...`` for several inputs).

    ``max_bytes`` is the size limit (characters, which are bytes: the log is ASCII but for
    mode names); ``truncated_at`` is the run time at which it was reached, or None.  ``run``
    is the run record (:func:`run_record`) a JSON-lines log begins with, or a function that
    makes it (called only for a JSON-lines log: the record hashes the script); without it the
    record says only the dmdl version and the columns.  A CSV log carries no record (module doc).
    """

    def __init__(self, path: str | os.PathLike, state_names: list[str], input_names: list[str],
                 *, max_bytes: int = DEFAULT_MAX_BYTES, force: bool = False,
                 run: dict[str, Any] | Callable[[], dict[str, Any]] | None = None):
        self.path = Path(path)
        if not max_bytes > 0:
            raise LogError(f"log {self.path}: the size limit must be positive, got {max_bytes!r}")
        self.max_bytes = int(max_bytes)
        self.truncated_at: float | None = None
        suffix = self.path.suffix.lower()
        if suffix not in (".csv", ".jsonl"):
            raise LogError(f"log {self.path}: expected a .csv or .jsonl file name, got {suffix or 'no suffix'!r}")
        self.kind = suffix[1:]
        self.u_cols = input_columns(len(input_names))
        self.state_names = list(state_names)
        # no overwriting a file that is not a dmdl log, no writing through a symlink (outputs.py)
        self._fh: IO[str] = open_output(self.path, "log", force=force)
        self._out = _Counting(self._fh)
        self.rows = 0
        self._t_last = 0.0
        if self.kind == "csv":
            self._csv = csv.writer(self._out)  # type: ignore[arg-type]  # any object with write()
            self._write(lambda: self._csv.writerow(["t", "j", "mode", "atom", *self.u_cols, *self.state_names]))
        else:
            from dmdl import __version__

            rec: dict[str, Any] = {"type": "run", "dmdl": __version__, "format": LOG_FORMAT}
            made = run() if callable(run) else run
            rec.update({k: v for k, v in (made or {}).items() if k not in ("type", "states", "inputs")})
            rec["states"], rec["inputs"] = self.state_names, self.u_cols
            line = json.dumps(rec, allow_nan=False) + "\n"
            self._write(lambda: self._out.write(line))

    @property
    def bytes_written(self) -> int:
        return self._out.count

    def _write(self, emit: Any) -> None:
        try:
            emit()
            self._fh.flush()
        except OSError as exc:
            raise LogError(
                f"cannot write log {self.path} after {self.rows} rows ({exc.strerror or exc}); "
                "the rows before are kept"
            ) from None

    def _room(self, t: float, size: int) -> bool:
        """True if a record of ``size`` characters fits; at the limit, stop logging (once)."""
        if self.truncated_at is not None:
            return False
        if self._out.count + size <= self.max_bytes:
            return True
        self.truncated_at = t
        if self.kind == "jsonl":
            note = {"type": "truncated", "t": round(t, 9), "max_bytes": self.max_bytes, "rows": self.rows}
            self._write(lambda: self._out.write(json.dumps(note) + "\n"))
        return False

    def row(self, t: float, j: int, mode: str, atom: str, u: Any, x: Any) -> None:
        self._t_last = t
        if self.truncated_at is not None:
            return
        if self.kind == "csv":
            fields = [f"{t:.6f}", j, mode, atom, *(f"{float(v):.9g}" for v in u), *(f"{float(v):.12g}" for v in x)]
            size = sum(len(str(f)) + 1 for f in fields) + 1  # commas and CRLF; quoting is rare
            if not self._room(t, size):
                return
            self._write(lambda: self._csv.writerow(fields))
        else:
            rec = {"type": "sample", "t": round(t, 9), "j": j, "mode": mode, "atom": atom}
            rec.update({c: _num(float(v)) for c, v in zip(self.u_cols, u)})
            rec.update({n: _num(float(v)) for n, v in zip(self.state_names, x)})
            line = json.dumps(rec) + "\n"
            if not self._room(t, len(line) + 200):  # leave room for the "truncated" record
                return
            self._write(lambda: self._out.write(line))
        self.rows += 1

    def transition(self, record: dict[str, Any]) -> None:
        if self.kind == "jsonl" and self.truncated_at is None:
            line = json.dumps({"type": "transition", **record}) + "\n"
            if self._room(float(record.get("t", self._t_last)), len(line) + 200):
                self._write(lambda: self._out.write(line))

    def close(self) -> None:
        """Flush and close; never raises (it runs while a fault unwinds: a full disk must not
        turn a clean fault into a crash)."""
        if not self._fh.closed:
            try:
                self._fh.flush()
            except OSError:
                pass
            try:
                self._fh.close()
            except OSError:
                pass


def open_log(path: str | os.PathLike | None, state_names: list[str], input_names: list[str],
             *, max_bytes: int = DEFAULT_MAX_BYTES, force: bool = False,
             run: dict[str, Any] | Callable[[], dict[str, Any]] | None = None) -> RunLog | None:
    """A :class:`RunLog` at ``path``, or None when ``path`` is None."""
    return None if path is None else RunLog(path, state_names, input_names, max_bytes=max_bytes, force=force,
                                            run=run)
