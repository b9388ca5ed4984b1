"""Located error messages for scripts, rendered like a compiler's, and their JSON form.

A :class:`Diagnostic` says what is wrong (``code``, ``message``), where (``span``), what to do
(``hint``) and which other places matter (``related``: the first declaration of a duplicate...).
Rendered::

    swing.chor:3:22: error[missing-with]: expected `with` and a controller after the point
       3 | atom a = hold down lqr
         |                    ^^^
    hint: write `hold down with lqr(...)`

:class:`ScriptErrors` carries every diagnostic a stage found (a check reports all of its errors,
not only the first) and is a :class:`dmdl.errors.ScriptError`, hence a ``ValueError``.
"""

from __future__ import annotations

__all__ = ["Diagnostic", "ScriptErrors", "render_span", "NOT_TEXT_CODES"]

import functools
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

from dmdl.errors import ScriptError
from dmdl.parser.ast import Span

#: the codes of an input that is not text (a binary file, bytes that are not UTF-8): rendered
#: without a source line, which would be noise (its location and the bad byte, escaped, are in
#: the message)
NOT_TEXT_CODES = frozenset({"binary-file", "not-utf8", "too-large"})

#: the widest source excerpt a diagnostic shows: a longer line is cut to a window of about this
#: many columns around the caret, with ``…`` where it was cut (a 1 MiB line is not repeated)
WINDOW = 120
#: the longest message or hint rendered (one quoting a 100,000-character name is cut, with ``…``)
MAX_TEXT = 500


@dataclass(frozen=True)
class Diagnostic:
    """One located message about a script.

    Parameters
    ----------
    code : short stable identifier (``"missing-with"``, ``"wrong-dimension"``...), for tests,
        tools and documentation
    message : what was expected and what came
    span : where
    hint : what to write instead, or None
    related : other places, each with a note (rendered as ``note:`` lines)
    severity : ``"error"`` (the default) or ``"warning"``
    """

    code: str
    message: str
    span: Span
    hint: str | None = None
    related: tuple[tuple[Span, str], ...] = field(default=())
    severity: Literal["error", "warning"] = "error"

    def render(self, source: str | None = None, *, sources: Mapping[str, str] | None = None) -> str:
        """``file:line:col: error[code]: message``, the source line with the span underlined,
        the hint, then each related place the same way as a ``note``.

        ``source`` is the text of the span's file; ``sources`` the text of each file by name,
        for related places in other files (a REPL fragment's note about the script)."""
        s = self.span

        def text_of(span: Span) -> str | None:
            if sources is not None and span.file in sources:
                return sources[span.file]
            return source if span.file == s.file else None

        lines = [f"{s.file}:{s.line}:{s.column}: {self.severity}[{self.code}]: {_clip(self.message)}"]
        main = source if source is not None or sources is None else sources.get(s.file)
        lines.extend(render_span(s, None if self.code in NOT_TEXT_CODES else main))
        if self.hint:
            lines.append(f"hint: {_clip(self.hint)}")
        for rspan, note in self.related:
            lines.append(f"{rspan.file}:{rspan.line}:{rspan.column}: note: {_clip(note)}")
            lines.extend(render_span(rspan, text_of(rspan)))
        return "\n".join(lines)

    def to_json(self) -> dict[str, Any]:
        """The diagnostic as plain data: file, line, column, end_line, end_column, code,
        message, hint (plus severity and related, each related with its own position)."""
        s = self.span
        return {
            "file": s.file,
            "line": s.line,
            "column": s.column,
            "end_line": s.end_line,
            "end_column": s.end_column,
            "code": self.code,
            "message": _clip(self.message),
            "hint": _clip(self.hint) if self.hint is not None else None,
            "severity": self.severity,
            "related": [
                {
                    "file": r.file,
                    "line": r.line,
                    "column": r.column,
                    "end_line": r.end_line,
                    "end_column": r.end_column,
                    "message": _clip(note),
                }
                for r, note in self.related
            ],
        }


def render_span(span: Span, source: str | None) -> list[str]:
    """The source line of ``span`` with a gutter and a caret underline; [] without source.

    A span over several lines is underlined to the end of its first line.  Tabs are shown as
    one space each so that the underline stays under the text.
    """
    if source is None:
        return []
    src_lines = _lines(source)
    if not 1 <= span.line <= len(src_lines):
        # a span at the very end of a file that ends with a newline: show an empty line
        if span.line == len(src_lines) + 1:
            src_lines = (*src_lines, "")
        else:
            return []
    line = src_lines[span.line - 1]
    width = len(str(span.line))
    start = max(span.column - 1, 0)
    if span.end_line == span.line:
        end = max(span.end_column - 1, start + 1)
    else:
        end = max(len(line), start + 1)
    # a long line: a window of WINDOW columns around the caret (its start a third of the way
    # in), with an ellipsis where the line was cut
    lo, hi = 0, len(line)
    if len(line) > WINDOW:
        lo = min(max(start - WINDOW // 3, 0), max(len(line) - WINDOW, 0))
        hi = min(lo + WINDOW, len(line))
    end = min(end, max(hi, start + 1))
    # control characters (C0, DEL, C1; a lone surrogate of an undecodable byte) are shown as
    # one replacement character each, so the terminal gets no raw bytes and the caret stays
    # under its column
    text = "".join(" " if ch == "\t" else ("\ufffd" if _unprintable(ch) else ch)
                   for ch in line[lo:hi])
    pre = "\u2026" if lo > 0 else ""
    post = "\u2026" if hi < len(line) else ""
    gutter = " " * width
    caret = " " * (start - lo + len(pre)) + "^" * (end - start)
    return [f" {span.line} | {pre}{text}{post}", f" {gutter} | {caret}"]


@functools.lru_cache(maxsize=4)
def _lines(source: str) -> tuple[str, ...]:
    """The lines of ``source``, split once per source (not once per diagnostic rendered)."""
    return tuple(source.splitlines())


def _clip(text: str, n: int = MAX_TEXT) -> str:
    return text if len(text) <= n else text[:n - 1] + "\u2026"


def _unprintable(ch: str) -> bool:
    o = ord(ch)
    return o < 32 or 127 <= o < 160 or 0xD800 <= o < 0xE000


class ScriptErrors(ScriptError):
    """A script rejected by a stage (parser, evaluator, checker), with all its diagnostics.

    ``str(err)`` renders every diagnostic (with source lines when the source is known).
    """

    def __init__(self, diagnostics: Iterable[Diagnostic], source: str | None = None):
        self.diagnostics: list[Diagnostic] = list(diagnostics)
        if not self.diagnostics:
            raise ValueError("ScriptErrors needs at least one diagnostic")
        self.source = source
        super().__init__(self.render())

    def render(self, source: str | None = None) -> str:
        """All diagnostics, rendered, separated by blank lines."""
        src = source if source is not None else self.source
        return "\n\n".join(d.render(src) for d in self.diagnostics)

    def with_source(self, source: str) -> ScriptErrors:
        """The same errors, rendered against ``source`` (the evaluator does not know it)."""
        return type(self)(self.diagnostics, source)

    def to_json(self) -> list[dict[str, Any]]:
        """Every diagnostic as plain data (see :meth:`Diagnostic.to_json`)."""
        return [d.to_json() for d in self.diagnostics]

    @property
    def first(self) -> Diagnostic:
        """The first diagnostic (in source order of discovery)."""
        return self.diagnostics[0]

    def __reduce__(self) -> tuple[Any, ...]:
        return (type(self), (self.diagnostics, self.source))


def _sorted(diags: Sequence[Diagnostic]) -> list[Diagnostic]:
    """Diagnostics in source order (stable for equal positions)."""
    return sorted(diags, key=lambda d: (d.span.file, d.span.start_pos))
