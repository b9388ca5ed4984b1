"""The live view in the browser (``dmdl run --view``, ``dmdl repl --view``); docs/view.md.

:class:`~dmdl.view.publisher.Publisher` is the executor's observer (a bounded queue that never
blocks the loop), :class:`~dmdl.view.server.ViewServer` serves the page (``static/``, shipped in
the package: no CDN) and the stream on 127.0.0.1, :class:`~dmdl.view.live.LiveView` ties them
to the command line.  Imported lazily: the command line's parser needs only
:mod:`dmdl.view.live`.
"""

from __future__ import annotations

__all__ = ["Publisher", "ViewServer", "ViewError", "LiveView", "run_info"]

from typing import Any

_WHERE = {"Publisher": "publisher", "ViewServer": "server", "ViewError": "server", "LiveView": "live",
          "run_info": "info"}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        import importlib

        return getattr(importlib.import_module(f"dmdl.view.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'dmdl.view' has no attribute {name!r}")
