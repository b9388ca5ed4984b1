"""One input line of the REPL to one reply: a choreography fragment or a ``:command``.

Shared by the terminal and the scripted front ends (:mod:`dmdl.repl.app`), so that a session
typed at the prompt and the same session piped from a file answer alike.
"""

from __future__ import annotations

__all__ = ["Shell", "Reply", "COMMANDS"]

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dmdl.errors import DmdlError, plural
from dmdl.repl.session import LiveSession, SessionError

#: command -> (argument, what it does); the completer and :help read this table
COMMANDS: dict[str, tuple[str, str]] = {
    ":where": ("", "where the plant is: the running atom or the hold, and where the next fragment starts"),
    ":state": ("", "the measured state, the input, the mode, timing (and the link, on a rig)"),
    ":atoms": ("", "the atoms and choreographies that can start where the next fragment starts"),
    ":stop": ("", "safe stop: end the running atom, the queue and the idle hold (u = 0 / DISARM)"),
    ":log": ("PATH [--force] | off", "log every sample from now to PATH (.csv or .jsonl); `:log off` stops"),
    ":plot": ("PATH [--force]", "draw the history so far to PATH (.png, .svg or .pdf; no suffix: .png)"),
    ":help": ("", "this list"),
    ":quit": ("", "safe stop and leave (also Ctrl-D, or the end of the input)"),
}

HELP_TEXT = """\
A line is a choreography fragment in the script language, checked against where the plant is:
  pump, balance            run atoms (they must start where the plant is, or where the queue ends)
  pump, balance for 5 s    the fragment's own time limit (its last hold keeps holding after it)
  atom wait = hold up with lqr() for 1 s     define an atom (also point, orbit, choreography)
or a command:
{commands}
Between fragments the last hold keeps running; a fragment that ends without a hold leaves the
plant in its safe behaviour (u = 0 in simulation, DISARM on a rig).  Ctrl-C stops a running
fragment safely; Ctrl-D quits with a safe stop."""


@dataclass(frozen=True)
class Reply:
    """The answer to one input line; ``to_json()`` is the ``--json`` object."""

    input: str
    ok: bool
    where: str | None
    message: str
    quit: bool = False

    def to_json(self) -> dict[str, Any]:
        return {"input": self.input, "ok": self.ok, "where": self.where, "message": self.message}

    def dumps(self) -> str:
        return json.dumps(self.to_json())


class Shell:
    """Interprets input lines against a started :class:`LiveSession`."""

    def __init__(self, session: LiveSession) -> None:
        self.session = session
        self.quitting = False

    def where_point(self) -> str | None:
        try:
            return self.session.where().point
        except AssertionError:
            return None

    def handle(self, line: str) -> Reply:
        """The reply to one line; never raises (but KeyboardInterrupt): what goes wrong, a bad
        argument or even a bug in dmdl, is the reply's message, and the session, with the
        plant under control on its own thread, goes on."""
        text = line.strip()
        if not text or text.startswith("#"):
            # blank lines and comments do nothing (one --json object each all the same)
            return Reply(line.rstrip("\n"), True, self.where_point(), "")
        what = text.partition(" ")[0] if text.startswith(":") else "the fragment"
        try:
            if text.startswith(":"):
                ok, msg = self._command(text)
            else:
                # as typed (leading blanks kept): its diagnostics count columns in this line
                res = self.session.submit(line.rstrip("\r\n"))
                ok, msg = res.ok, res.message
        except (DmdlError, OSError, ValueError) as exc:  # what the user gave cannot be done
            ok, msg = False, str(exc) or f"{what}: {type(exc).__name__}"
        except Exception as exc:  # noqa: BLE001 - a bug in dmdl: said, and the session goes on
            detail = str(exc).splitlines()[0][:200] if str(exc) else ""
            ok, msg = False, (f"internal error in {what}: {type(exc).__name__}" + (f": {detail}" if detail else "")
                              + f" (a bug in dmdl; the plant is as it was: {self._where_text()})")
        return Reply(line.rstrip("\n"), ok, self.where_point(), msg, quit=self.quitting)

    def _where_text(self) -> str:
        try:
            return self.session.where().describe()
        except Exception:  # noqa: BLE001 - only for a message about another failure
            return "unknown"

    def _command(self, text: str) -> tuple[bool, str]:
        s = self.session
        name, _, arg = text.partition(" ")
        arg = arg.strip()
        if name not in COMMANDS:
            from dmdl.errors import did_you_mean

            guess = did_you_mean(name, list(COMMANDS))
            return False, f"unknown command {name}" + (f": did you mean {guess}?" if guess else "; :help lists them")
        if name in (":log", ":plot") and not arg:
            if name == ":log":
                return True, (f"logging to {s.log.path}" if s.log is not None else "not logging; :log PATH starts")
            return False, ":plot needs a file name, e.g. :plot session.png"
        if arg and name not in (":log", ":plot"):
            return False, f"{name} takes no argument"
        if name == ":where":
            return True, s.where().describe()
        if name == ":state":
            return True, _format_state(s.state())
        if name == ":atoms":
            w = s.where()
            here = s.atoms_here()
            if not here:
                return True, f"nothing can start at {w.point}" if w.point else "the plant is at no point"
            return True, f"from {w.point}:\n" + "\n".join("  " + e.describe() for e in here)
        if name == ":stop":
            return True, s.stop()
        # --force: replace a file that is not a log/plot dmdl wrote (dmdl.io.outputs; never a symlink)
        force = arg.endswith(" --force") or arg == "--force"
        arg = arg.removesuffix("--force").strip() if force else arg
        if name in (":log", ":plot") and not arg:
            return False, f"{name} needs a file name, e.g. {name} session.{'csv' if name == ':log' else 'png'}"
        if "\x00" in arg:
            return False, f"{name}: a file name cannot contain a NUL byte (\\x00): {arg!r}"
        if name == ":log":
            return True, s.log_to(None if arg == "off" else Path(arg), force=force)
        if name == ":plot":
            path = s.plot(Path(arg), force=force)
            return True, f"plot: {path}"
        if name == ":help":
            cmds = "\n".join(f"  {c + ' ' + a if a else c:<18} {d}" for c, (a, d) in COMMANDS.items())
            return True, HELP_TEXT.format(commands=cmds)
        if name == ":quit":
            self.quitting = True
            return True, "quitting"
        raise SessionError(f"command {name} is not implemented")  # pragma: no cover - table above


def _format_state(d: dict[str, Any]) -> str:
    lines = [f"t = {d['t']:.3f} s, j = {d['j']}, mode {d['mode']}, {plural(d['samples'], 'sample')}",
             "  x: " + ", ".join(f"{k} = {v:+.4f}" for k, v in d["x"].items()),
             "  u: " + ", ".join(f"{k} = {v:+.4f}" for k, v in d["u"].items())]
    if "timing" in d:
        tm = d["timing"]
        lines.append(f"  timing: {tm['rate_hz']:g} Hz, {plural(tm['late_samples'], 'sample')} late by more than a period, "
                     f"worst {tm['max_late_ms']:.1f} ms, {plural(tm['resyncs'], 're-synchronisation')}")
    if "link" in d:
        lk = d["link"]
        lat = lk.get("latency_ms") or {}
        lines.append(f"  link: latency median {lat.get('median', float('nan')):.3f} ms, "
                     f"{lk.get('samples')} samples, gaps {lk.get('sample_gaps')}, crc errors {lk.get('crc_errors')}")
    return "\n".join(lines)
