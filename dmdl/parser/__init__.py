"""Choreography language: grammar loading, parsing to an AST with source spans, error rendering."""
