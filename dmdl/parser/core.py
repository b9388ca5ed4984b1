"""``parse(text) -> Script``: text to syntax tree, or :class:`ScriptErrors` with located diagnostics.

Three stages: the input is checked to be text (no NUL bytes, valid UTF-8); Lark's LALR parser
builds the tree through the inline transformer (:mod:`dmdl.parser.transform`); a last pass sorts
the declarations, checks the script's shape (one plant, at most one run line) and tells
choreography references from atom references.  Whatever goes wrong, the caller gets a
:class:`ScriptErrors`, never another exception: deep nesting and lexer oddities included.
"""

from __future__ import annotations

__all__ = ["parse", "parse_file", "MAX_DEPTH"]

import gc
import os
from dataclasses import replace
from typing import Any, cast

from lark.exceptions import LarkError, UnexpectedInput

from dmdl.parser import ast
from dmdl.parser.diagnostics import Diagnostic, ScriptErrors, _sorted
from dmdl.parser.fast import FastPathError, fast_parse
from dmdl.parser.loader import PARSER_LOCK, get_fast_table, get_parser
from dmdl.parser.syntax import span_at, syntax_diagnostic


def parse(text: str | bytes, filename: str = "<string>") -> ast.Script:
    """Parse a choreography script.

    Parameters
    ----------
    text : the script (bytes are decoded as UTF-8; a leading byte-order mark is dropped)
    filename : the name spans and messages use

    Raises
    ------
    ScriptErrors
        with one diagnostic for a syntax error, or every structural problem found (no plant,
        two run lines, positional controller parameters...).
    """
    if isinstance(text, (bytes, bytearray)):
        text = _decode(bytes(text), filename)
    if not isinstance(text, str):
        raise ScriptErrors([Diagnostic("not-text", f"expected the script as str or bytes, got "
                                       f"{type(text).__name__}", _start(filename))])
    if text.startswith("\ufeff"):
        text = text[1:]
    nul = text.find("\x00")
    if nul != -1:
        raise ScriptErrors([Diagnostic(
            "binary-file", "this is not a text file: it contains a NUL byte",
            span_at(text, filename, nul, nul + 1), "a choreography script is UTF-8 text")], None)
    parser, builder = get_parser()
    with PARSER_LOCK:
        builder.file = filename
        builder.diagnostics = []
        try:
            # The tree is acyclic: the cyclic collector only slows the building of large scripts.
            gc_was_enabled = gc.isenabled()
            gc.disable()
            try:
                decls: list[Any] = fast_parse(get_fast_table(), text)  # type: ignore[arg-type]
            except FastPathError:
                # the slow path gives Lark's own exception (for match_examples), or the tree
                # when the fast lexer was more strict than Lark's (never less: see fast.py)
                builder.diagnostics = []
                # the inline AstBuilder makes parse() return the declarations, not a Tree
                decls = cast(list[Any], parser.parse(text))
            finally:
                if gc_was_enabled:
                    gc.enable()
        except UnexpectedInput as err:
            diag = _syntax(err, text, filename, parser)
            raise ScriptErrors([diag], text) from None
        except RecursionError:
            raise ScriptErrors([_too_deep(text, filename)], text) from None
        except LarkError as err:  # any other Lark failure is still reported, located at the start
            raise ScriptErrors([Diagnostic("syntax", str(err).splitlines()[0], _start(filename))],
                               text) from None
        deferred = builder.diagnostics
        builder.diagnostics = []
    try:
        return _assemble(decls, deferred, text, filename)
    except RecursionError:
        raise ScriptErrors([_too_deep(text, filename)], text) from None


def parse_file(path: str | os.PathLike[str]) -> ast.Script:
    """Read and parse a script file (UTF-8); an unreadable file is a :class:`ScriptErrors` too."""
    name = os.fspath(path)
    try:
        with open(name, "rb") as f:
            data = f.read()
    except OSError as err:
        raise ScriptErrors([Diagnostic("unreadable-file", f"cannot read the script: {err.strerror or err}",
                                       _start(name))]) from None
    return parse(data, filename=name)


def _start(file: str) -> ast.Span:
    return ast.Span(file, 1, 1, 1, 2, 0, 0)


def _decode(data: bytes, filename: str) -> str:
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    nul = data.find(b"\x00")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        if nul != -1 and nul < err.start:
            err_pos = nul
            msg = "this is not a text file: it contains a NUL byte"
            code = "binary-file"
        else:
            err_pos = err.start
            msg = f"the file is not valid UTF-8: byte 0x{data[err.start]:02x} cannot be decoded"
            code = "not-utf8"
        prefix = data[:err_pos].decode("utf-8", errors="replace")
        line = prefix.count("\n") + 1
        col = len(prefix) - (prefix.rfind("\n") + 1) + 1
        span = ast.Span(filename, line, col, line, col + 1, len(prefix), len(prefix) + 1)
        shown = prefix + "\ufffd" + data[err_pos + 1 :].decode("utf-8", errors="replace")
        raise ScriptErrors([Diagnostic(code, msg, span, "save the script as UTF-8 text")], shown) from None
    return text


def _syntax(err: UnexpectedInput, text: str, filename: str, parser: Any) -> Diagnostic:
    try:
        return syntax_diagnostic(err, text, filename, parser.parse)
    except RecursionError:
        return _too_deep(text, filename)


def _too_deep(text: str, filename: str) -> Diagnostic:
    return Diagnostic("too-deep", "the script is nested too deeply to process", _start(filename),
                      "simplify the deepest expression or sequence")


def _assemble(decls: list[Any], deferred: list[Diagnostic], text: str, filename: str) -> ast.Script:
    diags = list(deferred)
    plants: list[ast.PlantDecl] = []
    points: list[ast.PointDecl] = []
    orbits: list[ast.OrbitDecl] = []
    atoms: list[ast.Atom] = []
    choreos: list[ast.ChoreographyDecl] = []
    runs: list[ast.RunDecl] = []
    for d in decls:
        if isinstance(d, ast.PlantDecl):
            plants.append(d)
        elif isinstance(d, ast.PointDecl):
            points.append(d)
        elif isinstance(d, ast.OrbitDecl):
            orbits.append(d)
        elif isinstance(d, ast.ChoreographyDecl):
            choreos.append(d)
        elif isinstance(d, ast.RunDecl):
            runs.append(d)
        else:
            atoms.append(d)
    for d in decls:
        # Only a long declaration can be deep; short ones (the 10,000 atoms of a long script)
        # skip the walk.
        if d.span.end_pos - d.span.start_pos > _DEPTH_CHECK_CHARS:
            deep = _too_deep_node(d)
            if deep is not None:
                diags.append(Diagnostic(
                    "too-deep", f"nested more than {MAX_DEPTH} levels deep", deep.span,
                    "split the expression, trigger or sequence into simpler parts"))
    if not plants:
        if not decls:
            diags.append(Diagnostic("no-plant", "empty script: no plant declared", _start(filename),
                                    "a script begins with its plant, e.g. `plant pendulum` or "
                                    "`plant rotary_pendulum(L1 = 0.452)`"))
        else:
            diags.append(Diagnostic("no-plant", "no plant declared", decls[0].span,
                                    "add a first line such as `plant rotary_pendulum`"))
    for extra in plants[1:]:
        diags.append(Diagnostic("second-plant", "a script drives one plant: a second `plant` declaration",
                                extra.span, "remove one of them", ((plants[0].span, "first plant here"),)))
    for extra_run in runs[1:]:
        diags.append(Diagnostic("second-run", "a script has at most one `run` line", extra_run.span,
                                "join them: `run a, b, c` (or name a `choreography`)",
                                ((runs[0].span, "first run line here"),)))
    if diags:
        raise ScriptErrors(_sorted(diags), text)

    choreo_names = {c.name.id for c in choreos}
    if choreo_names:
        choreos = [replace(c, items=_resolve(c.items, choreo_names)) for c in choreos]
        runs = [replace(r, items=_resolve(r.items, choreo_names)) for r in runs]
        resolved = iter(_in_order(decls, choreos, runs))
        decls = [next(resolved) if isinstance(d, (ast.ChoreographyDecl, ast.RunDecl)) else d
                 for d in decls]
    return ast.Script(
        plant=plants[0],
        points=tuple(points),
        orbits=tuple(orbits),
        atoms=tuple(atoms),
        choreographies=tuple(choreos),
        run=runs[0] if runs else None,
        declarations=tuple(decls),
        source=text,
        filename=filename,
    )


#: The deepest syntax tree a script may have: deeper trees are refused (with a located
#: diagnostic) so that the checker and the evaluator, which recurse, stay far from Python's
#: recursion limit.
MAX_DEPTH = 150
_DEPTH_CHECK_CHARS = MAX_DEPTH  # a tree cannot be deeper than its text is long


def _too_deep_node(root: Any) -> Any:
    """The first node deeper than :data:`MAX_DEPTH` below ``root`` (iteratively), or None."""
    stack: list[tuple[Any, int]] = [(root, 0)]
    while stack:
        node, depth = stack.pop()
        if depth > MAX_DEPTH:
            return node
        fields = getattr(node, "__dataclass_fields__", None)
        if fields is None:
            continue
        for name in fields:
            if name == "span":
                continue
            v = getattr(node, name)
            if isinstance(v, tuple):
                for x in v:
                    if isinstance(x, tuple):  # Matrix rows
                        stack.extend((y, depth + 2) for y in x)
                    elif hasattr(x, "__dataclass_fields__"):
                        stack.append((x, depth + 1))
            elif hasattr(v, "__dataclass_fields__"):
                stack.append((v, depth + 1))
    return None


def _in_order(decls: list[Any], choreos: list[ast.ChoreographyDecl], runs: list[ast.RunDecl]) -> list[Any]:
    """The resolved choreographies and runs, in the order their originals stand in ``decls``."""
    ci = iter(choreos)
    ri = iter(runs)
    return [next(ci) if isinstance(d, ast.ChoreographyDecl) else next(ri)
            for d in decls if isinstance(d, (ast.ChoreographyDecl, ast.RunDecl))]


def _resolve(items: tuple[ast.Item, ...], choreo_names: set[str]) -> tuple[ast.Item, ...]:
    out: list[ast.Item] = []
    for it in items:
        if isinstance(it, ast.AtomRef) and it.name.id in choreo_names:
            out.append(ast.ChoreoRef(it.span, it.name, it.duration))
        elif isinstance(it, ast.Repeat):
            out.append(replace(it, items=_resolve(it.items, choreo_names)))
        else:
            out.append(it)
    return tuple(out)
