"""The live view as ``dmdl run --view`` and ``dmdl repl --view`` use it: flags, messages, linger.

Kept free of heavy imports at module level: ``add_view_arguments`` runs while the command line
is parsed (``dmdl --help`` imports no numpy).
"""

from __future__ import annotations

__all__ = ["add_view_arguments", "LiveView", "VIEW_HELP"]

import argparse
import math
import signal
import sys
import threading
import time
from typing import Any, TextIO

#: what --help says about the live view (both commands)
VIEW_HELP = ("serve a live view of the run in the browser on 127.0.0.1 (the URL is printed on stderr): the plant "
             "animated, the mode graph, the last transitions, traces of u and the states; the simulated plant "
             "is then paced in real time (as with --realtime), else the run would be over before the page "
             "drew it. docs/view.md")


def _port(text: str) -> int:
    try:
        value = int(text, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number from 0 to 65535, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a port number from 0 to 65535, got {value}")
    return value


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds >= 0 (or inf), got {text!r}") from None
    if not value >= 0:  # NaN fails too
        raise argparse.ArgumentTypeError(f"expected a number of seconds >= 0 (or inf), got {text!r}")
    return value


def add_view_arguments(p: argparse.ArgumentParser, *, wait: bool = True) -> None:
    """``--view``, ``--view-port N``, ``--view-linger SECONDS`` (and ``--view-wait`` for a run)."""
    p.add_argument("--view", action="store_true", help=VIEW_HELP)
    p.add_argument("--view-port", type=_port, default=0, metavar="N",
                   help="with --view, the live view's port on 127.0.0.1 (default 0: any free port); one in use is not "
                        "fatal: a free one is taken and printed")
    p.add_argument("--view-linger", type=_seconds, default=1.0, metavar="SECONDS",
                   help="with --view, keep serving the page this long after the end (default 1 s: the last frames and the "
                        "summary reach the page, which keeps showing them); inf: until Ctrl-C")
    if wait:
        p.add_argument("--view-wait", type=_seconds, default=0.0, metavar="SECONDS",
                       help="with --view, start the run only once a page has opened the view, waiting at most "
                            "SECONDS (inf: no limit; Ctrl-C while waiting: exit 130, nothing run)")


class LiveView:
    """A publisher (the executor's observer) and its server, with the command-line messages.

    Use :meth:`open` (None when no port at all could be had: the run goes on without a view),
    then :meth:`finish` when the run has ended (the page's last frame and the counters), then
    :meth:`close` (after the linger).
    """

    def __init__(self, publisher: Any, server: Any, prog: str, stream: TextIO) -> None:
        self.publisher = publisher
        self.server = server
        self.prog = prog
        self.stream = stream
        self._closed = False

    @classmethod
    def open(cls, plan: Any, *, script: str, port: int = 0, kind: str = "run", prog: str = "dmdl run",
             stream: TextIO | None = None, fps: float = 30.0) -> "LiveView | None":
        from dmdl.view.info import run_info
        from dmdl.view.publisher import Publisher
        from dmdl.view.server import ViewError, ViewServer

        out = stream if stream is not None else sys.stderr
        # the view's threads run Python beside the control loop: a short GIL switch interval
        # (as the REPL sets) keeps the loop on time (CPython's default is 5 ms)
        sys.setswitchinterval(min(sys.getswitchinterval(), 0.0005))
        pub = Publisher()
        try:
            server = ViewServer(pub, run_info(plan, script=script, kind=kind), port=port, fps=fps)
            server.start()
        except ViewError as exc:
            print(f"{prog}: warning: no live view: {exc}; going on without it", file=out, flush=True)
            return None
        for note in server.notes:
            print(f"{prog}: warning: --view-port {note}", file=out, flush=True)
        print(f"view: {server.url}", file=out, flush=True)
        return cls(pub, server, prog, out)

    def wait(self, seconds: float) -> bool:
        """Wait for a page to open the view (at most ``seconds``); False on Ctrl-C."""
        if not seconds > 0:
            return True
        print(f"view: waiting for a page to open {self.server.url} (at most {seconds:g} s, Ctrl-C to give up)",
              file=self.stream, flush=True)
        try:
            if self.server.wait_for_page(None if math.isinf(seconds) else seconds):
                return True
        except KeyboardInterrupt:
            return False
        print(f"view: no page opened the view within {seconds:g} s; starting anyway", file=self.stream, flush=True)
        return True

    def finish(self, result: Any = None, summary: dict[str, Any] | None = None) -> dict[str, Any]:
        """The run has ended: send its summary (``result``, a RunResult, or ``summary``) and the
        last frames, and return the counters (also printed on one line)."""
        if summary is None:
            summary = {}
            if result is not None:
                d = result.to_dict()
                summary = {k: d.get(k) for k in ("status", "duration_s", "samples", "fault", "cut")}
        self.publisher.finish(summary)
        self.server.flush(timeout=2.0)
        st = self.server.stats()
        fps = "-" if st["fps"] is None else f"{st['fps']:.1f}"
        print(f"view: {st['frames_sent']} frames to {st['pages']} page(s), {fps} frames/s, "
              f"{st['frames_dropped']} frames dropped, {st['dropped_samples']} of {st['published']} samples "
              "dropped from the queue", file=self.stream, flush=True)
        return {k: v for k, v in st.items() if k != "per_page"}

    def close(self, linger: float = 0.0) -> None:
        """Keep serving ``linger`` seconds (Ctrl-C or SIGTERM ends it early), then stop."""
        if self._closed:
            return
        self._closed = True
        try:
            if linger > 0:
                if linger > 2:
                    how = "until Ctrl-C" if math.isinf(linger) else f"for {linger:g} s (Ctrl-C to stop)"
                    print(f"view: {self.server.url} stays up {how}", file=self.stream, flush=True)
                self._linger(linger)
        finally:
            self.server.close()

    @staticmethod
    def _linger(seconds: float) -> None:
        done = threading.Event()
        old = None
        if threading.current_thread() is threading.main_thread():
            old = signal.signal(signal.SIGTERM, lambda *_: done.set())
        try:
            end = math.inf if math.isinf(seconds) else time.monotonic() + seconds
            while not done.is_set() and (left := end - time.monotonic()) > 0:
                done.wait(min(left, 0.5))
        except KeyboardInterrupt:
            pass  # the run has ended: Ctrl-C only stops the page's server
        finally:
            if old is not None:
                signal.signal(signal.SIGTERM, old)
