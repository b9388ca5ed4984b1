"""Choreography language: grammar loading, parsing to an AST with source spans, error rendering.

The pipeline's first stage.  ``parse(text)`` turns a ``.chor`` script into a
:class:`~dmdl.parser.ast.Script` (frozen dataclasses with spans, :mod:`dmdl.parser.ast`) or
raises :class:`~dmdl.parser.diagnostics.ScriptErrors` with located, friendly
:class:`~dmdl.parser.diagnostics.Diagnostic` s.  Expressions are evaluated, with units, by
:func:`~dmdl.parser.expr.evaluate` (:mod:`dmdl.parser.units`).  The grammar is
``grammar/dmdl.lark``; the language is described in docs/language.md.
"""

from __future__ import annotations

__all__ = [
    "parse",
    "parse_file",
    "Diagnostic",
    "ScriptErrors",
    "ExpressionError",
    "Value",
    "evaluate",
    "Dimension",
    "KEYWORDS",
    "SYNTAX_EXAMPLES",
    "ast",
]

from dmdl.parser import ast
from dmdl.parser.core import parse, parse_file
from dmdl.parser.diagnostics import Diagnostic, ScriptErrors
from dmdl.parser.expr import ExpressionError, Value, evaluate
from dmdl.parser.loader import KEYWORDS
from dmdl.parser.syntax import SYNTAX_EXAMPLES
from dmdl.parser.units import Dimension
