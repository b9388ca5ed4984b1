"""The live REPL (``dmdl repl``): choreography fragments typed while the plant keeps running.

:mod:`dmdl.repl.session` keeps the plant under control on its own thread and checks each
fragment against where the plant is; :mod:`dmdl.repl.shell` turns an input line (a fragment or
a ``:command``) into a reply; :mod:`dmdl.repl.app` is the terminal (prompt_toolkit: editing,
history, completion) and the scripted front end (one line at a time from a file or a pipe).
"""

from dmdl.repl.session import FragmentResult, LiveSession, SessionError, SessionEvent, Where, open_session
from dmdl.repl.shell import COMMANDS, Reply, Shell

__all__ = ["LiveSession", "Where", "SessionEvent", "SessionError", "FragmentResult", "open_session",
           "Shell", "Reply", "COMMANDS"]
