"""``parse(text) -> Script``: text to syntax tree, or :class:`ScriptErrors` with located diagnostics.

Three stages: the input is checked to be text (no NUL bytes, valid UTF-8); Lark's LALR parser
builds the tree through the inline transformer (:mod:`dmdl.parser.transform`); a last pass sorts
the declarations, checks the script's shape (one plant, at most one run line) and tells
choreography references from atom references.  Whatever goes wrong, the caller gets a
:class:`ScriptErrors`, never another exception: deep nesting and lexer oddities included.
"""

from __future__ import annotations

__all__ = ["parse", "parse_file", "MAX_DEPTH", "MAX_SCRIPT_BYTES", "too_large"]

import gc
import os
import re
from dataclasses import replace
from typing import TYPE_CHECKING, Any, cast

from dmdl.parser import ast
from dmdl.parser.diagnostics import Diagnostic, ScriptErrors, _sorted
from dmdl.parser.fast import FastPathError, fast_parse
from dmdl.parser.loader import PARSER_LOCK, get_builder, get_fast_table, get_parser
from dmdl.parser.syntax import span_at, syntax_diagnostic

if TYPE_CHECKING:  # lark is imported only when the fast path fails (see _lark_parse)
    from lark.exceptions import UnexpectedInput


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
        if len(text) > MAX_SCRIPT_BYTES:
            raise ScriptErrors([too_large(filename)], None)
        text = _decode(bytes(text), filename)
    elif isinstance(text, str) and len(text) > MAX_SCRIPT_BYTES // 4 and (
            len(text) > MAX_SCRIPT_BYTES or len(text.encode("utf-8", "surrogatepass")) > MAX_SCRIPT_BYTES):
        raise ScriptErrors([too_large(filename)], None)
    if not isinstance(text, str):
        raise ScriptErrors([Diagnostic("not-text", f"expected the script as str or bytes, got "
                                       f"{type(text).__name__}", _start(filename))])
    if text.startswith("\ufeff"):
        text = text[1:]
    if "\x00" in text:
        raise ScriptErrors([_not_text(text, filename)], None)
    builder = get_builder()
    table = get_fast_table()
    with PARSER_LOCK:
        builder.file = filename
        builder.diagnostics = []
        # The tree is acyclic: the cyclic collector only slows the building of large scripts.
        gc_was_enabled = gc.isenabled()
        gc.disable()
        failure = None
        try:
            try:
                decls: list[Any] = fast_parse(table, text)  # type: ignore[arg-type]
            except FastPathError:
                decls, failure = _lark_parse(text)
        except RecursionError:
            raise ScriptErrors([_too_deep(text, filename)], text) from None
        finally:
            if gc_was_enabled:
                gc.enable()
        if failure is not None:
            raise ScriptErrors([_lark_diagnostic(failure, text, filename)], text) from None
        deferred = builder.diagnostics
        builder.diagnostics = []
    try:
        return _assemble(decls, deferred, text, filename)
    except RecursionError:
        raise ScriptErrors([_too_deep(text, filename)], text) from None


def _lark_parse(text: str) -> tuple[list[Any], Exception | None]:
    """The slow path (under the parser's lock): the declarations, or Lark's own exception (with
    its parser state, for match_examples); the tree also when the fast lexer was more strict
    than Lark's (never less: see fast.py)."""
    from lark.exceptions import LarkError

    parser, builder = get_parser()
    builder.diagnostics = []
    try:
        # the inline AstBuilder makes parse() return the declarations, not a Tree
        return cast(list[Any], parser.parse(text)), None
    except LarkError as err:
        return [], err


def _lark_diagnostic(err: Exception, text: str, filename: str) -> Diagnostic:
    from lark.exceptions import UnexpectedInput

    if isinstance(err, UnexpectedInput):
        return _syntax(err, text, filename, get_parser()[0])
    # any other Lark failure is still reported, located at the start
    return Diagnostic("syntax", str(err).splitlines()[0], _start(filename))


def parse_file(path: str | os.PathLike[str]) -> ast.Script:
    """Read and parse a script file (UTF-8); an unreadable file is a :class:`ScriptErrors` too."""
    name = os.fspath(path)
    try:
        with open(name, "rb") as f:
            data = f.read(MAX_SCRIPT_BYTES + 1)  # enough to tell a script too large
    except OSError as err:
        raise ScriptErrors([Diagnostic("unreadable-file", f"cannot read the script: {err.strerror or err}",
                                       _start(name))]) from None
    return parse(data, filename=name)


def _start(file: str) -> ast.Span:
    return ast.Span(file, 1, 1, 1, 2, 0, 0)


#: The largest script accepted, in bytes (1 MiB: a hundred times the 10,000-atom benchmark).
#: Larger input is one ``too-large`` diagnostic, read no further than this plus one byte (so
#: ``/dev/zero`` or an endless pipe ends at once); it bounds the time and memory of a check.
MAX_SCRIPT_BYTES = 1 << 20


def too_large(filename: str) -> Diagnostic:
    """The one diagnostic of a script over :data:`MAX_SCRIPT_BYTES` (its source is not shown)."""
    size = f"{MAX_SCRIPT_BYTES >> 20} MiB" if MAX_SCRIPT_BYTES % (1 << 20) == 0 else f"{MAX_SCRIPT_BYTES >> 10} KiB"
    return Diagnostic("too-large", f"the script is larger than {size} ({MAX_SCRIPT_BYTES:,} bytes), "
                      "the most dmdl reads", _start(filename),
                      "is this the script you meant? split a generated string into choreographies and `repeat`")


def _decode(data: bytes, filename: str) -> str:
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        # each undecodable byte becomes one lone surrogate U+DC80..U+DCFF: one column each
        raise ScriptErrors([_not_text(data.decode("utf-8", "surrogateescape"), filename)], None) from None


#: what makes a file binary, once it is (a NUL, or not UTF-8): a control character other than
#: tab, line feed, carriage return, form feed and vertical tab (C0, DEL, C1), or an undecodable
#: byte (a lone surrogate of the ``surrogateescape`` decoding)
_NOT_TEXT = re.compile("[\x00-\x08\x0e-\x1f\x7f-\x9f\udc80-\udcff]")


def _not_text(text: str, filename: str) -> Diagnostic:
    """The one diagnostic of an input that is not text (it has a NUL byte, or is not UTF-8):
    ``binary-file`` or ``not-utf8``, located at the first byte that makes it so (a control byte,
    a NUL or an undecodable byte), the byte shown escaped, never raw.  Its source line is not
    rendered (see :data:`dmdl.parser.diagnostics.NOT_TEXT_CODES`)."""
    m = _NOT_TEXT.search(text)
    pos = m.start() if m else max(text.find("\x00"), 0)
    o = ord(text[pos]) if text else 0
    if 0xDC80 <= o <= 0xDCFF:
        code, msg = "not-utf8", f"the file is not valid UTF-8: byte `\\x{o - 0xDC00:02x}` cannot be decoded"
        hint = "save the script as UTF-8 text"
    else:
        code = "binary-file"
        if o == 0:
            msg = "this is not a text file: it contains a NUL byte (`\\x00`)"
        elif o < 128:
            msg = f"this is not a text file: it contains the control byte `\\x{o:02x}`"
        else:
            msg = f"this is not a text file: it contains the control character U+{o:04X}"
        hint = "a choreography script is UTF-8 text: is this the script you meant?"
    return Diagnostic(code, msg, span_at(text, filename, pos, pos + 1), hint)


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
        if isinstance(node, ast.Span):  # a Matrix's row spans: positions, not nodes
            continue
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
