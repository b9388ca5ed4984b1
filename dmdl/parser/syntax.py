"""Syntax errors as friendly diagnostics.

Lark reports "unexpected token X, expected one of ...".  Common mistakes deserve better, and
Lark's ``match_examples`` maps a failure to the known bad input it resembles (same parser state,
preferably the same offending token): :data:`SYNTAX_EXAMPLES` is that table, each entry with its
code, message, hint and examples (every example is a test in tests/test_syntax_errors.py).
Failures the table does not know go through general rules (an unclosed bracket, a misspelled
keyword, an unknown unit, ``=`` where a comparison belongs) before the plain "unexpected".
"""

from __future__ import annotations

__all__ = ["SyntaxExample", "SYNTAX_EXAMPLES", "syntax_diagnostic", "character_diagnostic", "span_at"]

import bisect
import re
import unicodedata
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, cast

from dmdl.errors import did_you_mean
from dmdl.parser.ast import Span
from dmdl.parser.diagnostics import Diagnostic
from dmdl.parser.units import UNITS

if TYPE_CHECKING:  # lark is imported only when a script has a syntax error
    from lark.exceptions import UnexpectedInput, UnexpectedToken

DECLARATIONS = ("plant", "point", "orbit", "atom", "choreography", "run")
PLANT_CLAUSES = ("input", "rate", "start")


@dataclass(frozen=True)
class SyntaxExample:
    """One entry of the table of known bad inputs.

    ``tokens`` restricts the entry to offending tokens of these types (None: any token in the
    example's parser state); ``at="previous"`` places the diagnostic on the token before the
    offending one (the dangling ``for``, the trailing comma) rather than on what came next.
    """

    code: str
    message: str
    hint: str | None
    examples: tuple[str, ...]
    tokens: frozenset[str] | None = None
    at: Literal["token", "previous"] = "token"


_P = "plant p\n"  # the examples follow a plant, as real scripts do (the parser state depends on it)
_A = _P + "atom a = hold p with c "


def _ex(code: str, message: str, hint: str | None, *examples: str, tokens: tuple[str, ...] | None = None,
        at: Literal["token", "previous"] = "token") -> SyntaxExample:
    return SyntaxExample(code, message, hint, examples, frozenset(tokens) if tokens else None, at)


#: The table of known bad inputs (order matters: the first entry of a parser state wins when the
#: offending token matches no example exactly).
SYNTAX_EXAMPLES: tuple[SyntaxExample, ...] = (
    _ex("hold-arrow", "a hold stays at one point; `->` belongs to a move",
        "write `move down -> up with C` to go from one point to another",
        _P + "atom a = hold down -> up with lqr", tokens=("ARROW",)),
    _ex("missing-with", "expected `with` and a controller after the atom's point",
        "an atom names its controller after `with`: `hold down with lqr(Q = diag(1, 1, 10, 1))`",
        _P + "atom a = hold down lqr",
        _P + "atom a = move down -> up swingup",
        _P + "atom a = circle spin circling",
        _P + "atom a = turn 1 at down dumbbell"),
    _ex("missing-arrow", "expected `->` between the two points of a move",
        "write `move P -> Q with C`, e.g. `move down -> up with swingup(h = 80 ms)`",
        _P + "atom a = move down up with c",
        _P + "atom a = move down to up with c"),
    _ex("missing-controller", "expected a controller after `with`",
        "name a controller with its parameters: `with lqr(Q = diag(1, 1, 10, 1), R = 1)`",
        _P + "atom a = hold down with for 2 s",
        _P + "atom a = hold down with until after 1 s",
        _P + "atom a = hold down with\n"),
    _ex("unknown-atom-kind", "expected an atom kind: `hold`, `move`, `turn`, `circle` or `affine(...)`",
        "e.g. `atom settle = hold down with lqr(...) for 2 s`",
        _P + "atom a = stay down with lqr",
        _P + "atom a = down with lqr"),
    _ex("turn-missing-at", "expected `at` and the point a turn starts from",
        "write `turn 2 times at down with dumbbell(w = 20)`",
        _P + "atom t = turn 2 down with dumbbell(w = 20)",
        _P + "atom t = turn 2 times down with dumbbell(w = 20)"),
    _ex("compare-equals", "`=` declares; to compare, write `==`",
        "write e.g. `theta2 == 0`, or use a crossing: `theta2 crosses 0 upward`",
        _A + "until theta2 = 0",
        _A + "until energy >= 1 and theta2 = 0", tokens=("EQUAL",)),
    _ex("for-without-duration", "`for` needs a duration", "write e.g. `for 2 s` or `for 500 ms`",
        _A + "for\natom b = hold p with c",
        _A + "for until after 1 s",
        _A + "for\n", at="previous"),
    _ex("until-without-trigger", "`until` needs a trigger",
        "e.g. `until after 2 s`, `until theta2 crosses pi upward`, `until in roa(balance)`",
        _A + "until\natom b = hold p with c",
        _A + "until for 2 s",
        _A + "until\n", at="previous"),
    _ex("two-durations", "an atom has at most one `for`", "keep one duration",
        _A + "for 2 s for 3 s", _A + "until after 1 s for 2 s for 3 s", tokens=("FOR",)),
    _ex("two-untils", "an atom has at most one `until`", "combine the triggers: `until A or B`",
        _A + "until after 1 s until theta2 > 1", _A + "for 1 s until after 1 s until theta2 > 1",
        tokens=("UNTIL",)),
    _ex("trailing-comma", "a sequence does not end with a comma",
        "remove the trailing `,` or add the next item",
        _P + "run a, b,\n",
        _P + "run a, b,\natom c = hold p with q",
        _P + "choreography c = a, b,\nrun c",
        _P + "run repeat 2 (a, b,)", at="previous"),
    _ex("empty-run", "`run` needs a sequence of atoms", "write e.g. `run settle, pump, balance for 10 s`",
        _P + "run\n", _P + "run\natom a = hold p with c", _P + "run for 2 s", at="previous"),
    _ex("missing-comma", "expected `,` between the items of a sequence",
        "separate the items with commas: `run a, b, c`",
        _P + "run a b", _P + "run a for 2 s b", _P + "choreography c = a b", tokens=("NAME",)),
    _ex("missing-comma-parameters", "expected `,` between parameters",
        "separate parameters with commas: `lqr(Q = diag(1, 1, 10, 1), R = 1)`",
        _P + "atom a = hold p with lqr(Q = 1 R = 2)", tokens=("NAME",)),
    _ex("missing-equals", "expected `=` after the name being declared",
        "write `point NAME = {...}`, `atom NAME = ...`, `orbit NAME = ...`, `choreography NAME = ...`",
        _P + "point up {theta2: 0}",
        _P + "atom a hold p with c",
        _P + "orbit o circling(gamma = 2)",
        _P + "choreography c a, b"),
    _ex("bare-atom", "an atom is declared with a name", "write `atom NAME = hold ...`",
        _P + "hold p with c", _P + "move a -> b with c", _P + "point q = {}\nhold p with c",
        tokens=("HOLD", "MOVE", "TURN", "CIRCLE")),
    _ex("misplaced-plant-clause", "`input`, `rate` and `start` belong to the plant declaration",
        "put them right after the `plant ...` line",
        _P + "point q = {}\nrate 60 Hz", _P + "point q = {}\nstart at q", _P + "point q = {}\ninput |u| <= 1",
        tokens=("INPUT", "RATE", "START")),
    _ex("input-bound", "an input bound is written `|u| <= bound`", "write e.g. `input |u| <= 20 rad/s^2`",
        _P + "input u <= 20", _P + "input |u| < 20", _P + "input |u| = 20", _P + "input |u| 20"),
    _ex("start-at", "expected `at` after `start`", "write `start at down` or `start at {theta2: pi - 0.05}`",
        _P + "start down", _P + "start {theta2: 1}"),
    _ex("rate-empty", "`rate` needs a frequency", "write e.g. `rate 60 Hz`",
        _P + "rate\npoint p = {}", _P + "rate\n", at="previous"),
    _ex("repeat-count", "expected the number of repetitions after `repeat`", "write e.g. `repeat 3 (a, b)`",
        _P + "run repeat (a, b)", _P + "run repeat n (a, b)"),
    _ex("crossing-direction", "a crossing direction is `upward` or `downward`",
        "write `theta2 crosses pi upward`, or leave the direction out for either",
        _A + "until theta2 crosses pi up", _A + "until theta2 crosses pi increasing", tokens=("NAME",)),
    _ex("near-within", "expected `within` and a radius after the point", "write `near up within 0.1`",
        _A + "until near up 0.1", _A + "until near up < 0.1"),
    _ex("roa-call", "expected `roa(ATOM)` after `in`", "write `in roa(balance)`",
        _A + "until in roa balance", _A + "until in balance"),
    _ex("python-power", "`**` is not an operator; powers are written `^`", "write e.g. `2^3`",
        _P + "point p = {x: 2 ** 3}", tokens=("STAR",)),
    _ex("python-or", "`||` is not an operator; write `or`", "write e.g. `until theta2 > 1 or after 5 s`",
        _A + "until theta2 > 1 || after 2 s", tokens=("VBAR",)),
)


# ---------------------------------------------------------------- locating


def _line_starts(text: str) -> list[int]:
    starts = [0]
    find = text.find
    i = find("\n")
    while i != -1:
        starts.append(i + 1)
        i = find("\n", i + 1)
    return starts


def span_at(text: str, file: str, start: int, end: int) -> Span:
    """The span of ``text[start:end]`` (0-based offsets), lines and columns from 1."""
    starts = _line_starts(text)
    li = bisect.bisect_right(starts, start) - 1
    le = bisect.bisect_right(starts, max(end - 1, start)) - 1
    col = start - starts[li] + 1
    end_col = end - starts[le] + 1 if end > start else col + 1
    return Span(file, li + 1, col, le + 1, end_col, start, max(end, start))


_WORD = re.compile(r"[A-Za-z0-9_.]")


def _previous_token(text: str, pos: int) -> tuple[int, int] | None:
    """Offsets (start, end) of the token ending last before ``pos``, skipping blanks and comments.

    The language has no strings, so a ``#`` always starts a comment.
    """
    i = pos
    while i > 0:
        line_start = text.rfind("\n", 0, i) + 1
        segment = text[line_start:i]
        hash_at = segment.find("#")
        if hash_at != -1:
            segment = segment[:hash_at]
        stripped = segment.rstrip()
        if stripped:
            end = line_start + len(stripped)
            start = end - 1
            if _WORD.match(text[start]):
                while start > line_start and _WORD.match(text[start - 1]):
                    start -= 1
            elif text[start - 1 : end] in ("->", "<=", ">=", "==", "!=") and start > line_start:
                start -= 1
            return start, end
        i = line_start - 1 if line_start > 0 else 0
        if line_start == 0:
            break
    return None


def _end_of_input(text: str, file: str) -> Span:
    prev = _previous_token(text, len(text))
    if prev is None:
        return span_at(text, file, 0, 0)
    end = prev[1]
    return span_at(text, file, end, end)


# ---------------------------------------------------------------- describing tokens

_TERMINAL_WORDS: dict[str, str] = {
    "NAME": "a name",
    "NUMBER": "a number",
    "UNIT": "a unit",
    "$END": "the end of the file",
    "LPAR": "`(`",
    "RPAR": "`)`",
    "LSQB": "`[`",
    "RSQB": "`]`",
    "LBRACE": "`{`",
    "RBRACE": "`}`",
    "COMMA": "`,`",
    "COLON": "`:`",
    "EQUAL": "`=`",
    "ARROW": "`->`",
    "LE": "`<=`",
    "GE": "`>=`",
    "LT": "`<`",
    "GT": "`>`",
    "EQEQ": "`==`",
    "NE": "`!=`",
    "PLUS": "`+`",
    "MINUS": "`-`",
    "STAR": "`*`",
    "SLASH": "`/`",
    "CARET": "`^`",
    "VBAR": "`|`",
}


def _describe_terminal(name: str) -> str:
    if name in _TERMINAL_WORDS:
        return _TERMINAL_WORDS[name]
    return f"`{name.lower()}`"


def _describe_expected(expected: set[str]) -> str:
    names = sorted({_describe_terminal(t) for t in expected if t not in ("WS", "COMMENT")})
    # words first, then punctuation
    names.sort(key=lambda s: (not s[0].isalpha() and s[1:2].isalpha(), s))
    if len(names) > 10:
        names = names[:10] + ["..."]
    return ", ".join(names)


def _keywords_in(expected: set[str]) -> list[str]:
    return [t.lower() for t in expected if t.isalpha() and t.isupper() and t not in _TERMINAL_WORDS]


# ---------------------------------------------------------------- the diagnostic


def character_diagnostic(text: str, file: str, pos: int) -> Diagnostic:
    """An unexpected character at ``pos``: non-ASCII letters, stray punctuation, control bytes."""
    ch = text[pos]
    span = span_at(text, file, pos, pos + 1)
    code = f"U+{ord(ch):04X}"
    hint = _CHAR_HINTS.get(ch)
    if ord(ch) < 32 or 127 <= ord(ch) < 160:  # C0, DEL, C1: named by code point, never echoed
        msg = f"unexpected control character {code}"
        hint = hint or "remove it (is this a text file?)"
    elif ord(ch) > 127:
        uname = unicodedata.name(ch, "unnamed character")
        msg = f"unexpected character `{ch}` ({code} {uname})"
        if hint is None:
            hint = ("names are ASCII letters, digits and `_`; operators are ASCII"
                    if ch.isalpha() else "use ASCII characters only")
    else:
        msg = f"unexpected character `{ch}`"
    return Diagnostic("unexpected-character", msg, span, hint)


_CHAR_HINTS: dict[str, str] = {
    ";": "declarations need no terminator; separate sequence items with `,`",
    "&": "write `and`",
    "!": "write `not` (or `!=` for not equal)",
    '"': "the language has no strings",
    "'": "the language has no strings",
    "@": "matrix products are written `*`",
    "%": "there is no `%`",
    "\u03b8": "write `theta`",
    "\u03c0": "write `pi`",
    "\u00b0": "write `deg` after the number: `5 deg`",
    "\u2192": "write `->`",
    "\u2264": "write `<=`",
    "\u2265": "write `>=`",
    "\u2260": "write `!=`",
    "\u00d7": "write `*`",
    "\u2212": "write `-` (ASCII minus)",
    "\u00a0": "a no-break space: use a plain space",
    "\u201c": "the language has no strings",
    "\u201d": "the language has no strings",
    "\u03c9": "write `w` or `omega`",
    "\u03b3": "write `gamma`",
    "\u03b4": "write `delta`",
}

_UNIT_ALIASES = {
    "sec": "s", "secs": "s", "second": "s", "seconds": "s", "msec": "ms", "millisecond": "ms",
    "milliseconds": "ms", "hz": "Hz", "hertz": "Hz", "degree": "deg", "degrees": "deg", "degs": "deg",
    "radian": "rad", "radians": "rad", "rads": "rad",
}

_OPENERS = {"(": ")", "[": "]", "{": "}"}
_CLOSERS = {")": "(", "]": "[", "}": "{"}
_CLOSE_TERMINAL = {")": "RPAR", "]": "RSQB", "}": "RBRACE"}
_BRACKETS = re.compile(r"#[^\n]*|[()\[\]{}]")


def _bracket_diagnostic(text: str, file: str, pos: int, tok: Any, expected: set[str]) -> Diagnostic | None:
    """An unclosed or unmatched bracket before the failure, when it explains it."""
    stack: list[tuple[str, int]] = []
    for m in _BRACKETS.finditer(text, 0, pos):
        ch = m.group()
        if ch[0] == "#":
            continue
        if ch in _OPENERS:
            stack.append((ch, m.start()))
        elif stack and stack[-1][0] == _CLOSERS[ch]:
            stack.pop()
    tok_text = str(tok)
    if tok_text in _CLOSERS and (not stack or stack[-1][0] != _CLOSERS[tok_text]):
        span = span_at(text, file, pos, pos + 1)
        related: tuple[tuple[Span, str], ...] = ()
        if stack:
            opener, at = stack[-1]
            related = ((span_at(text, file, at, at + 1), f"`{opener}` opened here"),)
            return Diagnostic("unmatched-bracket", f"`{tok_text}` does not match the open `{opener}`",
                              span, f"close it with `{_OPENERS[opener]}`", related)
        return Diagnostic("unmatched-bracket", f"`{tok_text}` closes nothing", span, "remove it")
    if stack:
        opener, at = stack[-1]
        closer = _OPENERS[opener]
        if _CLOSE_TERMINAL[closer] in expected:
            where = (_end_of_input(text, file) if getattr(tok, "type", "") == "$END"
                     else span_at(text, file, pos, pos + max(len(tok_text), 1)))
            return Diagnostic(
                "unclosed-bracket", f"`{opener}` is not closed: expected `{closer}` before "
                f"{_describe_terminal(getattr(tok, 'type', '$END'))}",
                where, f"add `{closer}`",
                ((span_at(text, file, at, at + 1), f"`{opener}` opened here"),))
    return None


def syntax_diagnostic(err: UnexpectedInput, text: str, file: str,
                      parse_fn: Callable[[str], Any]) -> Diagnostic:
    """The diagnostic for a Lark failure on ``text``; ``parse_fn`` parses an example (the same
    parser, for ``match_examples``)."""
    from lark.exceptions import UnexpectedCharacters, UnexpectedToken

    if isinstance(err, UnexpectedCharacters):
        # lark declares pos_in_stream None on the base class; the lexer's error always sets it
        return character_diagnostic(text, file, cast(int, err.pos_in_stream))
    if not isinstance(err, UnexpectedToken):  # (Lark's LALR raises no other kind; be safe)
        pos = getattr(err, "pos_in_stream", None) or 0
        return Diagnostic("syntax", "the script cannot be parsed here", span_at(text, file, pos, pos + 1))
    tok = err.token
    is_end = tok.type == "$END"
    pos = len(text) if is_end else tok.start_pos
    token_span = _end_of_input(text, file) if is_end else span_at(text, file, tok.start_pos, tok.end_pos)
    try:
        expected = set(err.accepts or err.expected)
    except Exception:  # noqa: BLE001  (accepts replays the parser; never let it mask the error)
        expected = set(err.expected)
    got = "the end of the file" if is_end else f"`{tok}`"

    # 1. the table of known bad inputs
    entry = _match_table(err, parse_fn)
    if entry is not None:
        span = token_span
        if entry.at == "previous":
            prev = _previous_token(text, pos)
            if prev is not None:
                span = span_at(text, file, *prev)
        hint = entry.hint
        if tok.type == "NAME":
            guess = did_you_mean(str(tok), _keywords_in(expected))
            if guess:
                hint = f"did you mean `{guess}`?" + (f" ({hint})" if hint else "")
        prev_word = _previous_token(text, pos)
        if entry.code == "unknown-atom-kind" and prev_word is not None:
            guess = did_you_mean(text[prev_word[0]:prev_word[1]], ("hold", "move", "turn", "circle", "affine"))
            if guess:
                hint = f"did you mean `{guess}`?"
        return Diagnostic(entry.code, f"{entry.message} (got {got})", span, hint)

    # 2. general rules
    if tok.type == "NAME":
        word = str(tok)
        keywords = _keywords_in(expected)
        prev = _previous_token(text, pos)
        prev_text = text[prev[0]:prev[1]] if prev else ""
        if re.fullmatch(r"[0-9.]+(?:[eE][+-]?[0-9]+)?", prev_text) and "UNIT" in expected:
            guess = _UNIT_ALIASES.get(word.lower()) or did_you_mean(word, UNITS)
            return Diagnostic("unknown-unit", f"unknown unit `{word}`", token_span,
                              f"did you mean `{guess}`?" if guess else
                              f"units are {', '.join(UNITS)} (and rad/s, rad/s^2); "
                              "write the unit right after the number")
        guess = did_you_mean(word, keywords)
        if guess:
            return Diagnostic("misspelled-keyword", f"unexpected `{word}`; did you mean `{guess}`?",
                              token_span, f"expected {_describe_expected(expected)}")
        if {"ATOM", "POINT", "RUN"} <= expected:
            guess = did_you_mean(word, DECLARATIONS)
            return Diagnostic("unknown-declaration",
                              f"expected a declaration (plant, point, orbit, atom, choreography or run), got `{word}`",
                              token_span, f"did you mean `{guess}`?" if guess else None)
    if tok.type == "EQUAL" and expected & {"LE", "GE", "LT", "GT", "EQEQ"}:
        return Diagnostic("compare-equals", f"`=` declares; to compare, write `==` (got {got})", token_span,
                          "write e.g. `theta2 == 0`")
    if tok.type in ("INPUT", "RATE", "START") and {"ATOM", "POINT"} <= expected:
        return Diagnostic("misplaced-plant-clause",
                          f"`{tok}` belongs to the plant declaration", token_span,
                          "put `input`, `rate` and `start` right after the `plant ...` line")
    bracket = _bracket_diagnostic(text, file, pos, tok, expected)
    if bracket is not None:
        return bracket
    if is_end:
        return Diagnostic("unexpected-end", "the file ends in the middle of a declaration", token_span,
                          f"expected {_describe_expected(expected)}")
    return Diagnostic("unexpected-token", f"unexpected {got}", token_span,
                      f"expected {_describe_expected(expected)}")


def _match_table(err: UnexpectedToken, parse_fn: Callable[[str], Any]) -> SyntaxExample | None:
    table = {e.code + "#" + str(i): e for i, e in enumerate(SYNTAX_EXAMPLES)}
    try:
        label = err.match_examples(parse_fn, {k: e.examples for k, e in table.items()},
                                   token_type_match_fallback=True)
    except Exception:  # noqa: BLE001  (a failure to match is not the user's error)
        return None
    if label is None:
        return None
    entry = table[label]
    if entry.tokens is not None and err.token.type not in entry.tokens:
        return None
    return entry
