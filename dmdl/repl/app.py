"""The REPL's front ends: the terminal (prompt_toolkit) and the scripted one (a file or a pipe).

At a terminal: line editing, a persistent history (``$XDG_DATA_HOME/dmdl/repl_history``,
default ``~/.local/share/dmdl/repl_history``), completion of commands, point names and the atom
names that can start where the plant is (or where the sequence typed so far ends), and
``patch_stdout`` so that what the plant does is printed above the prompt without breaking it.

Without a terminal the lines are read one at a time; each fragment is run to its end (until
only an idle hold or the safe behaviour remains) before the next line is read; the input's end
quits with a safe stop.  With ``--json`` exactly one JSON object is printed per input line.
"""

from __future__ import annotations

__all__ = ["freeze_heap", "history_path", "ReplCompleter", "run_terminal", "run_script", "sequence_point"]

import gc
import json
import os
import re
import sys
import threading
from collections.abc import Iterable
from pathlib import Path
from typing import IO, Any

from dmdl.checker.check import DECLARATION_KEYWORDS
from dmdl.repl.session import LiveSession, SessionEvent
from dmdl.repl.shell import COMMANDS, Reply, Shell

PROMPT = "dmdl> "
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def history_path() -> Path:
    """``$XDG_DATA_HOME/dmdl/repl_history`` (an absolute XDG_DATA_HOME), else ``~/.local/share/...``."""
    base = os.environ.get("XDG_DATA_HOME", "")
    root = Path(base) if base and os.path.isabs(base) else Path.home() / ".local" / "share"
    return root / "dmdl" / "repl_history"


HISTORY_KEEP = 1000
"""Entries of the REPL history kept across sessions (older ones are dropped at start)."""

HISTORY_MAX_BYTES = 1 << 20
"""The history file is trimmed to at most this size at start (an entry may be a long paste)."""


def trim_history(path: Path, keep: int = HISTORY_KEEP, max_bytes: int = HISTORY_MAX_BYTES) -> None:
    """Keep the last ``keep`` entries of a prompt_toolkit history file, within ``max_bytes``.

    The file is a sequence of entries, each a ``# timestamp`` line followed by ``+text`` lines;
    it is rewritten (atomically: a temporary file, then a rename) only when it is over a limit.
    """
    try:
        size = path.stat().st_size
        if size == 0:
            return
        with open(path, "rb") as f:
            if size > 8 * max_bytes:
                f.seek(size - 8 * max_bytes)  # a file grown far beyond the limit: read its tail only
            data = f.read()
    except OSError:
        return
    lines = data.split(b"\n")
    starts = [i for i, ln in enumerate(lines) if ln.startswith(b"# ")]
    if len(starts) <= keep and size <= max_bytes:
        return
    entries = [b"\n".join(lines[a:b]).strip(b"\n") for a, b in zip(starts, starts[1:] + [len(lines)])]
    kept: list[bytes] = []
    total = 0
    for e in reversed(entries[-keep:]):
        if total + len(e) + 2 > max_bytes:
            break
        kept.append(e)
        total += len(e) + 2
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_bytes(b"".join(b"\n" + e + b"\n" for e in reversed(kept)))
        os.replace(tmp, path)
    except OSError:
        pass


def sequence_point(session: LiveSession, before: str) -> str | None:
    """Where the sequence typed so far (``before``, up to the item being typed) ends: the point
    the next item must start at.  None when an item is unknown or ends nowhere."""
    point = session.where().point
    # the items already written: names separated by commas, `for 5 s` and repeat syntax ignored
    items = [p.strip() for p in before.split(",")[:-1]]
    for item in items:
        m = _IDENT.match(item)
        if m is None:
            return None
        name = m.group(0)
        if name == "repeat":
            return None
        e = session.atoms.get(name)
        if e is None:
            return None
        if e.target is not None:
            point = e.target
    return point


class ReplCompleter:
    """prompt_toolkit completer: commands, point names, and the atoms that can start here."""

    def __init__(self, session: LiveSession) -> None:
        from prompt_toolkit.completion import Completer, Completion, PathCompleter

        self.session = session
        self._Completion = Completion
        self._paths = PathCompleter(expanduser=True)
        outer = self

        class _C(Completer):
            def get_completions(self, document: Any, complete_event: Any) -> Iterable[Any]:
                yield from outer.complete(document, complete_event)

        self.completer = _C()

    def words(self, text_before: str) -> list[tuple[str, str]]:
        """``(candidate, what it is)`` for the word being typed at the end of ``text_before``."""
        s = self.session
        stripped = text_before.lstrip()
        m = re.search(r"[:A-Za-z0-9_]*$", text_before)
        word = m.group(0) if m else ""
        if stripped.startswith(":"):
            if " " in stripped:
                return []
            return [(c, d) for c, (_a, d) in COMMANDS.items() if c.startswith(word)]
        first = stripped.split(None, 1)[0] if stripped else ""
        if first in DECLARATION_KEYWORDS and stripped != first:
            names = [(p, "point") for p in [*s.point_names, *s.points]]
            names += [(a, f"{e.kind} atom") for a, e in s.atoms.items()]
            seen: dict[str, str] = {}
            for n, d in names:
                seen.setdefault(n, d)
            return [(n, d) for n, d in seen.items() if n.startswith(word) and n != word]
        point = sequence_point(s, text_before)
        if point is None:
            return []
        here = s.atoms_here(point)
        out = [(e.name, e.describe()) for e in here if e.name.startswith(word)]
        if not stripped or stripped == word:
            out += [(c, d) for c, (_a, d) in COMMANDS.items() if c.startswith(word) and word.startswith(":")]
        return out

    def complete(self, document: Any, complete_event: Any) -> Iterable[Any]:
        before = document.text_before_cursor
        stripped = before.lstrip()
        if stripped.startswith((":log ", ":plot ")):
            from prompt_toolkit.document import Document

            arg = stripped.split(" ", 1)[1]
            yield from self._paths.get_completions(Document(arg, len(arg)), complete_event)
            return
        m = re.search(r"[:A-Za-z0-9_]*$", before)
        word = m.group(0) if m else ""
        for cand, meta in self.words(before):
            yield self._Completion(cand, start_position=-len(word), display_meta=meta)


def freeze_heap(terminal: bool) -> None:
    """Call before the plant starts: import what the prompt needs and freeze the heap.

    A full garbage collection walks every object of the process (numpy, scipy, lark and
    prompt_toolkit make a few hundred thousand) while holding the GIL: tens of ms in which the
    control thread cannot run.  What exists before the session starts lives as long as the
    process, so it is moved out of the collector's walks (``gc.freeze``), and the collection
    that does this runs before the control thread exists.
    """
    if terminal:
        import prompt_toolkit.completion  # noqa: F401
        import prompt_toolkit.history  # noqa: F401
        import prompt_toolkit.patch_stdout  # noqa: F401
        import prompt_toolkit.shortcuts  # noqa: F401
    gc.collect()
    gc.freeze()


def _event_line(ev: SessionEvent) -> str:
    return f"t = {ev.t:8.3f} s  {ev.message}"


def run_terminal(shell: Shell, *, json_mode: bool = False, out: IO[str] | None = None) -> None:
    """The interactive REPL at a terminal; returns on :quit or Ctrl-D (the caller closes).

    The plant's events are printed above the prompt by the prompt's own event loop
    (``run_in_terminal`` scheduled with ``call_soon_threadsafe``), only while a prompt is up
    and not finishing; between two prompts the main thread prints them.  (A printer writing
    through the ``patch_stdout`` proxy from its own thread races with a prompt that is starting
    or ending, and the prompt can stop reading keys.)
    """
    from prompt_toolkit import PromptSession
    from prompt_toolkit.application import run_in_terminal
    from prompt_toolkit.history import FileHistory, InMemoryHistory
    from prompt_toolkit.patch_stdout import patch_stdout

    session = shell.session
    hist: Any
    path = history_path()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.touch(exist_ok=True)
        trim_history(path)  # bounded across sessions
        hist = FileHistory(str(path))
    except OSError as exc:
        print(f"dmdl repl: history not kept ({path}: {exc.strerror})", file=sys.stderr)
        hist = InMemoryHistory()
    prompt: PromptSession[str] = PromptSession(history=hist, completer=ReplCompleter(session).completer, complete_while_typing=False)
    real_out = out or sys.stdout
    print_lock = threading.Lock()

    def say(text: str) -> None:
        with print_lock:
            real_out.write(text + "\n")
            real_out.flush()

    def event_text() -> str:
        evs = session.drain_events()
        if json_mode:
            return "\n".join(json.dumps({"event": e.kind, "t": round(e.t, 6), "message": e.message}) for e in evs)
        return "\n".join(_event_line(e) for e in evs)

    def prompt_up() -> bool:
        app = prompt.app
        fut = getattr(app, "future", None)
        return bool(app.is_running and fut is not None and not fut.done())

    def flush_in_loop() -> None:  # runs on the prompt's event loop
        if prompt_up():
            text = event_text()
            if text:
                run_in_terminal(lambda: say(text))

    stop = threading.Event()

    def printer() -> None:
        while not stop.wait(0.05):
            if session.events and prompt_up():
                loop = getattr(prompt.app, "loop", None)
                try:
                    if loop is not None:
                        loop.call_soon_threadsafe(flush_in_loop)
                except RuntimeError:  # the prompt's loop just closed: the main thread prints
                    pass

    def flush_here() -> None:
        text = event_text()
        if text:
            say(text)

    with patch_stdout(raw=True):
        t = threading.Thread(target=printer, name="dmdl-printer", daemon=True)
        t.start()
        try:
            while True:
                flush_here()
                try:
                    line = prompt.prompt(PROMPT)
                except KeyboardInterrupt:
                    say(session.interrupt())
                    continue
                except EOFError:
                    break
                try:
                    reply = shell.handle(line)
                except KeyboardInterrupt:
                    say(session.interrupt())
                    continue
                flush_here()
                if json_mode:
                    say(reply.dumps())
                elif reply.message:
                    say(reply.message if reply.ok else f"rejected: {reply.message}")
                if reply.quit:
                    break
        finally:
            stop.set()
            t.join(timeout=1.0)
            flush_here()


def run_script(shell: Shell, stream: IO[str], out: IO[str], *, json_mode: bool = False) -> None:
    """The REPL without a terminal: one line at a time, each fragment run to its end."""
    session = shell.session
    session.drain_events()
    while True:
        line = stream.readline()
        if not line:
            return
        try:
            reply = shell.handle(line)
            if reply.ok and not line.lstrip().startswith(":") and line.strip() and not line.lstrip().startswith("#"):
                session.wait_settled()
        except KeyboardInterrupt:
            reply = Reply(line.rstrip("\n"), False, shell.where_point(), session.interrupt())
        events = session.drain_events()
        if json_mode:
            # the plant's own doings during the line belong to its one object
            msg = "\n".join([reply.message, *(_event_line(e) for e in events)]).strip("\n")
            reply = Reply(reply.input, reply.ok, shell.where_point(), msg, reply.quit)
            out.write(reply.dumps() + "\n")
        else:
            out.write(f"{PROMPT}{reply.input}\n")
            if reply.message:
                out.write((reply.message if reply.ok else f"rejected: {reply.message}") + "\n")
            for e in events:
                out.write(_event_line(e) + "\n")
        out.flush()
        if reply.quit:
            return
