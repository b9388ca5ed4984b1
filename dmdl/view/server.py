"""The live view's web server: the page, its assets and a Server-Sent Events stream.

Standard library only (:class:`http.server.ThreadingHTTPServer`), bound to 127.0.0.1 and to
nothing else.  Paths: ``/`` (the page, ``static/index.html``), ``/view.js``, ``/view.css``,
``/info`` (the run's description as JSON: plant, mode graph, bounds), ``/stats`` (the
counters as JSON) and ``/stream`` (``text/event-stream``).  The assets are read from the
installed package (:mod:`importlib.resources`), so the page works offline: no CDN, no font, no
framework.

Threads.  The control loop only appends to the :class:`~dmdl.view.publisher.Publisher`'s
bounded queue.  One *frame thread* here drains that queue at most ``fps`` times a second and
builds one frame from what it took: the samples coalesced (at most ``max_points`` of them, the
latest always kept), the transitions whole.  Each connected page has its own bounded backlog of
frames (``backlog``); a page that reads slower than the frames come gets its newest queued
frame merged with the next one (its transitions kept, its samples decimated) and the merge is
counted as a dropped frame.  Each page is written to by its own handler thread, which is the
only one that can block on that page's socket.  A page that closes (or never reads) ends its
own handler thread, quietly; the run never hears of it.

A transition is put in the frame that carries the first sample at or after its time (the
executor records a transition just before the sample that follows it), so a page's mode label
changes in the frame whose data span holds the transition: the frame's ``t0 <= t <= t1``.
"""

from __future__ import annotations

__all__ = ["ViewServer", "ViewError", "STATIC_FILES"]

import errno
import json
import math
import threading
import time
from collections import deque
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any

from dmdl.errors import DmdlError
from dmdl.view.publisher import Publisher, Sample

#: the files of the page, by URL path: (file in dmdl/view/static, content type)
STATIC_FILES = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/view.js": ("view.js", "text/javascript; charset=utf-8"),
    "/view.css": ("view.css", "text/css; charset=utf-8"),
}

HOST = "127.0.0.1"

#: trace points in one "history" event of a page's start (about 0.3 ms of JSON each)
HISTORY_CHUNK = 50


class ViewError(DmdlError, OSError):
    """The live view could not be served (no port at all on 127.0.0.1)."""


def _decimate(rows: list[list[float]], n: int) -> list[list[float]]:
    """At most ``n`` of ``rows``, evenly spread, the last one always kept."""
    if len(rows) <= n:
        return rows
    step = len(rows) / n
    out = [rows[min(len(rows) - 1, int(math.ceil((k + 1) * step)) - 1)] for k in range(n)]
    out[-1] = rows[-1]
    return out


class _Client:
    """One connected page: its bounded backlog of frames and its counters."""

    def __init__(self, cid: int, backlog: int, max_points: int) -> None:
        self.id = cid
        self.backlog = max(1, backlog)
        self.max_points = max_points
        self.frames: deque[dict[str, Any]] = deque()
        self.cond = threading.Condition()
        self.closed = False
        self.sent = 0
        self.dropped = 0  # frames merged into the next one because the page did not keep up
        self.connected_at = time.monotonic()
        self.first_send: float | None = None
        self.last_send: float | None = None

    def push(self, frame: dict[str, Any]) -> None:
        with self.cond:
            if self.closed:
                return
            if len(self.frames) >= self.backlog:
                last = self.frames[-1]
                self.frames[-1] = _merge(last, frame, self.max_points)
                self.dropped += 1
            else:
                self.frames.append(frame)
            self.cond.notify()

    def close(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.notify_all()

    def fps(self) -> float | None:
        if self.first_send is None or self.last_send is None or self.sent < 2 or self.last_send <= self.first_send:
            return None
        return (self.sent - 1) / (self.last_send - self.first_send)


def _merge(a: dict[str, Any], b: dict[str, Any], max_points: int) -> dict[str, Any]:
    """One frame for two (a page that fell behind): b's latest sample, both spans and all the
    transitions, the samples decimated."""
    out = dict(b)
    out["t0"] = a["t0"] if a.get("t0") is not None else b.get("t0")
    out["n"] = a["n"] + b["n"]
    out["samples"] = _decimate(a["samples"] + b["samples"], max_points)
    out["transitions"] = a["transitions"] + b["transitions"]
    out["merged"] = a.get("merged", 1) + b.get("merged", 1)
    return out


class _Handler(BaseHTTPRequestHandler):
    server: "_HTTPServer"
    protocol_version = "HTTP/1.1"
    # a page that stops reading cannot hold its thread forever (the run never waits anyway)
    timeout = 30

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
        pass  # no access log on the user's terminal

    def _host_ok(self) -> bool:
        # a page from another site that resolves its own name to 127.0.0.1 (DNS rebinding)
        # sends its own Host: only 127.0.0.1 and localhost are served
        host = (self.headers.get("Host") or "").rsplit(":", 1)[0].strip("[]").lower()
        return host in ("127.0.0.1", "localhost")

    def _send(self, code: int, body: bytes, ctype: str) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        self.wfile.write(body)

    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        view: ViewServer = self.server.view
        path = self.path.split("?", 1)[0]
        try:
            if not self._host_ok():
                self._send(403, b"forbidden: the live view answers to 127.0.0.1 and localhost only\n",
                           "text/plain; charset=utf-8")
            elif path in STATIC_FILES:
                name, ctype = STATIC_FILES[path]
                self._send(200, view.asset(name), ctype)
            elif path == "/info":
                self._send(200, json.dumps(view.info).encode(), "application/json")
            elif path == "/stats":
                self._send(200, json.dumps(view.stats()).encode(), "application/json")
            elif path == "/stream":
                self._stream(view)
            else:
                self._send(404, b"not found\n", "text/plain; charset=utf-8")
        except (OSError, ValueError):
            # the page went away (BrokenPipe, ConnectionReset, a timeout): its business only
            self.close_connection = True

    def do_HEAD(self) -> None:  # noqa: N802
        self.send_response(405)
        self.send_header("Content-Length", "0")
        self.end_headers()

    def _event(self, kind: str, data: Any) -> None:
        self.wfile.write(f"event: {kind}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n".encode())
        self.wfile.flush()

    def _stream(self, view: "ViewServer") -> None:
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        self.close_connection = True
        client, hello = view._connect()
        try:
            recent = hello.pop("recent")
            self._event("hello", hello)
            # the trace so far in small events: one json.dumps holds the GIL for its whole length
            # (30 ms for 4000 points), and the control loop must not wait that long
            for k in range(0, len(recent), HISTORY_CHUNK):
                self._event("history", recent[k:k + HISTORY_CHUNK])
                time.sleep(0)  # let the control thread in between
            while True:
                with client.cond:
                    if not client.frames and not client.closed:
                        client.cond.wait(timeout=view.keepalive_s)
                    frame = client.frames.popleft() if client.frames else None
                    closed = client.closed and not client.frames
                if frame is not None:
                    frame["stats"] = view._client_stats(client)
                    self._event("frame", frame)
                    now = time.monotonic()
                    client.sent += 1
                    client.first_send = client.first_send or now
                    client.last_send = now
                elif closed:
                    end = view.publisher.end
                    if end is not None:
                        self._event("end", {"summary": end, "stats": view._client_stats(client)})
                    return
                else:
                    self.wfile.write(b": keep-alive\n\n")  # finds a page that went away
                    self.wfile.flush()
        finally:
            view._disconnect(client)


class _HTTPServer(ThreadingHTTPServer):
    daemon_threads = True  # a page's thread never keeps dmdl from exiting
    allow_reuse_address = False  # a port in use is in use: say so, take another
    view: "ViewServer"

    def handle_error(self, request: Any, client_address: Any) -> None:
        pass  # a page that misbehaves or leaves: nothing to print, nothing to raise


class ViewServer:
    """Serve the live view of ``publisher``'s run on 127.0.0.1.

    Parameters
    ----------
    publisher : the executor's observer (:class:`~dmdl.view.publisher.Publisher`).
    info : the run's description for the page (:func:`dmdl.view.info.run_info`).
    port : the port to listen on, 0 for any free one; a port in use is not fatal:
        :meth:`start` takes a free one and says so in :attr:`notes`.
    fps : the frames per second at most (each page gets at most this many).
    backlog : frames queued for one page before they are merged (and counted as dropped).
    max_points : samples at most in one frame (the rest are coalesced).
    """

    def __init__(self, publisher: Publisher, info: dict[str, Any], *, port: int = 0, fps: float = 30.0,
                 backlog: int = 8, max_points: int = 64, keepalive_s: float = 1.0,
                 history_points: int = 4000) -> None:
        if not (0 <= int(port) <= 65535):
            raise ViewError(f"--view-port: expected a port from 0 to 65535, got {port}")
        if not (fps > 0 and math.isfinite(fps)):
            raise ValueError("ViewServer: fps must be a positive number")
        self.publisher = publisher
        self.info = dict(info)
        self.requested_port = int(port)
        self.fps = float(fps)
        self.backlog = int(backlog)
        self.max_points = int(max_points)
        self.keepalive_s = float(keepalive_s)
        self.notes: list[str] = []
        self.port = 0
        self._httpd: _HTTPServer | None = None
        self._threads: list[threading.Thread] = []
        self._clients: dict[int, _Client] = {}
        self._lock = threading.Lock()
        self._next_id = 0
        self._stop = threading.Event()
        self.connected = threading.Event()
        # what a page that connects late is sent first (bounded): the trace so far, decimated
        # per frame, and the transitions
        self._recent: deque[list[float]] = deque(maxlen=int(history_points))
        self._all_transitions: deque[dict[str, Any]] = deque(maxlen=500)
        self._first: tuple[float, str] | None = None
        self._latest: Sample | None = None
        self._held: list[dict[str, Any]] = []
        self._last_t: float | None = None
        self.frames_built = 0
        self.clients_total = 0
        self._closed_stats: list[dict[str, Any]] = []
        self._done = threading.Event()
        self._end_sent = False

    # -- life cycle ----------------------------------------------------------------------------

    def start(self) -> int:
        """Listen (a busy port: another one, noted) and start the frame thread; the port."""
        try:
            httpd = _HTTPServer((HOST, self.requested_port), _Handler)
        except OSError as exc:
            if self.requested_port == 0:
                raise ViewError(f"cannot listen on {HOST}: {exc.strerror or exc}") from None
            why = "in use" if exc.errno == errno.EADDRINUSE else (exc.strerror or str(exc)).lower()
            try:
                httpd = _HTTPServer((HOST, 0), _Handler)
            except OSError as exc2:
                raise ViewError(f"cannot listen on {HOST}: {exc2.strerror or exc2}") from None
            self.notes.append(f"port {self.requested_port} is {why}; using port {httpd.server_address[1]}")
        httpd.view = self
        self._httpd = httpd
        self.port = int(httpd.server_address[1])
        for name, target in (("dmdl-view-http", self._serve), ("dmdl-view-frames", self._frames)):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)
        return self.port

    @property
    def url(self) -> str:
        return f"http://{HOST}:{self.port}/"

    def _serve(self) -> None:
        assert self._httpd is not None
        try:
            self._httpd.serve_forever(poll_interval=0.1)
        except Exception:  # noqa: BLE001 - the view must not end anything but itself
            pass

    def wait_for_page(self, timeout: float) -> bool:
        """Block until a page has opened the stream (True) or ``timeout`` seconds pass."""
        return self.connected.wait(timeout)

    def flush(self, timeout: float = 2.0) -> None:
        """After :meth:`Publisher.finish`: wait until the last frame is built and the pages'
        backlogs are written (at most ``timeout`` seconds)."""
        self._done.wait(timeout)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                busy = any(c.frames for c in self._clients.values())
            if not busy:
                return
            time.sleep(0.02)

    def close(self) -> None:
        """Stop serving: every page gets the end event (if the run ended) and is let go."""
        self._stop.set()
        with self._lock:
            clients = list(self._clients.values())
        for c in clients:
            c.close()
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
        for th in self._threads:
            th.join(timeout=2.0)

    # -- frames --------------------------------------------------------------------------------

    def _frames(self) -> None:
        period = 1.0 / self.fps
        nxt = time.monotonic()
        try:
            while not self._stop.is_set():
                finished = self.publisher.finished.is_set()
                self._build(final=finished)
                if finished and self.publisher.pending() == 0 and self._end_sent:
                    self._done.set()
                    if self._stop.wait(period):
                        return
                    continue
                nxt += period
                lag = nxt - time.monotonic()
                if lag > 0:
                    self._stop.wait(lag)
                else:
                    nxt = time.monotonic()  # behind: the next frame now, no burst to catch up
        except Exception:  # noqa: BLE001 - the view stops; the run goes on untouched
            self._done.set()

    def _build(self, final: bool = False) -> None:
        samples, trs = self.publisher.drain()
        self._held.extend(trs)
        rows = [[s[0], *s[4], *s[5]] for s in samples]
        if samples:
            if self._first is None:
                self._first = (samples[0][0], samples[0][2])
            self._latest = samples[-1]
            self._last_t = samples[-1][0]
        # a transition goes out with the first sample at or after it (see the module docstring)
        t_last = self._last_t
        out: list[dict[str, Any]] = []
        keep: list[dict[str, Any]] = []
        for tr in self._held:
            if final or (t_last is not None and float(tr["t"]) <= t_last + 1e-12):
                out.append(tr)
            else:
                keep.append(tr)
        self._held = keep
        end = self.publisher.end if final and not self._end_sent else None
        if not samples and not out and end is None:
            return
        dec = _decimate(rows, self.max_points)
        latest = self._latest
        frame: dict[str, Any] = {
            "seq": self.frames_built,
            "t0": samples[0][0] if samples else t_last,
            "t1": samples[-1][0] if samples else t_last,
            "n": len(samples),
            "samples": dec,
            "transitions": out,
            "mode": latest[2] if latest else None,
            "atom": latest[3] if latest else None,
            "j": latest[1] if latest else 0,
        }
        if self._first is not None and self.frames_built == 0:
            frame["first"] = list(self._first)
        if end is not None and not keep and self.publisher.pending() == 0:
            frame["end"] = end  # the run is over: the page says how it ended
            self._end_sent = True
        # under the lock: a page connecting now gets this frame either in its hello or queued
        with self._lock:
            self.frames_built += 1
            self._recent.extend(dec)
            self._all_transitions.extend(out)
            for c in self._clients.values():
                c.push(frame)

    # -- pages ---------------------------------------------------------------------------------

    def asset(self, name: str) -> bytes:
        return resources.files("dmdl.view").joinpath("static", name).read_bytes()

    def _hello(self) -> dict[str, Any]:
        recent = list(self._recent)
        trs = list(self._all_transitions)
        return {"info": self.info, "first": list(self._first) if self._first else None,
                "recent": recent, "transitions": trs, "end": self.publisher.end,
                "fps_max": self.fps}

    def _connect(self) -> tuple[_Client, dict[str, Any]]:
        """A new page and its hello, taken together (no frame is in both, none in neither)."""
        with self._lock:
            self._next_id += 1
            c = _Client(self._next_id, self.backlog, self.max_points)
            self._clients[c.id] = c
            self.clients_total += 1
            hello = self._hello()
        self.connected.set()
        return c, hello

    def _disconnect(self, c: _Client) -> None:
        c.close()
        with self._lock:
            if self._clients.pop(c.id, None) is not None:
                self._closed_stats.append(self._client_stats(c))

    def _client_stats(self, c: _Client) -> dict[str, Any]:
        fps = c.fps()
        p = self.publisher
        return {"client": c.id, "frames_sent": c.sent, "frames_dropped": c.dropped,
                "fps": None if fps is None else round(fps, 2), "samples_published": p.published,
                "samples_dropped": p.dropped_samples, "transitions_dropped": p.dropped_transitions}

    def stats(self) -> dict[str, Any]:
        """The counters: per page (connected or gone) and the publisher's."""
        with self._lock:
            pages = self._closed_stats + [self._client_stats(c) for c in self._clients.values()]
        fps = [s["fps"] for s in pages if s["fps"] is not None]
        return {
            "url": self.url,
            "fps_max": self.fps,
            "frames_built": self.frames_built,
            "pages": len(pages),
            "frames_sent": sum(s["frames_sent"] for s in pages),
            "frames_dropped": sum(s["frames_dropped"] for s in pages),
            "fps": round(min(fps), 2) if fps else None,
            **self.publisher.counters(),
            "per_page": pages,
        }
