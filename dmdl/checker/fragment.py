"""A live fragment checked against a script's declarations, located in the text that was typed.

The REPL (:mod:`dmdl.repl`) checks every line typed while the plant runs: a sequence to run
(``pump, balance for 5 s``) or declarations (``atom wait = hold up with lqr() for 1 s``).  The
script is parsed once (:class:`Declarations`); each fragment is parsed on its own, as the file
``<repl>``, and its nodes join the script's in one :class:`~dmdl.parser.ast.Script` that
:func:`~dmdl.checker.check.check_script` checks from where the plant is (``start``, the measured
state, ``live``).  No text is spliced: a diagnostic about the fragment says ``<repl>:1:COL``, with
the column counted in the typed line, and shows that line with its caret; a diagnostic about the
script cites the script's own file and line.

Declarations a fragment adds are kept (when its check passes) as *entries* of the session,
``<repl:1>``, ``<repl:2>``...: the N-th declaration line accepted in the session.  An error that
involves one later (a duplicate name, an atom of it in a chain that breaks) cites that entry and
shows its text.

Positions: the line and column of a fragment's spans (what diagnostics and ``--json`` show) count
in the typed text; ``start_pos``/``end_pos`` index the combined script's ``source`` (the script's
text, then each entry and the fragment, each after a newline), as the checker reads a trigger's
text from it (a guard's description) and tells diagnostics apart by position.
"""

from __future__ import annotations

__all__ = ["FRAGMENT_FILE", "Declarations", "Entry", "FragmentCheck", "check_fragment", "entry_file",
           "is_declaration"]

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar, overload

from numpy.typing import NDArray

from dmdl.checker.check import DECLARATION_KEYWORDS, MAX_REPORTED, CheckResult, check_script
from dmdl.errors import plural
from dmdl.parser import ast, parse
from dmdl.parser.core import _resolve
from dmdl.parser.diagnostics import ScriptErrors

#: the file name of the fragment being checked
FRAGMENT_FILE = "<repl>"

# Parsed before a fragment so that it is a script (a script has a plant; a sequence follows
# ``run``).  The fragment begins a line of its own: its columns are the typed text's, its lines
# one more than the typed text's (newlines carry no meaning in the language).
_DECL_PREFIX = "plant p\n"
_RUN_PREFIX = "plant p run\n"

T = TypeVar("T")


def entry_file(n: int) -> str:
    """The file name of the session's ``n``-th declaration entry (from 1): ``<repl:n>``."""
    return f"<repl:{n}>"


def is_declaration(text: str) -> bool:
    """The fragment declares (``atom``, ``point``, ``orbit``, ``choreography``); else it is a
    sequence to run."""
    words = text.split(None, 1)
    return bool(words) and words[0] in DECLARATION_KEYWORDS


@dataclass(frozen=True)
class Entry:
    """Declarations typed in the session: ``file`` (``<repl:N>``), the text, the nodes."""

    file: str
    text: str
    declarations: tuple[ast.Declaration, ...]


@dataclass(frozen=True)
class Declarations:
    """A script's declarations (parsed once, its ``run`` line dropped) and the entries typed
    since; what :func:`check_fragment` checks a fragment against, and returns extended."""

    base: ast.Script
    entries: tuple[Entry, ...] = ()
    #: the script's text, then each entry's after a newline (what the spans' offsets index)
    source: str = ""

    @classmethod
    def parse(cls, text: str, filename: str) -> Declarations:
        """Parse the script ``text``; raises :class:`ScriptErrors` as :func:`dmdl.parser.parse`."""
        return cls.of_script(parse(text, filename))

    @classmethod
    def of_script(cls, script: ast.Script) -> Declarations:
        base = dataclasses.replace(script, run=None, declarations=tuple(
            d for d in script.declarations if not isinstance(d, ast.RunDecl)))
        return cls(base, (), script.source)

    @property
    def filename(self) -> str:
        return self.base.filename

    @property
    def script(self) -> ast.Script:
        """The script's declarations and the entries', as one script (no ``run`` line)."""
        return _combine(self.base, [d for e in self.entries for d in e.declarations], self.source)

    @property
    def sources(self) -> dict[str, str]:
        """The text of each file a span may name: the script's, each entry's."""
        out = {self.base.filename: self.base.source}
        out.update((e.file, e.text) for e in self.entries)
        return out

    def with_entry(self, text: str, declarations: Sequence[ast.Declaration]) -> Declarations:
        """These declarations (checked, in the file ``<repl>``) kept as the next entry."""
        file = entry_file(len(self.entries) + 1)
        moved = tuple(_map_spans(d, lambda s: dataclasses.replace(s, file=file)) for d in declarations)
        return dataclasses.replace(self, entries=(*self.entries, Entry(file, text, moved)),
                                   source=f"{self.source}\n{text}")


@dataclass
class FragmentCheck(CheckResult):
    """A :class:`CheckResult` whose diagnostics name several files (the fragment, the script,
    earlier entries): each is rendered with the text of the file its span names."""

    sources: dict[str, str] = field(default_factory=dict)

    @classmethod
    def of(cls, result: CheckResult, sources: dict[str, str]) -> FragmentCheck:
        kept = {f.name: getattr(result, f.name) for f in dataclasses.fields(CheckResult) if f.init}
        return cls(**kept, sources=sources)

    def render(self) -> str:
        """The first :data:`MAX_REPORTED` diagnostics, each with its own file's line, then a
        line counting the rest."""
        out = "\n".join(d.render(self.sources.get(d.span.file), sources=self.sources)
                        for d in self.diagnostics[:MAX_REPORTED])
        if self.not_shown:
            out += f"\n... and {plural(self.not_shown, 'more diagnostic')} not shown"
        return out


@overload
def check_fragment(base: Declarations, fragment: str, *, at: str | None, x: NDArray | None = None,
                   filename: str = ...) -> tuple[CheckResult, Declarations]: ...


@overload
def check_fragment(base: str, fragment: str, *, at: str | None, x: NDArray | None = None,
                   filename: str = ...) -> tuple[CheckResult, Declarations | str]: ...


def check_fragment(base: str | Declarations, fragment: str, *, at: str | None, x: NDArray | None = None,
                   filename: str = "<script>") -> tuple[CheckResult, Declarations | str]:
    """Check a live fragment in the context of a script's declarations.

    ``base`` is the script's text (parsed as ``filename``; its ``run`` line is dropped) or the
    :class:`Declarations` a previous call returned.  ``fragment`` is declarations
    (``atom pump = ...``) or a sequence to run (``pump, balance``), checked as a ``run`` line
    from point ``at`` (None: the plant's declared start) and state ``x``, in live mode (the run
    may end on an open-ended hold).  Returns the result (a :class:`FragmentCheck`: diagnostics in
    the fragment cite ``<repl>:LINE:COL`` of the typed text) and the declarations for the next
    fragment: with the fragment's declarations as a new entry when its check passed.  A ``base``
    text that does not parse gives its parse errors and itself back.
    """
    if isinstance(base, str):
        try:
            decls = Declarations.parse(base, filename)
        except ScriptErrors as exc:
            return CheckResult(False, list(exc.diagnostics), exc.source or base, filename), base
    else:
        decls = base
    text = fragment.rstrip("\r\n")
    offset = len(decls.source) + 1
    sources = {**decls.sources, FRAGMENT_FILE: text}
    try:
        typed = _parse_typed(text, offset)
    except ScriptErrors as exc:
        return FragmentCheck(False, exc.diagnostics, text, FRAGMENT_FILE, sources=sources), decls
    script = _combine(decls.base, [*(d for e in decls.entries for d in e.declarations), *typed],
                      f"{decls.source}\n{text}")
    result = FragmentCheck.of(check_script(script, start=at, x0_override=x, live=True), sources)
    kept = [d for d in typed if not isinstance(d, ast.RunDecl)]
    return result, (decls.with_entry(text, kept) if result.ok and kept else decls)


def _parse_typed(text: str, offset: int) -> list[ast.Declaration]:
    """The fragment's declarations (a sequence as a ``run`` line), their spans in ``<repl>``
    (lines and columns of ``text``; offsets from ``offset``); :class:`ScriptErrors` as the
    parser's, located the same way."""
    words = text.split(None, 1)
    own_run = bool(words) and words[0] == "run"  # `run pump` typed as in a script: as `pump`
    prefix = _DECL_PREFIX if is_declaration(text) or own_run else _RUN_PREFIX
    cut = len(prefix)

    def move(s: ast.Span) -> ast.Span:
        if s.start_pos < cut:  # in the prefix (the `run` of a sequence): the fragment's start
            line, col, pos = 1, 1, offset
        else:
            line, col, pos = s.line - 1, s.column, s.start_pos - cut + offset
        if s.end_pos <= cut:
            return ast.Span(FRAGMENT_FILE, line, col, line, col + 1, pos, pos)
        return ast.Span(FRAGMENT_FILE, line, col, s.end_line - 1, s.end_column, pos, s.end_pos - cut + offset)

    try:
        script = parse(prefix + text, FRAGMENT_FILE)
    except ScriptErrors as exc:
        diags = [dataclasses.replace(d, span=move(d.span),
                                     related=tuple((move(r), note) for r, note in d.related if r.start_pos >= cut))
                 for d in exc.diagnostics]
        raise ScriptErrors(diags, text) from None
    return [_map_spans(d, move) for d in script.declarations if not isinstance(d, ast.PlantDecl)]


def _combine(base: ast.Script, extra: Sequence[ast.Declaration], source: str) -> ast.Script:
    """``base``'s declarations and then ``extra``'s as one script (the plant is ``base``'s), a
    sequence's use of a choreography told from an atom's across all of them (as the parser does
    within one text)."""
    decls: list[Any] = [*base.declarations, *extra]
    names = {d.name.id for d in decls if isinstance(d, ast.ChoreographyDecl)}
    if names:
        decls = [dataclasses.replace(d, items=_resolve(d.items, names))
                 if isinstance(d, (ast.ChoreographyDecl, ast.RunDecl)) else d for d in decls]
    runs = [d for d in decls if isinstance(d, ast.RunDecl)]
    return ast.Script(
        plant=base.plant,
        points=tuple(d for d in decls if isinstance(d, ast.PointDecl)),
        orbits=tuple(d for d in decls if isinstance(d, ast.OrbitDecl)),
        atoms=tuple(d for d in decls if isinstance(d, (ast.HoldAtom, ast.MoveAtom, ast.TurnAtom,
                                                        ast.CircleAtom, ast.AffineAtom))),
        choreographies=tuple(d for d in decls if isinstance(d, ast.ChoreographyDecl)),
        run=runs[-1] if runs else None,
        declarations=tuple(decls),
        source=source,
        filename=base.filename,
    )


def _map_spans(node: T, fn: Callable[[ast.Span], ast.Span]) -> T:
    """``node`` (a syntax node, a tuple of them, a plain value) with ``fn`` applied to every span."""
    if isinstance(node, ast.Span):
        return fn(node)  # type: ignore[return-value]
    if isinstance(node, tuple):
        return tuple(_map_spans(x, fn) for x in node)  # type: ignore[return-value]
    if dataclasses.is_dataclass(node) and not isinstance(node, type):
        return dataclasses.replace(node, **{f.name: _map_spans(getattr(node, f.name), fn)  # type: ignore[misc]
                                            for f in dataclasses.fields(node)})
    return node
