"""Find grammar/dmdl.lark and build the LALR parser once.

The grammar ships as package data ``dmdl.grammar`` (pyproject maps the top-level ``grammar/``
folder to it); in a source checkout that is not installed, the folder next to ``dmdl/`` is used.
The parser is built once per process.  Between processes Lark's tables are cached on disk, but
only in a private per-user directory whose permissions are checked (:func:`parser_cache_file`):
Lark's cache is a pickle, and loading one from a place another user can write would run their
code (Lark's own ``cache=True`` uses the shared temp directory, so dmdl never uses it).
"""

from __future__ import annotations

__all__ = ["grammar_text", "get_parser", "get_fast_table", "parser_cache_file", "PARSER_LOCK", "KEYWORDS"]

import functools
import hashlib
import importlib.resources
import os
import re
import stat
import threading
from collections.abc import Iterator
from pathlib import Path

import lark
from lark import Lark, Token

from dmdl.parser.transform import AstBuilder

#: Held while the shared parser runs: the inline transformer keeps per-parse state (file name,
#: collected diagnostics).  Re-entrant because error reporting re-parses examples.
PARSER_LOCK = threading.RLock()


@functools.lru_cache(maxsize=1)
def grammar_text() -> str:
    """The text of dmdl.lark."""
    try:
        return (importlib.resources.files("dmdl.grammar") / "dmdl.lark").read_text(encoding="utf-8")
    except (ModuleNotFoundError, FileNotFoundError, OSError):
        here = Path(__file__).resolve().parent.parent.parent / "grammar" / "dmdl.lark"
        return here.read_text(encoding="utf-8")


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
def get_parser() -> tuple[Lark, AstBuilder]:
    """The shared LALR parser and its AST builder (use under :data:`PARSER_LOCK`)."""
    builder = AstBuilder()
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


def _private(path: str, uid: int, *, kind: int, private: bool) -> bool:
    """``path`` is of ``kind`` (not a symlink), owned by ``uid``, writable by no one else (and,
    with ``private``, not readable by anyone else either)."""
    st = os.lstat(path)
    mask = 0o077 if private else 0o022
    return stat.S_IFMT(st.st_mode) == kind and st.st_uid == uid and not st.st_mode & mask


def parser_cache_file(grammar: str) -> str | None:
    """Where the parser tables of ``grammar`` may be cached, or None (build them every time).

    ``$XDG_CACHE_HOME/dmdl`` (default ``~/.cache/dmdl``), created mode 0700.  None unless that
    directory and its parent are real directories owned by this user and writable by no one
    else, the directory is private (mode 0700), and the cache file, if present, is a regular
    file owned by this user and writable by no one else; also None where there are no user ids
    (Windows) or with ``DMDL_PARSER_CACHE=0``.  The file name carries a hash of the grammar and
    Lark's version, so a new grammar never meets old tables.
    """
    if os.environ.get("DMDL_PARSER_CACHE", "1").strip() == "0":
        return None
    folder = private_cache_directory()
    if folder is None:
        return None
    key = hashlib.sha256(f"{lark.__version__}\0{grammar}".encode()).hexdigest()[:32]
    path = os.path.join(folder, f"parser-{key}.pickle")
    try:
        if os.path.lexists(path) and not _private(path, os.getuid(), kind=stat.S_IFREG, private=False):
            return None
    except OSError:
        return None
    return path


def private_cache_directory() -> str | None:
    """dmdl's cache directory, ``$XDG_CACHE_HOME/dmdl`` (default ``~/.cache/dmdl``), created mode
    0700, or None: where there are no user ids (Windows), for a relative ``XDG_CACHE_HOME`` (an
    unexpanded ~ is not a place to trust), or unless it and its parent are real directories
    owned by this user and writable by no one else, the directory itself private.  The parser
    tables and the certified regions (:mod:`dmdl.control.certify`) are kept there."""
    if not hasattr(os, "getuid"):
        return None
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    if not os.path.isabs(base):
        return None
    folder = os.path.join(base, "dmdl")
    uid = os.getuid()
    try:
        os.makedirs(folder, mode=0o700, exist_ok=True)
        if not (_private(base, uid, kind=stat.S_IFDIR, private=False)
                and _private(folder, uid, kind=stat.S_IFDIR, private=True)):
            return None
    except OSError:
        return None
    return folder


@functools.lru_cache(maxsize=1)
def get_fast_table() -> object:
    """The LALR table of :func:`get_parser`'s parser, compiled for :mod:`dmdl.parser.fast`."""
    from dmdl.parser.fast import compile_table

    parser, builder = get_parser()
    return compile_table(parser, builder)
