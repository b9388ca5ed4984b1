"""Reading the logs of ``dmdl run --log`` back: :func:`read_log` gives a :class:`LogData`.

Both formats of :mod:`dmdl.io.log` are read, told apart by their content (not their suffix):
a CSV log's first line is the header ``t,j,mode,atom,u,<states>`` (``u1,u2,...`` for several
inputs); a JSON-lines log's records are objects with a ``"type"``: ``"run"`` (the run record,
first), ``"sample"``, ``"transition"`` and ``"truncated"``.

A log is what a run left, so the reader is lenient where a run can end badly and strict
elsewhere:

* a last line cut short (the run was killed mid-write) is dropped and ``truncated`` is set;
  a JSON-lines log that reached its size limit (its ``"truncated"`` record) sets it too;
* anything else that does not parse (a short row in the middle, a word where a number
  belongs, a file that is not a dmdl log at all) raises :class:`LogFormatError` naming the
  file and the line.

A CSV log records no run (see :mod:`dmdl.io.log`): its ``meta`` is empty, and
:func:`infer_plant` finds its plant from the state names and the logged dynamics.
"""

from __future__ import annotations

__all__ = ["LogFormatError", "LogData", "read_log", "plant_candidates", "infer_plant"]

import csv
import io
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dmdl.errors import DmdlError
from dmdl.io.log import input_columns

_FIXED = ("t", "j", "mode", "atom")
_TYPES = ("run", "sample", "transition", "truncated")


class LogFormatError(DmdlError, ValueError):
    """Not a dmdl log, or unreadable: the message names the file and, where it applies, the line."""

    default_code = "bad-log"


@dataclass(frozen=True)
class LogData:
    """The samples of a run log, as arrays.

    Attributes
    ----------
    path : the file read.
    kind : ``"csv"`` or ``"jsonl"``.
    t : (n,) seconds.
    j : (n,) int, the automaton's transition count.
    mode, atom : (n,) the mode and the atom of each sample.
    u : (n, m) the input sent.
    x : (n, nx) the states, columns in ``state_names`` order.
    state_names, input_names : the columns (``("u",)`` or ``("u1", "u2", ...)``).
    transitions : a JSON-lines log's transition records; for a CSV log, derived from the
        changes of ``j``: ``{"t", "j", "from", "to", "derived": True}`` at the first sample of
        the new mode.
    meta : what the log records of its run (the run record without ``"type"``: plant, params,
        u_max, rate_hz, script...); empty for a CSV log and for a log older than the record.
    truncated : the log is known to be incomplete (a cut last line, or its size limit).
    """

    path: Path
    kind: str
    t: np.ndarray
    j: np.ndarray
    mode: tuple[str, ...]
    atom: tuple[str, ...]
    u: np.ndarray
    x: np.ndarray
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    transitions: tuple[dict, ...] = ()
    meta: dict = field(default_factory=dict)
    truncated: bool = False

    @property
    def n(self) -> int:
        """The number of samples."""
        return int(self.t.shape[0])

    def column(self, name: str) -> np.ndarray:
        """One state or input column by name."""
        if name in self.state_names:
            return self.x[:, self.state_names.index(name)]
        if name in self.input_names:
            return self.u[:, self.input_names.index(name)]
        raise LogFormatError(f"{self.path}: no column {name!r} (columns: "
                             f"{', '.join(self.input_names + self.state_names)})")


def _fail(path: Path, line: int | None, what: str) -> LogFormatError:
    where = f"{path}:{line}" if line is not None else str(path)
    return LogFormatError(f"{where}: {what}")


def _read_bytes(path: Path) -> bytes:
    try:
        with open(path, "rb") as fh:
            return fh.read()
    except IsADirectoryError:
        raise _fail(path, None, "is a directory, not a log") from None
    except OSError as exc:
        raise _fail(path, None, f"cannot read the log: {exc.strerror or exc}") from None


def _split_lines(data: bytes) -> tuple[list[bytes], bool]:
    """The complete lines of ``data``, and whether a last line without its newline (a write the
    run did not finish) was dropped."""
    lines = data.split(b"\n")
    tail = lines.pop()  # after the last newline: empty for a complete file
    return lines, bool(tail.strip())


def _floats(path: Path, line: int, names: list[str], values: list[Any]) -> list[float]:
    out = []
    for name, v in zip(names, values):
        if v is None:  # JSON-lines writes a non-finite number as null
            out.append(math.nan)
            continue
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise _fail(path, line, f"column {name}: expected a number, got {v!r}") from None
        out.append(f)
    return out


def _derived_transitions(t: np.ndarray, j: np.ndarray, mode: tuple[str, ...]) -> tuple[dict, ...]:
    out = []
    for k in np.flatnonzero(np.diff(j) != 0) + 1:
        out.append({"t": float(t[k]), "j": int(j[k]), "from": mode[k - 1], "to": mode[k], "derived": True})
    return tuple(out)


def _read_csv(path: Path, lines: list[bytes], cut: bool) -> LogData:
    try:
        text = [ln.decode("utf-8") for ln in lines]
    except UnicodeDecodeError as exc:
        raise _fail(path, None, f"not a dmdl log: not UTF-8 text ({exc.reason})") from None
    rows = csv.reader(io.StringIO("\n".join(text) + "\n"))
    header = next(rows)
    if len(header) < 5 or tuple(header[:4]) != _FIXED:
        raise _fail(path, 1, "not a dmdl log: expected the header t,j,mode,atom,u,<states>")
    rest = header[4:]
    if rest[0] == "u":
        inputs = ["u"]
    else:
        inputs = []
        while len(inputs) < len(rest) and rest[len(inputs)] == f"u{len(inputs) + 1}":
            inputs.append(rest[len(inputs)])
    if not inputs:
        raise _fail(path, 1, f"not a dmdl log: expected the input column u or u1 after atom, got {rest[0]!r}")
    states = rest[len(inputs):]
    if not states:
        raise _fail(path, 1, "not a dmdl log: the header names no state column")
    width = len(header)
    t: list[float] = []
    jj: list[int] = []
    modes: list[str] = []
    atoms: list[str] = []
    num: list[list[float]] = []
    for k, row in enumerate(rows, start=2):
        if not row:
            continue
        if len(row) != width:
            raise _fail(path, k, f"expected {width} fields ({','.join(header)}), got {len(row)}")
        vals = _floats(path, k, ["t", "j"] + header[4:], [row[0], row[1]] + row[4:])
        if not math.isfinite(vals[0]) or vals[1] != int(vals[1]):
            raise _fail(path, k, f"expected a finite time and a whole j, got t = {row[0]!r}, j = {row[1]!r}")
        t.append(vals[0])
        jj.append(int(vals[1]))
        modes.append(row[2])
        atoms.append(row[3])
        num.append(vals[2:])
    return _assemble(path, "csv", t, jj, modes, atoms, num, len(inputs), states, inputs, None, {}, cut)


def _read_jsonl(path: Path, lines: list[bytes], cut: bool) -> LogData:
    meta: dict[str, Any] = {}
    states: list[str] | None = None
    inputs: list[str] | None = None
    t: list[float] = []
    jj: list[int] = []
    modes: list[str] = []
    atoms: list[str] = []
    num: list[list[float]] = []
    transitions: list[dict] = []
    truncated = cut
    seen = False
    for k, raw in enumerate(lines, start=1):
        if not raw.strip():
            continue
        try:
            rec = json.loads(raw)
        except (ValueError, UnicodeDecodeError):
            if not seen:
                raise _fail(path, k, "not a dmdl log: expected a JSON record or the CSV header t,j,mode,atom,...") from None
            raise _fail(path, k, "not a JSON record") from None
        if not isinstance(rec, dict) or rec.get("type") not in _TYPES:
            if not seen:
                raise _fail(path, k, "not a dmdl log: expected records with a \"type\" of "
                                     + ", ".join(_TYPES))
            continue  # a record type of a later dmdl: not ours to read
        seen = True
        kind = rec["type"]
        if kind == "run":
            meta = {a: b for a, b in rec.items() if a != "type"}
            if isinstance(rec.get("states"), list) and isinstance(rec.get("inputs"), list):
                states, inputs = [str(s) for s in rec["states"]], [str(s) for s in rec["inputs"]]
        elif kind == "transition":
            transitions.append({a: b for a, b in rec.items() if a != "type"})
        elif kind == "truncated":
            truncated = True
        else:
            if states is None or inputs is None:
                # a log older than the run record: the columns in the first sample's order
                cols = [c for c in rec if c not in ("type", *_FIXED)]
                inputs = [c for c in cols if c == "u" or (c[:1] == "u" and c[1:].isdigit())]
                states = [c for c in cols if c not in inputs]
                if not inputs or not states:
                    raise _fail(path, k, "a sample without input or state columns")
            missing = [c for c in (*_FIXED, *inputs, *states) if c not in rec]
            if missing:
                raise _fail(path, k, f"sample without {', '.join(missing)}")
            vals = _floats(path, k, ["t", "j", *inputs, *states],
                           [rec["t"], rec["j"], *(rec[c] for c in inputs), *(rec[c] for c in states)])
            if not math.isfinite(vals[0]) or vals[1] != int(vals[1]):
                raise _fail(path, k, f"expected a finite time and a whole j, got t = {rec['t']!r}, j = {rec['j']!r}")
            t.append(vals[0])
            jj.append(int(vals[1]))
            modes.append(str(rec["mode"]))
            atoms.append(str(rec["atom"]))
            num.append(vals[2:])
    if not seen:
        raise _fail(path, None, "not a dmdl log: no record in it")
    if states is None or inputs is None:
        raise _fail(path, None, "no sample and no run record: nothing says which columns the log has")
    return _assemble(path, "jsonl", t, jj, modes, atoms, num, len(inputs), states, inputs,
                     tuple(transitions), meta, truncated)


def _assemble(path: Path, kind: str, t: list[float], jj: list[int], modes: list[str], atoms: list[str],
              num: list[list[float]], m: int, states: list[str], inputs: list[str],
              transitions: tuple[dict, ...] | None, meta: dict, truncated: bool) -> LogData:
    nx = len(states)
    arr = np.asarray(num, dtype=float).reshape(len(num), m + nx)
    ta = np.asarray(t, dtype=float)
    ja = np.asarray(jj, dtype=np.int64)
    mode = tuple(modes)
    if ta.size > 1 and np.any(np.diff(ta) < 0):
        k = int(np.flatnonzero(np.diff(ta) < 0)[0]) + 1
        raise _fail(path, None, f"time runs backwards at sample {k + 1} (t = {ta[k]:g} after {ta[k - 1]:g}): "
                                "two runs in one file?")
    if transitions is None:
        transitions = _derived_transitions(ta, ja, mode)
    return LogData(path=path, kind=kind, t=ta, j=ja, mode=mode, atom=tuple(atoms), u=arr[:, :m].copy(),
                   x=arr[:, m:].copy(), state_names=tuple(states), input_names=tuple(inputs),
                   transitions=transitions, meta=meta, truncated=truncated)


def read_log(path: str | os.PathLike) -> LogData:
    """Read a log of ``dmdl run --log`` (CSV or JSON lines, told apart by content).

    Raises :class:`LogFormatError` for a file that cannot be read or is not a dmdl log, or a
    line that does not parse other than a cut last line (then ``truncated`` is set).
    """
    p = Path(path)
    data = _read_bytes(p)
    if not data.strip():
        raise _fail(p, None, "not a dmdl log: the file is empty")
    lines, cut = _split_lines(data)
    if not lines:
        raise _fail(p, None, "not a dmdl log: no complete line in it (a run killed before its first line?)")
    first = lines[0].lstrip(b"\xef\xbb\xbf").strip()
    lines[0] = lines[0].lstrip(b"\xef\xbb\xbf")
    if first.startswith(b"{"):
        return _read_jsonl(p, lines, cut)
    if first.startswith(b"t,j,mode,atom,"):
        return _read_csv(p, [ln.rstrip(b"\r") for ln in lines], cut)
    shown = first[:40].decode("utf-8", "replace")
    raise _fail(p, 1, f"not a dmdl log: expected the CSV header t,j,mode,atom,... or JSON-lines records, "
                      f"got {shown!r}")


# -- which plant made a log ----------------------------------------------------------------------


def plant_candidates(state_names: tuple[str, ...] | list[str], input_names: tuple[str, ...] | list[str] | None = None
                     ) -> list[str]:
    """The plants (the catalogue and the installed ones) whose state (and input) names are
    these, in catalogue order."""
    from dmdl import plants

    out = []
    for name in plants.names():
        try:
            cls = plants.model_class(name)
        except DmdlError:
            continue
        if tuple(cls.state_names) == tuple(state_names):
            if input_names is None or tuple(input_columns(len(cls.input_names))) == tuple(input_names):
                out.append(name)
    return out


def _misfit(plant: Any, log: LogData) -> float:
    """How badly the logged samples follow ``plant``'s vector field: the median, over steps
    within one mode, of the error of a trapezoidal step from each sample to the next, relative
    to the step itself.  Small (well under 1) for the plant that made the log."""
    t, x, u = log.t, log.x, log.u
    ok = np.flatnonzero((np.diff(t) > 0) & (np.diff(log.j) == 0))
    if ok.size > 2000:  # enough steps to decide; evenly spread over the run
        ok = ok[np.linspace(0, ok.size - 1, 2000).astype(int)]
    if ok.size < 3:
        return math.inf
    x0, x1, u0 = x[ok], x[ok + 1], u[ok]
    dt = (t[ok + 1] - t[ok])[:, None]
    finite = np.all(np.isfinite(x0) & np.isfinite(x1), axis=1) & np.all(np.isfinite(u0), axis=1)
    if finite.sum() < 3:
        return math.inf
    x0, x1, u0, dt = x0[finite], x1[finite], u0[finite], dt[finite]
    with np.errstate(all="ignore"):
        pred = x0 + 0.5 * dt * (plant.f(x0, u0) + plant.f(x1, u0))
        err = np.linalg.norm(pred - x1, axis=1)
        step = np.linalg.norm(x1 - x0, axis=1) + 1e-9
        return float(np.nanmedian(err / step))


def infer_plant(log: LogData) -> tuple[str | None, list[str]]:
    """The plant that made ``log``: ``(name, candidates)``.

    The run record's plant when the log has one; otherwise the plants whose state and input
    names are the log's, and of several, the one whose model (at its default parameters) the
    logged samples follow (:func:`_misfit`); ``name`` is None when no plant has these columns.
    """
    from dmdl import plants

    recorded = log.meta.get("plant")
    if isinstance(recorded, str) and recorded:
        return recorded, [recorded]
    cands = plant_candidates(log.state_names, log.input_names)
    if len(cands) <= 1:
        return (cands[0] if cands else None), cands
    scores = {}
    for name in cands:
        try:
            scores[name] = _misfit(plants.load(name), log)
        except Exception:  # noqa: BLE001 - a model that cannot evaluate these samples does not fit them
            scores[name] = math.inf
    best = min(cands, key=lambda c: scores[c])
    return (best if math.isfinite(scores[best]) else cands[0]), cands
