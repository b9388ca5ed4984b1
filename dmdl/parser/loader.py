"""Find grammar/dmdl.lark and build the LALR parser once.

The grammar ships as package data ``dmdl.grammar`` (pyproject maps the top-level ``grammar/``
folder to it); in a source checkout that is not installed, the folder next to ``dmdl/`` is used.
The parser is built once per process (and Lark caches its tables on disk between processes).
"""

from __future__ import annotations

__all__ = ["grammar_text", "get_parser", "get_fast_table", "PARSER_LOCK", "KEYWORDS"]

import functools
import importlib.resources
import re
import threading
from collections.abc import Iterator
from pathlib import Path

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
    try:
        parser = Lark(grammar_text(), cache=True, **kwargs)  # type: ignore[arg-type]
    except OSError:
        # a read-only or full temp directory: build without the on-disk table cache
        parser = Lark(grammar_text(), **kwargs)  # type: ignore[arg-type]
    return parser, builder


@functools.lru_cache(maxsize=1)
def get_fast_table() -> object:
    """The LALR table of :func:`get_parser`'s parser, compiled for :mod:`dmdl.parser.fast`."""
    from dmdl.parser.fast import compile_table

    parser, builder = get_parser()
    return compile_table(parser, builder)
