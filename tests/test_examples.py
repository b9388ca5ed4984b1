"""Every example a user is shown is run (issue 10, item 3).

The examples are read from where the user reads them, at collection time, so that a new example
is a new test case without editing this file:

a. README.md's fenced blocks: each command of a ```sh block is run (the README's test command,
   ``python3 -m pip install -e '.[test,plot]' && python3 -m pytest``, is not run recursively: it
   is compared with the last line of ``.ci/run``, modulo ``python``/``python3``, which that
   script uses inside its own virtual environment; ``pip install`` parts are not run);
b. the ```sh and ```text blocks of docs/*.md (and README.md) whose lines are commands;
c. the ``examples:`` section of the ``--help`` epilogue of ``dmdl`` and of every subcommand of
   the argparse parser of :mod:`dmdl.cli`;
d. the ```chor snippets of README.md and docs/*.md: ``dmdl check`` (exit 0 and ``ok:``, or the
   exit code and the diagnostic codes the snippet's marker names) and, when valid, ``dmdl run``.

Conventions for writers of the docs and the epilogues
-----------------------------------------------------
Fences.  Every fenced block of README.md and docs/*.md has a language tag; an untagged one fails
``test_every_fence_is_tagged_and_every_marker_known`` (so no example is skipped by accident):

  ```chor    a choreography script, checked (and run when valid), see d. above;
  ```sh      commands, one a line, each run; a leading ``$ `` is allowed and a trailing
             ``# comment`` dropped; in ``a && b`` the ``dmdl`` parts run;
  ```text    output, or a transcript: its lines starting with ``$ `` are commands, run in order
             in one working directory, and the lines after each one (to the next ``$ ``) are an
             excerpt of its output, compared in order with every number masked; ``$ echo $?``
             checks the previous command's exit code; other lines starting with ``dmdl`` (a
             banner such as ``dmdl repl: ...``, a prompt ``dmdl> ...``) are output, not commands;
  ```python  Python: a block written as a doctest session (``>>> ``) is run with doctest; other
             Python (sketches that name a board, a controller...) is not run;
  ```c       C (not run by this file).

Markers.  An HTML comment on the line just above a fence (blank lines allowed between) is the
block's marker, ``<!-- key: value; key: value -->``; any other comment there is an error:

  expect: exit N [CODE ...]  the block's commands, or the snippet, exit with N (default 0); each
                             CODE (``chain-break``, ``missing-with``...) must be reported: for a
                             snippet among the ``code`` of ``dmdl check --json``'s errors, for a
                             command as ``error[CODE]`` in its output;
  file: NAME                 (chor) the snippet's file name (its diagnostics then say NAME);
                             later blocks of the document may use it (``prelude:``, ``output of:``);
  prelude: NAME | PATH       (chor) the snippet is a fragment: the chor block of this document
                             named NAME (else the script at PATH, from the repo root) is put
                             before it, without its ``run`` line if the fragment has its own;
  output of: COMMAND         (text) the block is COMMAND's output (an excerpt, in order, numbers
                             masked; JSON lines compare ``input``, ``ok``, ``where`` exactly and
                             ``message`` masked); the document's ``file:`` snippets are in its
                             working directory; the block's ``dmdl> `` lines, or the ``input``
                             values of its JSON lines, are COMMAND's stdin, or the file it reads
                             with ``< FILE``.

Rigs.  A ``dmdl rig-emulator`` command is started in the background and kept up for the
commands after it (same block, document or epilogue, up to the next emulator) that name an
emulator's address (``/dev/pts/N``, ``socket://127.0.0.1:PORT``): the address it prints is
substituted (``--tcp PORT`` runs as ``--tcp 0``, a free port); at the end it is stopped with
SIGTERM and must exit 0.  An emulator with no such command is just started and stopped.  A
``--device`` naming a hardware port (``/dev/ttyUSB0``, ``/dev/ttyACM0``, ``COM3``) gets an
emulator started here for the script's plant and rate.  A rig run is real time and not
repeatable: its transcript's transition lines (``t = ...``, ``hand-off``) are not compared, and
a run that faults (exit 3, stopped safely: a watchdog on a loaded machine, or the arm beyond the
board's two turns after an unlucky hand-off) is run again, RIG_ATTEMPTS times in all.

Epilogues.  The section starts at a line ``examples...:`` that is not indented and ends at the
next line that is not indented.  Each line is ``COMMAND  what it does`` (two spaces; a
description with ``(exit N`` expects that exit code, else 0), or, if
any line starts with ``$ ``, the section is a transcript: ``$ `` lines are commands, the lines
right after one (to a blank line; a trailing ``  <- note`` dropped) are its output.

The REPL.  ``dmdl repl`` at a terminal (no ``--json``, no pipe) runs on a pty (pexpect): it must
show its prompt and quit cleanly on ``:quit``.  ``dmdl repl --json`` with no input is fed
``:where``.  ``$XDG_DATA_HOME`` (its history) is the scratch directory's.

Working directory.  Each example runs in a scratch directory whose entries are symlinks to the
repo root's, so ``scripts/...`` resolves as from the root while the files an example writes
(``run.csv``, ``run.png``, ``modes.dot``) land in the scratch directory, not in the checkout.
``dmdl`` is the console script installed beside this Python (else ``python -m dmdl``).

Speed.  Examples in real time (``--realtime``, the REPL) are started in background threads
(staggered) when the first test of this module starts; each test then waits for its own.  A rig
example (an emulator and its host, with watchdogs of 3 sample periods and 100 ms) runs in its
own test, one at a time, in the foreground.  Everything but the rigs runs niced.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import re
import select
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCUMENTS = [README, *sorted((ROOT / "docs").glob("*.md"))]
CI_RUN = ROOT / ".ci" / "run"

TIMEOUT = 180.0  # seconds, one command (a 20 s run in real time takes about 22 s)
LANGS = {"chor", "sh", "text", "python", "c"}
MARKER_KEYS = {"expect", "file", "prelude", "output of"}


def _dmdl_argv() -> list[str]:
    """The installed console script beside this interpreter, else ``python -m dmdl``."""
    script = Path(sys.executable).parent / "dmdl"
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    return [sys.executable, "-m", "dmdl"]


DMDL = _dmdl_argv()


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT))


# -- reading the examples ----------------------------------------------------------------------


@dataclass
class Fence:
    path: Path
    line: int  # 1-based line of the opening fence
    lang: str
    body: list[str]
    markers: dict[str, str]
    marker_errors: list[str]

    @property
    def where(self) -> str:
        return f"{_rel(self.path)}:{self.line}"


_FENCE = re.compile(r"^ {0,3}(`{3,}|~{3,})\s*([^\s`]*)\s*$")
_COMMENT = re.compile(r"^\s*<!--(.*?)-->\s*$")


def _parse_marker(text: str) -> tuple[dict[str, str], list[str]]:
    markers: dict[str, str] = {}
    errors: list[str] = []
    for part in text.split(";"):
        key, sep, value = part.partition(":")
        key = key.strip().lower()
        if not sep or key not in MARKER_KEYS:
            errors.append(f"not a marker ({', '.join(sorted(MARKER_KEYS))}): {part.strip()!r}")
            continue
        markers[key] = value.strip()
    return markers, errors


def read_fences(path: Path) -> list[Fence]:
    lines = path.read_text(encoding="utf-8").splitlines()
    out: list[Fence] = []
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        ticks, lang = m.group(1), m.group(2).lower()
        j = i + 1
        while j < len(lines) and lines[j].strip() != ticks:
            j += 1
        markers: dict[str, str] = {}
        errors: list[str] = []
        k = i - 1
        while k >= 0 and not lines[k].strip():
            k -= 1
        if k >= 0 and (c := _COMMENT.match(lines[k])):
            markers, errors = _parse_marker(c.group(1))
        out.append(Fence(path, i + 1, lang, lines[i + 1 : j], markers, errors))
        i = j + 1
    return out


def _strip_comment(line: str) -> str:
    """Drop a trailing ``# comment`` (a ``#`` after whitespace, outside quotes)."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip()
    return line.rstrip()


def _expect(markers: dict[str, str]) -> tuple[int, tuple[str, ...]]:
    words = markers.get("expect", "").split()
    if not words:
        return 0, ()
    assert words[0] == "exit" and len(words) >= 2 and words[1].isdigit(), f"bad expect marker: {words}"
    return int(words[1]), tuple(words[2:])


@dataclass
class Cmd:
    text: str  # the command as printed, without a prompt or a comment
    where: str
    expect_exit: int = 0
    codes: tuple[str, ...] = ()
    shown: list[str] = field(default_factory=list)  # the output shown after it (an excerpt)
    stdin: str | None = None


@dataclass
class Case:
    id: str
    kind: str  # "commands", "ci", "chor", "output"
    cmds: list[Cmd] = field(default_factory=list)
    fence: Fence | None = None
    doc_files: dict[str, str] = field(default_factory=dict)  # `file:` snippets of the document
    readme_line: str = ""

    @property
    def slow(self) -> bool:
        """Runs in real time: started early, in the background."""
        texts = [c.text for c in self.cmds]
        if self.fence is not None:
            texts.append(self.fence.markers.get("output of", ""))
        return any(_REAL_TIME.search(t) for t in texts)


_REAL_TIME = re.compile(r"rig-emulator|--device|--realtime|\bdmdl repl\b")
# Rigs (an emulator and its host) are the examples with deadlines: watchdogs of 3 sample periods
# and 100 ms.  Every other command (simulations, checks, the REPL on the simulated plant) runs
# niced, so that on a small machine it does not starve the rigs running beside it, and at most
# two rig examples run at a time.
_RIG = re.compile(r"rig-emulator|--device")
_NICE = [nice, "-n", "10"] if (nice := shutil.which("nice")) else []
_RIGS_AT_ONCE = threading.Semaphore(1)


_EMU_ADDRESS = re.compile(r"/dev/pts/\w+|socket://127\.0\.0\.1:\d+")
_HW_PORT = re.compile(r"(?<=--device )(/dev/tty(?:USB|ACM|S)\d+|COM\d+)\b")


def _is_emulator(text: str) -> bool:
    return text.startswith("dmdl rig-emulator")


def _is_dmdl(text: str) -> bool:
    return bool(re.search(r"(^|\|\s*)dmdl\s", text + " "))


_OUTPUT_OPTS = ("--log", "--plot", "--dot", "--animate", "-o", "--output")


def _words(text: str) -> list[str]:
    try:
        return shlex.split(text)
    except ValueError:
        return text.split()


def _outputs(text: str) -> list[str]:
    """The files a command writes: the values of its --log, --plot, --dot, --animate, -o."""
    words = _words(text)
    return [words[i + 1] for i, w in enumerate(words[:-1]) if w in _OUTPUT_OPTS]


def group_commands(cmds: list[Cmd], prefix: str) -> list[Case]:
    """One case per command; an emulator with the commands that use it; ``echo``/``head`` of a
    transcript with the command before them; a command that reads a file an earlier command
    writes (``dmdl identify swing.jsonl`` after ``dmdl run ... --log swing.jsonl``) with that
    command, in its scratch directory."""
    cases: list[Case] = []
    emulator: Case | None = None
    written: dict[str, Case] = {}  # a file an earlier command writes (--log, -o...) -> its case
    for c in cmds:
        reads = [w for w in _words(c.text) if w in written and w not in _outputs(c.text)]
        if _is_emulator(c.text):
            emulator = Case("", "commands", [c])
            cases.append(emulator)
        elif emulator is not None and _EMU_ADDRESS.search(c.text):
            emulator.cmds.append(c)
        elif not _is_dmdl(c.text) and cases:
            cases[-1].cmds.append(c)  # `$ echo $?`, `$ head -3 run.csv`: about the command before
        elif reads:
            written[reads[0]].cmds.append(c)  # `dmdl plot run.csv`: in the scratch that has run.csv
        else:
            cases.append(Case("", "commands", [c]))
        owner = next(k for k in reversed(cases) if c in k.cmds)
        for f in _outputs(c.text):
            written[f] = owner
    for case in cases:
        dmdl_cmds = [c for c in case.cmds if _is_dmdl(c.text)]
        case.id = f"{prefix}:{dmdl_cmds[0].where.rsplit(':', 1)[-1]} " + " + ".join(c.text for c in dmdl_cmds)
    return cases


UNKNOWN_COMMANDS: list[str] = []  # commands of ```sh blocks that are neither dmdl, pip nor pytest


def _sh_commands(fence: Fence) -> tuple[list[Cmd], list[Case]]:
    """Commands of a ```sh block, and the README's test command as a `ci` case."""
    expect, codes = _expect(fence.markers)
    cmds: list[Cmd] = []
    ci: list[Case] = []
    for n, raw in enumerate(fence.body):
        line = _strip_comment(raw).strip()
        line = line.removeprefix("$ ")
        if not line:
            continue
        where = f"{_rel(fence.path)}:{fence.line + 1 + n}"
        if re.search(r"-m pytest\b", line):
            ci.append(Case(f"{where} {line}", "ci", readme_line=line))
            continue
        for part in (p.strip() for p in line.split("&&")):
            if _is_dmdl(part):
                cmds.append(Cmd(part, where, expect, codes))
            elif not re.match(r"python3? -m pip install\b", part):
                UNKNOWN_COMMANDS.append(f"{where}: {part!r}")
    return cmds, ci


def _transcript_commands(body: list[str], where_of, expect: int, codes: tuple[str, ...],
                         *, stop_at_blank: bool) -> list[Cmd]:
    """``$ `` lines of a transcript, each with the output lines after it."""
    cmds: list[Cmd] = []
    current: Cmd | None = None
    for n, raw in enumerate(body):
        s = raw.strip()
        if s.startswith("$ "):
            text = re.split(r"\s{2,}", _strip_comment(s[2:]).strip())[0]
            current = Cmd(text, where_of(n), expect, codes)
            cmds.append(current)
        elif not s:
            if stop_at_blank:
                current = None
        elif current is not None:
            current.shown.append(re.split(r"\s{2,}<-", s)[0] if stop_at_blank else raw)
    return cmds


def doc_cases(path: Path) -> list[Case]:
    cases: list[Case] = []
    cmds: list[Cmd] = []
    files: dict[str, str] = {}
    for fence in read_fences(path):
        if fence.lang == "chor":
            text = "\n".join(fence.body) + "\n"
            if "file" in fence.markers:
                files[fence.markers["file"]] = text
            first = next((" ".join(_strip_comment(l).split()) for l in fence.body if l.strip()), "")
            label = fence.markers.get("file") or first
            cases.append(Case(f"{fence.where} {label}", "chor", fence=fence, doc_files=dict(files)))
        elif "output of" in fence.markers:
            cases.append(Case(f"{fence.where} output of {fence.markers['output of']}", "output",
                              fence=fence, doc_files=dict(files)))
        elif fence.lang == "sh":
            more, ci = _sh_commands(fence)
            cmds += more
            cases += ci
        elif fence.lang == "text":
            expect, codes = _expect(fence.markers)
            cmds += _transcript_commands(fence.body, lambda n, f=fence: f"{_rel(f.path)}:{f.line + 1 + n}",
                                         expect, codes, stop_at_blank=False)
    return cases + group_commands(cmds, _rel(path))


def _subcommand_parsers() -> list[tuple[str, argparse.ArgumentParser]]:
    from dmdl.cli import build_parser

    parser = build_parser()
    out = [("dmdl", parser)]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            out += [(f"dmdl {name}", sub) for name, sub in action.choices.items()]
    return out


def examples_section(help_text: str) -> list[tuple[int, str]]:
    """``(n, line)`` of the ``examples:`` section of a help text: from the line that
    starts with ``examples`` and ends with ``:`` to the next line that is not indented."""
    lines = help_text.splitlines()
    start = next((i for i, l in enumerate(lines) if re.match(r"examples\b.*:$", l)), None)
    if start is None:
        return []
    out = []
    for i in range(start + 1, len(lines)):
        if lines[i].strip() and not lines[i][0].isspace():
            break
        out.append((i - start, lines[i]))  # counted from the `examples:` line: ids stay put
    return out


def help_cases() -> list[Case]:
    cases: list[Case] = []
    for prog, parser in _subcommand_parsers():
        section = examples_section(parser.format_help())
        prefix = f"{prog} --help"
        if any(l.strip().startswith("$ ") for _, l in section):  # a transcript
            cmds = _transcript_commands([l for _, l in section], lambda n, s=section, p=prefix: f"{p}:{s[n][0]}",
                                        0, (), stop_at_blank=True)
        else:  # one command a line, then two spaces and what it does
            # a description may state the exit code the command ends with: "(exit 4, cut)"
            cmds = [Cmd(re.split(r"\s{2,}", l.strip())[0], f"{prefix}:{n}",
                        int(m.group(1)) if (m := re.search(r"\(exit (\d+)", l)) else 0)
                    for n, l in section if l.strip()]
        cases += group_commands(cmds, prefix)
    return cases


def _all_cases() -> list[Case]:
    cases: list[Case] = []
    for path in DOCUMENTS:
        cases += doc_cases(path)
    cases += help_cases()
    seen: dict[str, int] = {}
    for c in cases:  # readable and unique ids
        seen[c.id] = seen.get(c.id, 0) + 1
        if seen[c.id] > 1:
            c.id += f" #{seen[c.id]}"
    return cases


CASES = _all_cases()


def _params(pred) -> list:
    return [pytest.param(c, id=c.id) for c in CASES if pred(c)]


# -- running them ------------------------------------------------------------------------------


class Scratch:
    """A working directory that looks like the repo root (symlinks) but keeps what is written."""

    def __init__(self) -> None:
        self.path = Path(tempfile.mkdtemp(prefix="dmdl-example-"))
        for entry in ROOT.iterdir():
            if not entry.name.startswith(".") and entry.name not in ("build", "dmdl.egg-info"):
                (self.path / entry.name).symlink_to(entry)
        self.env = dict(os.environ, PYTHONUNBUFFERED="1", XDG_DATA_HOME=str(self.path / ".data"), TERM="dumb")

    def __enter__(self) -> Scratch:
        return self

    def __exit__(self, *exc: object) -> None:
        shutil.rmtree(self.path, ignore_errors=True)


@dataclass
class Result:
    text: str
    returncode: int | None
    out: str
    err: str

    def __str__(self) -> str:
        return f"$ {self.text}\nexit {self.returncode}\n--- stdout\n{self.out}\n--- stderr\n{self.err}"


class Emulator:
    """``dmdl rig-emulator ...`` in the background; ``address`` is the first line it prints."""

    def __init__(self, text: str, scratch: Scratch) -> None:
        self.text = text
        argv = shlex.split(text)[1:]
        if "--tcp" in argv:
            argv[argv.index("--tcp") + 1] = "0"  # any free port: the printed one is substituted
        self.kind = "tcp" if "--tcp" in argv else "pty"
        self.err_path = scratch.path / f".emulator-{id(self)}.err"
        self._err = open(self.err_path, "w")
        self.proc = subprocess.Popen(DMDL + argv, cwd=scratch.path, env=scratch.env, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=self._err)
        self.first_line = self._read_line(60.0)
        self.address = self.first_line.strip()
        self._stopped: Result | None = None

    def _read_line(self, timeout: float) -> str:
        assert self.proc.stdout is not None
        fd, buf, deadline = self.proc.stdout.fileno(), b"", time.monotonic() + timeout
        while b"\n" not in buf:
            left = deadline - time.monotonic()
            if left <= 0 or self.proc.poll() is not None and not select.select([fd], [], [], 0)[0]:
                break
            if select.select([fd], [], [], min(left, 0.5))[0]:
                chunk = os.read(fd, 4096)
                if not chunk:
                    break
                buf += chunk
        return buf.decode(errors="replace").split("\n", 1)[0]

    def stop(self) -> Result:
        if self._stopped is not None:
            return self._stopped
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)  # the documented way to stop it: exit 0
        try:
            rc: int | None = self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            rc = None
        assert self.proc.stdout is not None
        rest = self.proc.stdout.read().decode(errors="replace")
        self.proc.stdout.close()
        self._err.close()
        self._stopped = Result(self.text, rc, self.first_line + "\n" + rest, self.err_path.read_text(errors="replace"))
        return self._stopped


def _script_of(text: str) -> Path:
    script = next((t for t in shlex.split(text) if t.endswith(".chor")), None)
    assert script, f"no .chor script in {text!r}"
    return ROOT / script


def _plant_and_rate(script: Path) -> tuple[str, str]:
    src = script.read_text()
    plant = re.search(r"^\s*plant\s+(\w+)", src, re.M)
    rate = re.search(r"^\s*rate\s+([0-9.]+)\s*Hz", src, re.M)
    assert plant, f"{script}: no plant line"
    return plant.group(1), rate.group(1) if rate else "60"  # the checker's default rate


def _shell(text: str) -> list[str]:
    """``bash -c TEXT`` with ``dmdl`` being our dmdl and a pipeline failing when dmdl fails."""
    func = "dmdl() { " + " ".join(shlex.quote(a) for a in DMDL) + ' "$@"; }; '
    for tool in re.findall(r"\|\s*(\w+)", text):
        if tool != "dmdl" and shutil.which(tool) is None:
            pytest.skip(f"{tool} is not installed")
    return ["bash", "-c", "set -o pipefail; " + func + text]


def execute(text: str, scratch: Scratch, stdin: str | None = None) -> Result:
    if re.match(r"dmdl repl\b", text) and "--json" not in text and not re.search(r"[|<]", text) and stdin is None:
        return _interactive_repl(text, scratch)
    if re.search(r"[|<>$]", text) or not text.startswith("dmdl "):
        argv = _shell(text)
    else:
        argv = DMDL + shlex.split(text)[1:]
    if not _RIG.search(text):
        argv = _NICE + argv
    if stdin is None and re.match(r"dmdl repl\b", text) and not re.search(r"[|<]", text):
        stdin = ":where\n"
    try:
        proc = subprocess.run(argv, cwd=scratch.path, env=scratch.env, capture_output=True, text=True,
                              input=stdin if stdin is not None else "", timeout=TIMEOUT)
    except subprocess.TimeoutExpired as exc:
        raise AssertionError(f"$ {text}\ndid not end within {TIMEOUT:g} s\n{exc.stdout!r}\n{exc.stderr!r}") from None
    return Result(text, proc.returncode, proc.stdout, proc.stderr)


def _interactive_repl(text: str, scratch: Scratch) -> Result:
    pexpect = pytest.importorskip("pexpect")
    argv = ([] if _RIG.search(text) else _NICE) + DMDL + shlex.split(text)[1:]
    child = pexpect.spawn(argv[0], argv[1:], cwd=str(scratch.path), env=scratch.env, encoding="utf-8",
                          timeout=60, dimensions=(50, 250))
    child.delaybeforesend = None
    child.logfile_read = io.StringIO()
    try:
        child.expect_exact("dmdl> ")
        child.sendline(":quit")
        child.expect(pexpect.EOF, timeout=60)
    except (pexpect.TIMEOUT, pexpect.EOF) as exc:
        child.close(force=True)
        raise AssertionError(f"$ {text}\n{type(exc).__name__}; the session so far:\n"
                             f"{child.logfile_read.getvalue()}") from None
    child.close()
    return Result(text, child.exitstatus, child.logfile_read.getvalue(), "")


_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")


def masked(line: str) -> str:
    """A line with every number replaced by ``N`` and runs of spaces by one."""
    return " ".join(_NUMBER.sub("N", line).split())


_EVENT = re.compile(r"^\s*(t =|hand-off)")  # a transition line of `dmdl run`'s output


def assert_excerpt(shown: list[str], res: Result) -> None:
    """Every shown line is in the output, those of stdout in stdout's order (numbers masked).

    On a rig (``--device``) which transitions happen, and when, depends on the real-time run
    (pump -> coast or pump -> brake): there the transition lines are not compared."""
    out = [masked(l) for l in res.out.splitlines()]
    err = {masked(l) for l in res.err.splitlines()}
    on_rig = "--device" in res.text
    pos = 0
    for line in shown:
        want = masked(line)
        if not want or on_rig and _EVENT.match(line):
            continue
        if want in out[pos:]:
            pos = out.index(want, pos) + 1
        elif want not in err:
            raise AssertionError(f"the example shows the line\n  {line}\nwhich the output lacks "
                                 f"(numbers masked, in order):\n{res}")


def _opt_values(tokens: list[str], opt: str) -> list[str]:
    return [tokens[i + 1] for i, t in enumerate(tokens[:-1]) if t == opt]


def check_result(cmd: Cmd, res: Result, scratch: Scratch) -> None:
    """The exit code, then what a successful command of its kind must have printed or written."""
    assert res.returncode == cmd.expect_exit, f"{cmd.where}: expected exit {cmd.expect_exit}\n{res}"
    both = res.out + res.err
    for code in cmd.codes:
        assert f"error[{code}]" in both, f"{cmd.where}: expected error[{code}]\n{res}"
    if cmd.shown:
        assert_excerpt(cmd.shown, res)
    if res.returncode != 0 or not _is_dmdl(cmd.text):
        return
    segment = cmd.text[cmd.text.index("dmdl "):]
    piped = "|" in segment
    tokens = shlex.split(segment.split("|")[0])
    sub, as_json = tokens[1], "--json" in tokens
    if sub == "run":
        if as_json and not piped:
            assert json.loads(res.out)["status"] == "completed", str(res)
        elif not piped:
            assert "completed:" in res.out, str(res)
    elif sub == "check":
        if as_json and not piped:
            assert json.loads(res.out)["ok"] is True, str(res)
        else:
            assert "ok:" in res.out, str(res)
    elif sub == "plants":
        names = [t for t in tokens[2:] if not t.startswith("-")]
        assert res.out.strip(), str(res)
        for name in names:
            assert name in res.out, str(res)
        if as_json and not piped:
            json.loads(res.out)
    elif sub == "repl":
        if as_json and not piped:
            replies = [json.loads(l) for l in res.out.splitlines() if l.strip()]
            assert replies and all({"input", "ok", "where", "message"} <= set(r) for r in replies), str(res)
        else:
            assert "session ended" in both, str(res)
    for opt in ("--log", "--plot", "--dot"):
        for value in _opt_values(tokens, opt):
            written = scratch.path / value
            assert written.is_file() and written.stat().st_size > 0, f"{cmd.where}: {opt} {value} not written\n{res}"


RIG_ATTEMPTS = 3


def run_commands(case: Case) -> None:
    for attempt in range(1, RIG_ATTEMPTS + 1):
        try:
            return _run_commands_once(case)
        except AssertionError as exc:
            # (pytest's assertion rewriting indents the message's continuation lines)
            if attempt == RIG_ATTEMPTS or not re.search(r"^\s*\$ dmdl (run|repl) .*--device .*\n\s*exit 3\n", str(exc),
                                                        re.M):
                raise
            # A rig run is in real time, and not repeatable: a loaded machine trips a watchdog
            # (the host's: 3 sample periods; the board's: 100 ms), and the swing-up's timing
            # varies the hand-off to balance, from which the arm sometimes travels beyond the
            # board's safe range (two turns; FAULT 2).  A fault (exit 3: the rig was stopped
            # safely) is run again, up to RIG_ATTEMPTS times in all.
            print(f"{case.id}: attempt {attempt} faulted (exit 3), run again:\n{exc}", file=sys.stderr)


def _run_commands_once(case: Case) -> None:
    if any(_RIG.search(c.text) for c in case.cmds):
        with _RIGS_AT_ONCE:
            _run_commands_in_scratch(case)
    else:
        _run_commands_in_scratch(case)


def _run_commands_in_scratch(case: Case) -> None:
    with Scratch() as scratch:
        emulators: list[Emulator] = []
        serving: dict[str, Emulator] = {}  # "pty"/"tcp" -> the emulator the commands use
        prev: Result | None = None
        try:
            for cmd in case.cmds:
                if cmd.text == "echo $?":
                    assert prev is not None and cmd.shown, f"{cmd.where}: `echo $?` of nothing"
                    assert cmd.shown[0].strip() == str(prev.returncode), f"{cmd.where}: the example shows " \
                        f"exit {cmd.shown[0].strip()}\n{prev}"
                    continue
                if _is_emulator(cmd.text):
                    emu = Emulator(cmd.text, scratch)
                    emulators.append(emu)
                    assert re.fullmatch(r"/dev/pts/\d+|socket://127\.0\.0\.1:\d+", emu.address), \
                        f"{cmd.where}: the emulator's first line is not an address: {emu.address!r}\n{emu.stop()}"
                    serving[emu.kind] = emu
                    continue

                def address(m: re.Match, where: str = cmd.where) -> str:
                    emu = serving.get("tcp" if m.group(0).startswith("socket:") else "pty")
                    assert emu is not None, f"{where}: {m.group(0)} names no emulator of this example"
                    return emu.address

                text = _EMU_ADDRESS.sub(address, cmd.text)
                if (hw := _HW_PORT.search(text)) is not None:  # a board: an emulator of the script's rig
                    plant, rate = _plant_and_rate(_script_of(text))
                    emu = Emulator(f"dmdl rig-emulator --pty --plant {plant} --rate {rate}", scratch)
                    emulators.append(emu)
                    text = text[: hw.start()] + emu.address + text[hw.end() :]
                prev = execute(text, scratch, cmd.stdin)
                check_result(cmd, prev, scratch)
        finally:
            stopped = [(emu, emu.stop()) for emu in emulators]
        for emu, res in stopped:
            assert res.returncode == 0, f"the emulator did not stop cleanly on SIGTERM\n{res}"
            shown = next((c.shown for c in case.cmds if c.text == emu.text), [])
            if shown:
                assert_excerpt(shown, res)


def _without_run(text: str) -> str:
    return "\n".join(l for l in text.splitlines() if not re.match(r"\s*run\b", l)) + "\n"


def run_chor(case: Case) -> None:
    fence = case.fence
    assert fence is not None
    expect, codes = _expect(fence.markers)
    text = "\n".join(fence.body) + "\n"
    if prelude := fence.markers.get("prelude"):
        base = case.doc_files.get(prelude)
        if base is None:
            assert (ROOT / prelude).is_file(), f"{fence.where}: prelude {prelude!r} is neither a `file:` " \
                "snippet of this document nor a file of the repo"
            base = (ROOT / prelude).read_text()
        if re.search(r"^\s*run\b", text, re.M):
            base = _without_run(base)
        text = base + "\n" + text
    name = fence.markers.get("file", "snippet.chor")
    with Scratch() as scratch:
        (scratch.path / name).write_text(text)
        res = execute(f"dmdl check {name}", scratch)
        assert res.returncode == expect, f"{fence.where}: expected `dmdl check` to exit {expect}\n{text}\n{res}"
        res_json = execute(f"dmdl check {name} --json", scratch)
        assert res_json.returncode == expect, str(res_json)
        report = json.loads(res_json.out)
        found = {e["code"] for e in report["errors"]}
        assert set(codes) <= found, f"{fence.where}: expected the codes {codes}, got {sorted(found)}\n{res}"
        if expect == 0:
            assert "ok:" in res.out and report["ok"] is True, str(res)
            if re.search(r"^\s*run\b", text, re.M):  # a whole script: it runs as well
                ran = execute(f"dmdl run {name}", scratch)
                assert ran.returncode == 0 and "completed:" in ran.out, f"{fence.where}\n{text}\n{ran}"


def run_output(case: Case) -> None:
    fence = case.fence
    assert fence is not None
    command = fence.markers["output of"]
    expect, codes = _expect(fence.markers)
    body = [l for l in fence.body if l.strip()]
    json_lines = bool(body) and all(l.lstrip().startswith("{") for l in body)
    inputs = [json.loads(l)["input"] for l in body] if json_lines else \
        [l[len("dmdl> "):] for l in fence.body if l.startswith("dmdl> ")]
    with Scratch() as scratch:
        for name, text in case.doc_files.items():
            (scratch.path / name).write_text(text)
        stdin = None
        if (redirect := re.search(r"<\s*(\S+)", command)) is not None:
            (scratch.path / redirect.group(1)).write_text("".join(f"{l}\n" for l in inputs))
        elif inputs:
            stdin = "".join(f"{l}\n" for l in inputs)
        res = execute(command, scratch, stdin)
        check_result(Cmd(command, fence.where, expect, codes), res, scratch)
        if not json_lines:
            assert_excerpt(fence.body, res)
            return
        got = [json.loads(l) for l in res.out.splitlines() if l.strip()]
        want = [json.loads(l) for l in body]
        assert len(got) == len(want), f"{fence.where}: {len(want)} JSON lines shown\n{res}"
        for w, g in zip(want, got):
            assert {k: g.get(k) for k in ("input", "ok", "where")} == {k: w[k] for k in ("input", "ok", "where")}, \
                f"{fence.where}: shown {w}\ngot {g}"
            assert [masked(l) for l in g["message"].splitlines()] == [masked(l) for l in w["message"].splitlines()], \
                f"{fence.where}: shown {w['message']!r}\ngot {g['message']!r}"


RUNNERS = {"commands": run_commands, "chor": run_chor, "output": run_output}

# Real-time examples run in the background, all started when this module's first test starts.
_POOL = ThreadPoolExecutor(max_workers=8, thread_name_prefix="dmdl-example")
_FUTURES: dict[str, Future] = {}
_LOCK = threading.Lock()
_STAGGER = 1.5  # seconds between the starts of two of them: their start-up (imports) is the heavy part
_next_start = [0.0]


def _staggered(runner, case: Case) -> None:
    with _LOCK:
        start = max(time.monotonic(), _next_start[0])
        _next_start[0] = start + _STAGGER
    time.sleep(max(0.0, start - time.monotonic()))
    runner(case)


def _future(case: Case) -> Future:
    with _LOCK:
        if case.id not in _FUTURES:
            _FUTURES[case.id] = _POOL.submit(_staggered, RUNNERS[case.kind], case)
        return _FUTURES[case.id]


@pytest.fixture(scope="module", autouse=True)
def _start_real_time_examples(request):
    slow = []
    for item in request.session.items:
        callspec = getattr(item, "callspec", None)
        if callspec is not None and item.module is request.module:
            case = callspec.params.get("case")
            if isinstance(case, Case) and case.slow:
                slow.append(case)
    # Rigs are not among them: each runs in its own test, alone, in the foreground (two rigs, or
    # a rig beside the suite's other work, starve each other's 3-period watchdogs on 2 cores).
    for case in slow:
        if not _is_rig(case):
            _future(case)
    yield
    _POOL.shutdown(wait=True, cancel_futures=True)


def _is_rig(case: Case) -> bool:
    return any(_RIG.search(m.text) for m in case.cmds)


def run_case(case: Case) -> None:
    if case.slow and not _is_rig(case):
        _future(case).result(timeout=600)
    else:
        RUNNERS[case.kind](case)


# -- the tests ---------------------------------------------------------------------------------


def _in(path: Path):
    return lambda c: c.id.startswith(_rel(path) + ":")


@pytest.mark.parametrize("case", _params(lambda c: c.kind == "ci"))
def test_ci_runs_exactly_the_readme_test_command(case):
    """``.ci/run`` runs the README's command (``python`` is its venv's ``python3``)."""
    lines = [l for l in CI_RUN.read_text().splitlines() if l.strip() and not l.lstrip().startswith("#")]

    def words(s: str) -> list[str]:
        return ["python3" if w == "python" else w for w in shlex.split(s)]

    assert words(lines[-1]) == words(case.readme_line), f".ci/run: {lines[-1]!r}\nREADME: {case.readme_line!r}"
    assert any(l.startswith((". ", "source ")) and l.rstrip().endswith(".venv/bin/activate") for l in lines), \
        ".ci/run no longer activates its virtual environment (where `python` is python3)"


def test_readme_shows_the_install_and_test_commands_first():
    first = read_fences(README)[0]
    assert first.lang == "sh" and [l.strip() for l in first.body][:2] == [
        "python3 -m pip install -e . && dmdl run scripts/swingup.chor",
        "python3 -m pip install -e '.[test,plot]' && python3 -m pytest",
    ]


@pytest.mark.parametrize("case", _params(lambda c: c.kind == "commands" and _in(README)(c)))
def test_readme_command(case):
    run_case(case)


@pytest.mark.parametrize("case", _params(lambda c: c.kind in ("commands", "output") and c.id.startswith("docs/")))
def test_docs_command(case):
    run_case(case)


@pytest.mark.parametrize("case", _params(lambda c: c.id.startswith("dmdl")))
def test_help_example(case):
    run_case(case)


@pytest.mark.parametrize("case", _params(lambda c: c.kind == "chor"))
def test_chor_snippet(case):
    run_case(case)


@pytest.mark.parametrize("fence", [pytest.param(f, id=f.where) for path in DOCUMENTS for f in read_fences(path)
                                   if f.lang == "python" and f.body and f.body[0].startswith(">>> ")])
def test_python_session(fence):
    import doctest

    test = doctest.DocTestParser().get_doctest("\n".join(fence.body) + "\n", {}, fence.where, str(fence.path),
                                               fence.line)
    out = io.StringIO()
    result = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE).run(test, out=out.write)
    assert result.failed == 0, out.getvalue()


def test_every_sh_command_is_run():
    """A ```sh line this file does not know how to run would go untested: say so."""
    assert not UNKNOWN_COMMANDS, "commands of ```sh blocks this file does not run:\n" + "\n".join(UNKNOWN_COMMANDS)


def test_every_help_has_examples():
    for prog, parser in _subcommand_parsers():
        section = [l for _, l in examples_section(parser.format_help()) if l.strip()]
        assert section, f"`{prog} --help` has no examples: section"


def test_every_fence_is_tagged_and_every_marker_known():
    problems = []
    for path in DOCUMENTS:
        for fence in read_fences(path):
            if fence.lang not in LANGS:
                problems.append(f"{fence.where}: fence tagged {fence.lang!r}, expected one of {sorted(LANGS)}")
            problems += [f"{fence.where}: {e}" for e in fence.marker_errors]
            if "output of" in fence.markers and fence.lang != "text":
                problems.append(f"{fence.where}: `output of:` belongs on a ```text block")
            if {"file", "prelude"} & set(fence.markers) and fence.lang != "chor":
                problems.append(f"{fence.where}: `file:`/`prelude:` belong on a ```chor block")
    assert not problems, "\n".join(problems)


def test_the_examples_are_found():
    """The collection itself: the examples this file is meant to cover are among the cases."""
    ids = [c.id for c in CASES]
    assert any(i.startswith("README.md:4 dmdl run scripts/swingup.chor") for i in ids), ids
    assert any("rig-emulator --pty --link thesis --rate 60 + dmdl run scripts/rig_swingup.chor" in i
               and i.startswith("README.md") for i in ids), ids
    assert any(c.kind == "ci" for c in CASES), ids
    assert any(c.kind == "chor" and c.id.startswith("docs/language.md") for c in CASES), ids
    progs = {p for p, _ in _subcommand_parsers()}
    assert all(any(i.startswith(f"{p} --help:") for i in ids) for p in progs), ids
