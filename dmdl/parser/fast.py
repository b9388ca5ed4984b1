"""The fast path: one-regex lexer and a tight LALR loop over Lark's own tables and callbacks.

Lark's general machinery (a contextual lexer that counts lines per token, a parser state object
fed one token at a time) costs most of the time of a long script.  For valid input this module
does the same work faster: the lexer is one compiled regular expression that yields the very
token types of grammar/dmdl.lark, and the loop below drives Lark's LALR(1) parse table
(``IntParseTable``), calling the callbacks Lark built for the grammar (so ``?rule`` inlining and
the AST builder behave exactly as with ``Lark.parse``).

On any failure :class:`FastPathError` is raised and the caller parses again with ``Lark.parse``,
whose exception (with its parser state) feeds ``match_examples`` and the friendly diagnostics.
The two lexers agree by construction: keywords are the grammar's reserved words, ``UNIT`` is
recognised only right after a ``NUMBER`` (the only place the grammar allows it), and every
other token is context free.  tests/test_parser.py compares both paths on every example script.
"""

from __future__ import annotations

__all__ = ["FastPathError", "TABLE_FORMAT", "compile_table", "fast_parse", "table_data", "table_from_data"]

import re
from typing import TYPE_CHECKING, Any

from dmdl.parser.loader import KEYWORDS
from dmdl.parser.transform import Tok

if TYPE_CHECKING:
    from lark import Lark

#: The version of :func:`table_data`'s layout: a table cached on disk in another layout is
#: rebuilt (:func:`dmdl.parser.loader.get_fast_table`).
TABLE_FORMAT = 1


class FastPathError(Exception):
    """The fast path could not parse the text; the caller falls back to ``Lark.parse``."""


_PUNCT = {
    "->": "ARROW", "<=": "LE", ">=": "GE", "==": "EQEQ", "!=": "NE", "<": "LT", ">": "GT",
    "+": "PLUS", "-": "MINUS", "*": "STAR", "/": "SLASH", "^": "CARET", "|": "VBAR",
    "(": "LPAR", ")": "RPAR", "[": "LSQB", "]": "RSQB", "{": "LBRACE", "}": "RBRACE",
    ",": "COMMA", ":": "COLON", "=": "EQUAL",
}
_KEYWORD_TYPES = {k: k.upper() for k in KEYWORDS}

# Same patterns as the terminals of grammar/dmdl.lark.
_NUMBER = r"(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?"
_UNIT = r"(?:ms|s|Hz|rad|deg)(?:/(?:ms|s)(?:\^[0-9]+)?|\^-?[0-9]+)?(?![A-Za-z0-9_])"
# One match per token: leading blanks (not newlines) are absorbed into the token's match.
_TOKEN_RE = re.compile(
    r"[ \t\f\r]*(?:"
    r"(?P<nl>\n[ \t\f\r\n]*)"
    r"|(?P<comment>#[^\n]*)"
    rf"|(?P<num>{_NUMBER})"
    r"|(?P<word>[A-Za-z_][A-Za-z0-9_]*)"
    r"|(?P<op>->|<=|>=|==|!=|[-<>+*/^|()\[\]{},:=])"
    r"|(?P<end>$)"
    r")"
)
_UNIT_RE = re.compile(r"[ \t\f\r\n]*(" + _UNIT + ")")


def _tokens(text: str) -> list[Tok]:
    out: list[Tok] = []
    append = out.append
    match = _TOKEN_RE.match
    unit_match = _UNIT_RE.match
    keyword = _KEYWORD_TYPES.get
    punct = _PUNCT
    pos = 0
    n = len(text)
    line = 1
    line_start = 0  # offset of the current line's first character
    while pos < n:
        m = match(text, pos)
        if m is None:
            raise FastPathError(pos)
        kind = m.lastgroup
        assert kind is not None  # every alternative of _TOKEN_RE is a named group
        if kind == "nl":
            start, end = m.span(kind)
            line += text.count("\n", start, end)
            line_start = text.rfind("\n", start, end) + 1
            pos = end
            continue
        if kind == "comment" or kind == "end":
            pos = m.end()
            if kind == "end":
                break
            continue
        start, end = m.span(kind)
        value = text[start:end]
        col = start - line_start + 1
        if kind == "word":
            append(Tok(keyword(value, "NAME"), value, line, col, line, col + end - start, start, end))
        elif kind == "num":
            append(Tok("NUMBER", value, line, col, line, col + end - start, start, end))
            u = unit_match(text, end)
            if u is not None:
                # blanks between number and unit may hold newlines: keep the line count right
                ustart = u.start(1)
                nl = text.count("\n", end, ustart)
                if nl:
                    line += nl
                    line_start = text.rfind("\n", end, ustart) + 1
                uend = u.end(1)
                ucol = ustart - line_start + 1
                append(Tok("UNIT", u.group(1), line, ucol, line, ucol + uend - ustart, ustart, uend))
                end = uend
        else:
            append(Tok(punct[value], value, line, col, line, col + end - start, start, end))
        pos = end
    return out


class _Splice(list):  # type: ignore[type-arg]
    """The children of an inlined ``_rule`` (Lark's ``decl*`` helpers), spliced into the parent."""

    __slots__ = ()


def _reducer(rule: list[Any], builder: Any) -> Any:
    """The reduction for one rule (``[name, origin, expansion, expand1]`` of :func:`table_data`):
    splice ``_rule`` children, inline ``?rule`` single children, then call the builder's method:
    what Lark's ParseTreeBuilder does for this grammar (keep_all_tokens, no placeholders)."""
    name, origin, expansion, expand1 = rule
    splice = [i for i, (is_term, sym) in enumerate(expansion) if not is_term and sym.startswith("_")]
    expand1 = bool(expand1)
    inline = origin.startswith("_")
    method = None if inline else getattr(builder, name, None)
    if method is None and not inline:
        if not expand1:
            raise TypeError(f"the AST builder has no method for rule {name!r}")

        def method(children: list[Any]) -> Any:  # a `?rule` never reduced with several children
            raise FastPathError(name)

    if splice:
        def flatten(children: list[Any]) -> list[Any]:
            first = children[0]
            if type(first) is _Splice and len(children) >= 1 and 0 in splice:
                # left recursion (`decl*`): grow the first list in place, as Lark does
                out = first
                rest = children[1:]
            else:
                out = _Splice()
                rest = children
            for x in rest:
                if type(x) is _Splice:
                    out.extend(x)
                else:
                    out.append(x)
            return out
    else:
        flatten = None  # type: ignore[assignment]

    if inline:
        if flatten is not None:
            return flatten
        return lambda children: _Splice(children)
    assert method is not None  # not inline: the builder's method, or the `?rule` stand-in above
    if flatten is not None:
        if expand1:
            def reduce_(children: list[Any]) -> Any:
                c = flatten(children)
                return c[0] if len(c) == 1 else method(list(c))
        else:
            def reduce_(children: list[Any]) -> Any:
                return method(list(flatten(children)))
        return reduce_
    if expand1:
        return lambda children: children[0] if len(children) == 1 else method(children)
    return method


def table_data(parser: Lark) -> dict[str, Any]:
    """Lark's LALR table as plain data (JSON): what :func:`table_from_data` needs, without Lark.

    ``rules`` holds each reduced rule as ``[name, origin, [[is_term, symbol], ...], expand1]``
    (``name``: the alias, else the origin, as the callbacks are named); ``states`` maps each
    state to ``{terminal: [shift, arg]}``, ``arg`` the next state of a shift or the index of the
    rule a reduce reduces."""
    from lark.parsers.lalr_analysis import Shift

    core = parser.parser.parser.parser  # ParsingFrontend -> LALR_Parser -> _Parser
    table = core.parse_table
    index: dict[Any, int] = {}
    rules: list[list[Any]] = []
    states: dict[str, dict[str, list[Any]]] = {}
    for st, actions in table.states.items():
        row: dict[str, list[Any]] = {}
        for term, (action, arg) in actions.items():
            if action is Shift:
                row[term] = [True, arg]
                continue
            i = index.get(arg)
            if i is None:
                i = index[arg] = len(rules)
                rules.append([arg.alias or arg.origin.name, arg.origin.name,
                              [[sym.is_term, sym.name] for sym in arg.expansion], bool(arg.options.expand1)])
            row[term] = [False, i]
        states[str(st)] = row
    return {"format": TABLE_FORMAT, "rules": rules, "states": states,
            "start": table.start_states["start"], "end": table.end_states["start"]}


def table_from_data(data: dict[str, Any], builder: Any) -> tuple[dict[int, dict[str, tuple[bool, Any]]], int, int]:
    """The table :func:`fast_parse` drives, every reduce action resolved to (size, reducer,
    goto-symbol), from :func:`table_data`'s plain data and the AST builder."""
    rules = data["rules"]
    reducers: dict[int, tuple[int, Any, str]] = {}
    states: dict[int, dict[str, tuple[bool, Any]]] = {}
    for st, actions in data["states"].items():
        row: dict[str, tuple[bool, Any]] = {}
        for term, (shift, arg) in actions.items():
            if shift:
                row[term] = (True, int(arg))
                continue
            r = reducers.get(arg)
            if r is None:
                rule = rules[arg]
                expansion = rule[2]
                size = len(expansion)
                # a `?rule: other` reduction with one symbol leaves the value as it is
                unit = size == 1 and rule[3] and not expansion[0][0] and not expansion[0][1].startswith("_")
                r = reducers[arg] = (size, None if unit else _reducer(rule, builder), rule[1])
            row[term] = (False, r)
        states[int(st)] = row
    return states, int(data["start"]), int(data["end"])


def compile_table(parser: Lark, builder: Any) -> tuple[dict[int, dict[str, tuple[bool, Any]]], int, int]:
    """Lark's LALR table with every reduce action resolved to (size, reducer, goto-symbol)."""
    return table_from_data(table_data(parser), builder)


def fast_parse(table: tuple[dict[int, dict[str, tuple[bool, Any]]], int, int], text: str) -> Any:
    """What ``Lark.parse(text)`` returns, faster; :class:`FastPathError` on any failure."""
    states, start_state, end_state = table
    state_stack = [start_state]
    value_stack: list[Any] = []
    push_state = state_stack.append
    push_value = value_stack.append
    toks = _tokens(text)
    toks.append(Tok("$END", "", 1, 1, 1, 1, len(text), len(text)))
    for tok in toks:
        ttype = tok.type
        while True:
            try:
                shift, arg = states[state_stack[-1]][ttype]
            except KeyError:
                raise FastPathError(tok) from None
            if shift:
                push_state(arg)
                push_value(tok)
                break
            size, reduce_, origin = arg
            if reduce_ is None:  # unit reduction: replace the state, keep the value
                del state_stack[-1]
                push_state(states[state_stack[-1]][origin][1])
                continue
            if size:
                children = value_stack[-size:]
                del state_stack[-size:]
                del value_stack[-size:]
            else:
                children = []
            value = reduce_(children)
            new_state = states[state_stack[-1]][origin][1]
            push_state(new_state)
            push_value(value)
            if new_state == end_state and ttype == "$END":
                return value
    raise FastPathError(None)
