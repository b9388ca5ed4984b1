"""Find grammar/dmdl.lark and build the LALR parser once.

The grammar ships as package data ``dmdl.grammar`` (pyproject maps the top-level ``grammar/``
folder to it); in a source checkout that is not installed, the folder next to ``dmdl/`` is used.
The parser is built once per process.  Between processes Lark's tables are cached on disk, but
only in a private per-user directory whose permissions are checked (:func:`parser_cache_file`):
Lark's cache is a pickle, and loading one from a place another user can write would run their
code (Lark's own ``cache=True`` uses the shared temp directory, so dmdl never uses it).

A valid script never needs Lark itself: :mod:`dmdl.parser.fast` parses it with Lark's LALR
table, which is also cached there as plain JSON (:func:`table_cache_file`), so that a warm
start imports no lark at all (its import alone costs about 50 ms).  Lark is imported, and its
parser built, only for a script the fast path rejects (a syntax error, for the diagnostics).
"""

from __future__ import annotations

__all__ = ["grammar_text", "get_parser", "get_builder", "get_fast_table", "parser_cache_file",
           "table_cache_file", "lark_version", "cached_arrays", "PARSER_LOCK", "KEYWORDS"]

import functools
import hashlib
import importlib.util
import os
import re
import stat
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dmdl.cache import _private, _write_private, private_cache_directory, read_private_json
from dmdl.parser.transform import AstBuilder, register_token_type

if TYPE_CHECKING:
    from lark import Lark, Token

#: Held while the shared parser runs: the inline transformer keeps per-parse state (file name,
#: collected diagnostics).  Re-entrant because error reporting re-parses examples.
PARSER_LOCK = threading.RLock()


@functools.lru_cache(maxsize=1)
def grammar_text() -> str:
    """The text of dmdl.lark."""
    # read as a file where it is one, without importlib.resources (its import, zipfile's
    # included, is a start-up cost): dmdl/grammar/ in an installed package, the checkout's
    # grammar/ next to dmdl/ (where an editable install's dmdl.grammar points too); else (a
    # zipped install) through the package data
    package = Path(__file__).resolve().parent.parent
    for path in (package / "grammar" / "dmdl.lark", package.parent / "grammar" / "dmdl.lark"):
        try:
            return path.read_text(encoding="utf-8")
        except OSError:
            pass
    import importlib.resources

    return (importlib.resources.files("dmdl.grammar") / "dmdl.lark").read_text(encoding="utf-8")


def _reserved(text: str) -> tuple[str, ...]:
    m = re.search(r"^NAME: /\(\?!\(\?:([a-z|]+)\)", text, re.M)
    return tuple(m.group(1).split("|")) if m else ()


#: The reserved words of the language (they cannot name points, atoms...).
KEYWORDS: tuple[str, ...] = _reserved(grammar_text())


class _NameEverywhere:
    """A pass-through post-lexer whose only job is ``always_accept``: NAME is lexed in every
    parser state, so a misspelled keyword (``atm``) or unit (``2 sec``) becomes a NAME token that
    the parser rejects where it stands, instead of a confusing split such as ``s`` + ``ec``."""

    always_accept = ("NAME",)

    def process(self, stream: Iterator[Token]) -> Iterator[Token]:
        return stream


@functools.lru_cache(maxsize=1)
def get_builder() -> AstBuilder:
    """The AST builder shared by the fast path and Lark's parser (use under :data:`PARSER_LOCK`)."""
    return AstBuilder()


@functools.lru_cache(maxsize=1)
def get_parser() -> tuple[Lark, AstBuilder]:
    """The shared LALR parser and its AST builder (use under :data:`PARSER_LOCK`)."""
    from lark import Lark, Token

    register_token_type(Token)
    builder = get_builder()
    kwargs = dict(
        parser="lalr",
        lexer="contextual",
        propagate_positions=True,
        keep_all_tokens=True,
        maybe_placeholders=False,
        postlex=_NameEverywhere(),
        transformer=builder,
    )
    cache = parser_cache_file(grammar_text())
    parser = None
    if cache is not None:
        try:
            parser = Lark(grammar_text(), cache=cache, **kwargs)  # type: ignore[arg-type]
        except OSError:
            parser = None  # a full or vanished cache directory: build without the cache
    if parser is None:
        parser = Lark(grammar_text(), **kwargs)  # type: ignore[arg-type]
    return parser, builder


def parser_cache_file(grammar: str) -> str | None:
    """Where the parser tables of ``grammar`` may be cached, or None (build them every time).

    ``$XDG_CACHE_HOME/dmdl`` (default ``~/.cache/dmdl``), created mode 0700.  None unless that
    directory and its parent are real directories owned by this user and writable by no one
    else, the directory is private (mode 0700), and the cache file, if present, is a regular
    file owned by this user and writable by no one else; also None where there are no user ids
    (Windows) or with ``DMDL_PARSER_CACHE=0``.  The file name carries a hash of the grammar and
    Lark's version, so a new grammar never meets old tables.
    """
    return _cache_file(f"{lark_version()}\0{grammar}", "parser-{}.pickle")


def table_cache_file(grammar: str) -> str | None:
    """Where :mod:`dmdl.parser.fast`'s table of ``grammar`` may be cached, or None: in the
    directory of :func:`parser_cache_file`, under the same checks and ``DMDL_PARSER_CACHE=0``.
    The name carries a hash of the grammar, the installed Lark's version (read without
    importing it) and the table's format, so a table from another grammar, Lark or dmdl is
    never read."""
    from dmdl.parser.fast import TABLE_FORMAT

    return _cache_file(f"{TABLE_FORMAT}\0{lark_version()}\0{grammar}", "parser-table-{}.json")


def _cache_file(key_text: str, pattern: str) -> str | None:
    if os.environ.get("DMDL_PARSER_CACHE", "1").strip() == "0":
        return None
    folder = private_cache_directory()
    if folder is None:
        return None
    key = hashlib.sha256(key_text.encode()).hexdigest()[:32]
    path = os.path.join(folder, pattern.format(key))
    try:
        if os.path.lexists(path) and not _private(path, os.getuid(), kind=stat.S_IFREG, private=False):
            return None
    except OSError:
        return None
    return path


@functools.lru_cache(maxsize=None)
def _package_file(package: str, file: str) -> str:
    """The text of ``file`` in an installed ``package``, read without importing the package
    (what the caches save), or "" if it cannot be read."""
    try:
        spec = importlib.util.find_spec(package)
        if spec is None or not spec.origin:
            return ""
        with open(os.path.join(os.path.dirname(spec.origin), file), encoding="utf-8") as fh:
            return fh.read()
    except (OSError, ValueError, ImportError):
        return ""


@functools.lru_cache(maxsize=1)
def lark_version() -> str:
    """The installed Lark's version, read from its ``__init__.py`` rather than imported (that
    is what the table cache saves); if it cannot be read so, from the imported module."""
    m = re.search(r"""^__version__\s*(?::\s*str\s*)?=\s*["']([^"']+)["']""", _package_file("lark", "__init__.py"),
                  re.M)
    if m:
        return m.group(1)
    import lark

    return str(lark.__version__)


#: the layout of :func:`cached_arrays`'s files (and of its keys)
ARRAY_CACHE_FORMAT = 1


def cached_arrays(kind: str, compute: Callable[[], Sequence[Any]], *inputs: Any) -> tuple[Any, ...]:
    """``compute()``'s arrays, kept in the private cache (:func:`private_cache_directory`) under
    the exact ``inputs`` (arrays or numbers, by their bytes, dtype and shape), ``kind`` and the
    installed numpy's and scipy's versions (scipy's read, not imported), so that an identical
    request is read back bit for bit instead of computed: a design's LAPACK call (a Riccati
    solution, a matrix exponential) then costs a file read, and no import of scipy.linalg
    (which costs more than the call).

    ``kind`` names the computation (letters, digits, ``_``); give a new kind when the
    computation changes.  Each result is returned as new float64 (or its own dtype) arrays.
    Nothing is cached with ``DMDL_NO_CACHE=1``, without a private cache directory, or when
    ``compute`` raises (the exception propagates).  A file that is corrupt, of other inputs, or
    writable by another user is never read (the result is computed and written afresh).
    """
    import numpy as np

    if not re.fullmatch(r"[a-z0-9_]+", kind):
        raise ValueError(f"cache kind {kind!r}: expected letters, digits and _")
    folder = None if os.environ.get("DMDL_NO_CACHE", "0").strip() not in ("", "0") else private_cache_directory()
    if folder is None:
        return tuple(compute())
    # scipy's version.py names its version and git revision (its LAPACK comes with its wheel)
    h = hashlib.sha256(f"{ARRAY_CACHE_FORMAT}\0{kind}\0{np.__version__}\0{_package_file('scipy', 'version.py')}"
                       .encode())
    for x in inputs:
        a = np.ascontiguousarray(x)
        h.update(f"\0{a.dtype.str}{a.shape}\0".encode())
        h.update(a.tobytes())
    key = h.hexdigest()
    path = os.path.join(folder, f"{kind}-{key[:40]}.json")
    data = read_private_json(path)
    try:
        if isinstance(data, dict) and data.get("key") == key:
            return tuple(np.frombuffer(bytes.fromhex(raw), dtype=np.dtype(dt)).reshape(shape).copy()
                         for dt, shape, raw in data["arrays"])
    except (ValueError, KeyError, TypeError):
        pass  # corrupt: computed below
    out = tuple(np.asarray(a) for a in compute())
    global _ARRAY_WRITES
    if _ARRAY_WRITES < MAX_ARRAY_WRITES:  # a script of a thousand designs does not fill the disk
        _ARRAY_WRITES += 1
        stored = [[a.dtype.str, list(a.shape), np.ascontiguousarray(a).tobytes().hex()] for a in out]
        _write_private(path, {"key": key, "arrays": stored}, f".{kind}-")
    return tuple(a.copy() for a in out)


#: results :func:`cached_arrays` writes at most per process (the designs of any real script; a
#: generated script with thousands of distinct designs is computed, not kept)
MAX_ARRAY_WRITES = 128
_ARRAY_WRITES = 0


@functools.lru_cache(maxsize=1)
def get_fast_table() -> object:
    """The LALR table of :func:`get_parser`'s parser, compiled for :mod:`dmdl.parser.fast`:
    from its cache file when there is a good one (no Lark then), else from Lark's parser, the
    cache file then (re)written."""
    from dmdl.parser.fast import table_data, table_from_data

    path = table_cache_file(grammar_text())
    if path is not None:
        data = _load_table(path)
        if data is not None:
            try:
                return table_from_data(data, get_builder())
            except (KeyError, IndexError, TypeError, ValueError, AttributeError):
                pass  # well-formed JSON, but not a table of this grammar: rebuilt below
    parser, builder = get_parser()
    data = table_data(parser)
    table = table_from_data(data, builder)
    if path is not None:
        _store_table(path, data)
    return table


def _table_key() -> str:
    return hashlib.sha256(grammar_text().encode()).hexdigest()


def _load_table(path: str) -> dict[str, Any] | None:
    """The cached table at ``path``, or None if absent, unsafe, corrupt or of another grammar."""
    from dmdl.parser.fast import TABLE_FORMAT

    data = read_private_json(path)
    if (not isinstance(data, dict) or data.get("format") != TABLE_FORMAT or data.get("grammar") != _table_key()
            or data.get("lark") != lark_version() or not isinstance(data.get("states"), dict)
            or not isinstance(data.get("rules"), list)):
        return None
    return data


def _store_table(path: str, data: dict[str, Any]) -> None:
    """Write the table; failures are ignored: it is then rebuilt next time."""
    _write_private(path, {**data, "grammar": _table_key(), "lark": lark_version()}, ".parser-table-")


