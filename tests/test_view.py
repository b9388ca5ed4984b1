"""The live view (issue 14, item 4): the publisher, the server, and the page in a real browser.

The publisher and the frame builder are tested by counts (what was published, queued, merged,
dropped), never by timing.  The browser test drives Debian's headless Chromium through
selenium and chromedriver (``/usr/bin/chromium``, ``/usr/bin/chromedriver``; skipped, with the
reason, where either is missing): the page's mode label must go through the run's modes in
order, each change in the frame whose data span holds the run's transition time.

Run by hand (not tests)::

    python tests/test_view.py measure SCRIPT.chor     # frame rate and drops of a run, in Chromium
    python tests/test_view.py screenshot docs/view.png
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
import zlib
from collections import Counter
from importlib import resources
from pathlib import Path

import pytest

from dmdl.automaton.executor import run_plan
from dmdl.checker import check_file
from dmdl.view.info import run_info
from dmdl.view.publisher import Publisher
from dmdl.view.server import STATIC_FILES, ViewServer

ROOT = Path(__file__).resolve().parents[1]
SWINGUP = ROOT / "scripts" / "swingup.chor"
TORUS = ROOT / "scripts" / "torus.chor"
CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"


def _dmdl() -> list[str]:
    script = Path(sys.executable).parent / "dmdl"
    return [str(script)] if script.is_file() else [sys.executable, "-m", "dmdl"]


def _plan(path: Path):
    res = check_file(path)
    assert res.ok and res.plan is not None, res.render()
    return res.plan


def _get(url: str, host: str | None = None) -> tuple[int, str, bytes]:
    req = urllib.request.Request(url, headers={"Host": host} if host else {})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.headers.get("Content-Type", ""), r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.headers.get("Content-Type", ""), exc.read()


# -- the publisher ------------------------------------------------------------------------------


def test_the_publisher_is_bounded_keeps_the_newest_and_counts_what_it_drops():
    import numpy as np

    pub = Publisher(max_samples=50, max_transitions=4)
    for k in range(1000):
        pub.on_sample(k * 0.001, 0, "m", "a", np.array([k, -k], dtype=float), np.array([0.5]))
    for k in range(10):
        pub.on_transition({"t": k, "j": k, "from": "a", "to": "b", "guard": "g"})
    assert pub.published == 1000 and pub.pending() == 50
    assert pub.dropped_samples == 1000 - 50
    assert pub.dropped_transitions == 10 - 4
    samples, trs = pub.drain()
    # what is left is the newest, in order: the oldest fell out
    assert [s[4][0] for s in samples] == list(range(950, 1000))
    assert [t["j"] for t in trs] == [6, 7, 8, 9]
    assert pub.pending() == 0 and pub.drain() == ([], [])


def test_a_view_that_never_reads_neither_stops_nor_changes_the_run():
    # the producer is the real executor at full speed; the consumer never drains at all
    plan = _plan(SWINGUP)
    plain = run_plan(plan)
    pub = Publisher(max_samples=64)
    seen = run_plan(plan, observer=pub)
    assert seen.to_dict() == plain.to_dict()
    assert pub.published == seen.samples == plain.samples
    assert pub.pending() == 64 and pub.dropped_samples == seen.samples - 64
    assert pub.transitions_published == len(seen.transitions)


def _fake_server(backlog: int = 3, max_points: int = 8) -> tuple[Publisher, ViewServer]:
    pub = Publisher()
    plan = _plan(TORUS)
    return pub, ViewServer(pub, run_info(plan, script="torus.chor"), backlog=backlog, max_points=max_points)


def _publish(pub: Publisher, t0: int, n: int, dt: float = 0.01) -> None:
    import numpy as np

    for k in range(t0, t0 + n):
        pub.on_sample(round(k * dt, 9), 0, "m", "a", np.array([k * dt, 0.0]), np.array([0.0, 0.0]))


def test_a_page_that_falls_behind_gets_merged_frames_counted_and_keeps_every_transition():
    pub, srv = _fake_server(backlog=3, max_points=8)
    client, hello = srv._connect()
    assert hello["transitions"] == [] and hello["recent"] == []
    built = 0
    for k in range(20):  # the page reads nothing while 20 frames are built
        _publish(pub, 10 * k, 10)
        pub.on_transition({"t": round((10 * k + 5) * 0.01, 9), "j": k + 1, "from": "a", "to": f"m{k}", "guard": "g"})
        _publish(pub, 10 * k + 10, 0)
        srv._build()
        built += 1
    assert srv.frames_built == built == 20
    assert len(client.frames) == 3  # its backlog, not more
    assert client.dropped == built - 3
    frames = list(client.frames)
    # every transition is still there, in order, each inside its frame's data span
    assert [t["to"] for f in frames for t in f["transitions"]] == [f"m{k}" for k in range(20)]
    for f in frames:
        assert all(f["t0"] <= t["t"] <= f["t1"] for t in f["transitions"])
        assert len(f["samples"]) <= 8 and f["samples"][-1][0] == f["t1"]  # coalesced, the latest kept
    assert sum(f["n"] for f in frames) == 200
    # a page that connects now is sent the run so far (bounded) and nothing twice
    _, late = srv._connect()
    assert [t["to"] for t in late["transitions"]] == [f"m{k}" for k in range(20)]


def test_a_transition_waits_for_the_sample_that_follows_it():
    # the executor records a transition just before the sample at its time: a frame built in
    # between must not carry the transition without its sample
    pub, srv = _fake_server()
    client, _ = srv._connect()
    _publish(pub, 0, 5)  # t = 0 .. 0.04
    pub.on_transition({"t": 0.05, "j": 1, "from": "a", "to": "b", "guard": "g"})
    srv._build()
    assert client.frames[-1]["transitions"] == [] and client.frames[-1]["t1"] == 0.04
    _publish(pub, 5, 3)  # t = 0.05 ..
    srv._build()
    f = client.frames[-1]
    assert [t["to"] for t in f["transitions"]] == ["b"] and f["t0"] == 0.05
    # at the run's end a transition with no sample after it (-> end) goes out with the end
    pub.on_transition({"t": 0.08, "j": 2, "from": "b", "to": "end", "guard": "g"})
    pub.finish({"status": "completed"})
    srv._build(final=True)
    f = client.frames[-1]
    assert [t["to"] for t in f["transitions"]] == ["end"] and f["end"] == {"status": "completed"}


# -- the server ---------------------------------------------------------------------------------


@pytest.fixture
def server():
    pub, srv = _fake_server()
    srv.start()
    yield pub, srv
    srv.close()


def test_the_page_and_its_assets_are_served_from_the_installed_package(server):
    _, srv = server
    for path, (name, ctype) in STATIC_FILES.items():
        code, got_type, body = _get(srv.url.rstrip("/") + path)
        assert code == 200 and got_type == ctype
        assert body == resources.files("dmdl.view").joinpath("static", name).read_bytes()
    page = resources.files("dmdl.view").joinpath("static", "index.html").read_text()
    # offline: nothing is loaded from anywhere but this server
    for text in (page, resources.files("dmdl.view").joinpath("static", "view.js").read_text()):
        assert "http://" not in text.replace("127.0.0.1", "") and "https://" not in text
    assert 'id="mode"' in page
    code, _, body = _get(srv.url + "info")
    assert code == 200 and json.loads(body)["plant"] == "torus"
    assert _get(srv.url + "../../etc/passwd")[0] == 404
    assert _get(srv.url + "view.py")[0] == 404


SERVE_FROM_WHEEL = r"""
import sys, time, dmdl
from pathlib import Path
assert str(Path(dmdl.__file__).resolve()).startswith(sys.argv[1]), dmdl.__file__
from dmdl.view.publisher import Publisher
from dmdl.view.server import ViewServer
srv = ViewServer(Publisher(), {"plant": "none"})
srv.start()
print(srv.port, flush=True)
sys.stdin.read()
srv.close()
"""


@pytest.mark.slow
def test_an_installed_wheel_serves_the_page_it_ships(tmp_path, built_wheel):
    import zipfile

    wheel = built_wheel
    target = tmp_path / "site"
    with zipfile.ZipFile(wheel) as z:
        shipped = {n: z.read(n) for n in z.namelist() if n.startswith("dmdl/view/static/")}
        z.extractall(target)
    assert set(shipped) == {f"dmdl/view/static/{name}" for name, _ in STATIC_FILES.values()}
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(target)
    proc = subprocess.Popen([sys.executable, "-c", SERVE_FROM_WHEEL, str(target.resolve())], cwd=tmp_path, env=env,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        port = int(proc.stdout.readline() or 0)
        assert port, proc.stderr.read() if proc.stderr else ""
        for path, (name, _) in STATIC_FILES.items():
            code, _, body = _get(f"http://127.0.0.1:{port}{path}")
            assert code == 200 and body == shipped[f"dmdl/view/static/{name}"]
    finally:
        proc.communicate(input="", timeout=30)
    assert proc.returncode == 0


def test_the_server_listens_on_127_0_0_1_only_and_answers_to_local_names_only(server):
    _, srv = server
    assert srv._httpd is not None and srv._httpd.server_address[0] == "127.0.0.1"
    # another loopback address of this machine: nothing listens there
    with socket.socket() as s:
        s.settimeout(2)
        assert s.connect_ex(("127.0.0.2", srv.port)) != 0
    # a page from another site whose name resolves here (DNS rebinding) is refused
    assert _get(srv.url, host=f"evil.example:{srv.port}")[0] == 403
    assert _get(srv.url, host=f"localhost:{srv.port}")[0] == 200


def test_a_busy_port_is_not_fatal():
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        pub, srv = _fake_server()
        srv.requested_port = port
        srv.start()
        try:
            assert srv.port != port and srv.port > 0
            assert srv.notes == [f"port {port} is in use; using port {srv.port}"]
            assert _get(srv.url)[0] == 200
        finally:
            srv.close()


class _Stream:
    """A Server-Sent Events reader on a socket that sent ``GET /stream``."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        buf = b""
        while b"\r\n\r\n" not in buf:
            chunk = sock.recv(65536)
            assert chunk, "no response"
            buf += chunk
        head, self.buf = buf.split(b"\r\n\r\n", 1)
        assert head.startswith(b"HTTP/1.1 200") and b"Content-Type: text/event-stream" in head, head

    def read(self, want: int) -> list[tuple[str, dict]]:
        events: list[tuple[str, dict]] = []
        while len(events) < want:
            while b"\n\n" not in self.buf:
                chunk = self.sock.recv(65536)
                assert chunk, "the stream ended"
                self.buf += chunk
            block, self.buf = self.buf.split(b"\n\n", 1)
            lines = block.decode().split("\n")
            kind = next((l[7:] for l in lines if l.startswith("event: ")), None)
            data = next((l[6:] for l in lines if l.startswith("data: ")), None)
            if kind and data:
                events.append((kind, json.loads(data)))
        return events


def _read_events(sock: socket.socket, want: int) -> list[tuple[str, dict]]:
    """The first ``want`` events of a fresh stream."""
    return _Stream(sock).read(want)


def _open_stream(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    s.sendall(f"GET /stream HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
    return s


def test_a_page_that_disconnects_mid_stream_leaves_the_producer_and_the_server_untouched(server):
    pub, srv = server
    errors: list[BaseException] = []
    old_hook = threading.excepthook
    threading.excepthook = lambda args: errors.append(args.exc_value)  # type: ignore[assignment]
    try:
        s = _open_stream(srv.port)
        _publish(pub, 0, 10)
        events = _read_events(s, 2)
        assert [k for k, _ in events] == ["hello", "frame"]
        # gone at once, with a reset (SO_LINGER 0): the handler's next write fails
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        s.close()
        before = pub.published
        for k in range(1, 40):  # the producer goes on: every sample is taken, none blocks
            _publish(pub, 10 * k, 10)
            time.sleep(0.01)
        assert pub.published == before + 390
        # the server still serves: a new page gets the run so far
        s2 = _open_stream(srv.port)
        (kind, hello), (kind2, history) = _read_events(s2, 2)
        assert kind == "hello" and kind2 == "history" and history  # the trace so far
        s2.close()
        deadline = time.monotonic() + 10
        while len(srv._clients) and time.monotonic() < deadline:  # both handlers end by themselves
            _publish(pub, 1000, 1)
            time.sleep(0.05)
        assert not srv._clients
        assert srv.stats()["pages"] == 2
    finally:
        threading.excepthook = old_hook
    assert errors == []


def test_dmdl_run_view_on_a_busy_port_with_a_page_that_leaves_changes_neither_the_run_nor_its_exit_code(tmp_path):
    base = [*_dmdl(), "run", str(TORUS), "--until", "2", "--json"]
    plain = subprocess.run(base, capture_output=True, text=True, timeout=120)
    assert plain.returncode == 4, plain.stderr  # cut by --until
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        proc = subprocess.Popen([*base, "--view", "--view-port", str(port), "--view-wait", "60",
                                 "--view-linger", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert proc.stderr is not None
        lines = []
        while not (lines and lines[-1].startswith("view: http")):
            line = proc.stderr.readline()
            assert line, "".join(lines)
            lines.append(line)
        assert f"dmdl run: warning: --view-port port {port} is in use; using port" in lines[0]
        url = lines[-1].split()[1]
        view_port = int(url.rsplit(":", 1)[1].strip("/"))
        assert view_port != port
        s = _open_stream(view_port)
        assert [k for k, _ in _read_events(s, 3)] == ["hello", "frame", "frame"]
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        s.close()  # the page leaves mid-run
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 4, err
    with_view = json.loads(out)
    view = with_view.pop("view")
    assert with_view == json.loads(plain.stdout)
    assert view["pages"] == 1 and view["published"] == with_view["samples"]
    assert "Traceback" not in err


def test_dmdl_repl_view_streams_the_sessions_transitions():
    import re

    proc = subprocess.Popen([*_dmdl(), "repl", str(SWINGUP), "--json", "--view", "--view-linger", "1"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None and proc.stdin is not None and proc.stdout is not None
    line = proc.stderr.readline()
    assert line.startswith("view: http://127.0.0.1:"), line
    port = int(line.split(":")[-1].strip().strip("/"))
    s = _open_stream(port)
    stream = _Stream(s)
    (kind, hello), = stream.read(1)
    info = hello["info"]
    assert kind == "hello" and info["kind"] == "repl" and info["plant"] == "rotary_pendulum"
    # the session never ends by itself: no end node, no total time
    assert info["duration_s"] is None and all(e["dst"] != "end" for e in info["graph"]["edges"])
    proc.stdin.write("pump, balance\n")
    proc.stdin.close()
    reply = json.loads(proc.stdout.readline())
    assert reply["ok"], reply
    # what the page was sent: the hello's transitions, then every frame's, to the end
    streamed = [t["to"] for t in hello["transitions"]]
    while True:
        kind, data = stream.read(1)[0]
        if kind == "frame":
            streamed += [t["to"] for t in data["transitions"]]
            if "end" in data:
                break
    s.close()
    proc.stdout.read()
    err = proc.stderr.read()
    assert proc.wait(timeout=60) == 0, err
    said = re.findall(r"-> (\S+) \[", reply["message"])  # the REPL's own transition lines
    assert said and streamed[:len(said)] == said
    assert streamed[len(said):] == ["safe"]  # the session's end: a safe stop
    assert "view: " in err and "Traceback" not in err


def test_view_wait_starts_the_run_without_a_page_at_its_limit_and_ctrl_c_while_waiting_runs_nothing():
    import signal

    base = [*_dmdl(), "run", str(TORUS), "--until", "1", "--view", "--view-linger", "0"]
    r = subprocess.run([*base, "--view-wait", "0.5"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 4, r.stderr  # the run's own code: cut by --until
    assert "view: no page opened the view within 0.5 s; starting anyway" in r.stderr
    assert "CUT by --until 1 s" in r.stdout
    proc = subprocess.Popen([*base, "--view-wait", "inf"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    while "view: waiting for a page" not in (line := proc.stderr.readline()):
        assert line, "no waiting message"
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert out == "" and "Traceback" not in err


def test_view_flags_are_checked():
    for bad in (["--view-port", "70000"], ["--view-port", "x"], ["--view-linger", "-1"], ["--view-linger", "nan"]):
        r = subprocess.run([*_dmdl(), "run", str(TORUS), "--view", *bad], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "error" in r.stderr and "Traceback" not in r.stderr, (bad, r.stderr)


# -- the page in a real browser -----------------------------------------------------------------


def _png_pixels(data: bytes) -> list[tuple[int, ...]]:
    """The pixels of an 8-bit RGB or RGBA, non-interlaced PNG (what Chromium writes)."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, head = 8, b"", None
    while pos < len(data):
        (n,), kind = struct.unpack(">I", data[pos:pos + 4]), data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + n]
        pos += 12 + n
        if kind == b"IHDR":
            head = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
    assert head is not None
    w, h, depth, ctype, _, _, interlace = head
    assert depth == 8 and ctype in (2, 6) and interlace == 0, head
    bpp = 3 if ctype == 2 else 4
    raw = zlib.decompress(idat)
    stride = w * bpp
    prev = bytearray(stride)
    pixels: list[tuple[int, ...]] = []
    for y in range(h):
        f = raw[y * (stride + 1)]
        line = bytearray(raw[y * (stride + 1) + 1:(y + 1) * (stride + 1)])
        for i in range(stride):
            a = line[i - bpp] if i >= bpp else 0
            b = prev[i]
            c = prev[i - bpp] if i >= bpp else 0
            if f == 1:
                line[i] = (line[i] + a) & 255
            elif f == 2:
                line[i] = (line[i] + b) & 255
            elif f == 3:
                line[i] = (line[i] + (a + b) // 2) & 255
            elif f == 4:
                p = a + b - c
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                line[i] = (line[i] + (a if pa <= pb and pa <= pc else b if pb <= pc else c)) & 255
        pixels.extend(tuple(line[i:i + 3]) for i in range(0, stride, bpp))
        prev = line
    return pixels


def _browser():
    """A headless Chromium driven by chromedriver (Debian's packages); never a download."""
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not (os.path.exists(p) or shutil.which(Path(p).name))]
    if missing:
        pytest.skip(f"the browser test needs Debian's chromium and chromium-driver: {', '.join(missing)} not found")
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium (the test extra) is not installed")
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM if os.path.exists(CHROMIUM) else shutil.which("chromium")
    for a in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
              "--disable-background-networking", "--disable-component-update", "--disable-sync",
              "--disable-dev-shm-usage", "--window-size=1200,1000", "--hide-scrollbars"):
        opts.add_argument(a)
    profile = tempfile.mkdtemp(prefix="dmdl-chromium-")
    opts.add_argument(f"--user-data-dir={profile}")
    driver_path = CHROMEDRIVER if os.path.exists(CHROMEDRIVER) else shutil.which("chromedriver")
    driver = webdriver.Chrome(service=Service(driver_path), options=opts)
    return driver, profile


def _run_in_browser(script: Path, extra: list[str], screenshot: Path | None = None) -> dict:
    """Run ``dmdl run SCRIPT --view --json`` with Chromium on the page from the start; the
    run's summary, the page's mode log and counters, the page's final mode label."""
    driver, profile = _browser()
    try:
        # from the repository's root, so that the page names scripts/... as a user would
        name = str(script.relative_to(ROOT)) if script.is_relative_to(ROOT) else str(script)
        proc = subprocess.Popen([*_dmdl(), "run", name, "--json", "--view", "--view-wait", "60",
                                 "--view-linger", "3", *extra], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert proc.stderr is not None and proc.stdout is not None
        lines: list[str] = []
        while not (lines and lines[-1].startswith("view: http")):
            line = proc.stderr.readline()
            assert line, "no view URL: " + "".join(lines)
            lines.append(line)
        driver.get(lines[-1].split()[1])
        # the run starts once the page has opened the stream; wait for its summary
        out, err = proc.communicate(timeout=600)
        summary = json.loads(out)
        end = time.monotonic() + 10
        while not driver.execute_script("return window.dmdlStats && window.dmdlStats.ended") and time.monotonic() < end:
            time.sleep(0.1)
        page = {
            "log": driver.execute_script("return window.dmdlModeLog"),
            "stats": driver.execute_script("return window.dmdlStats"),
            "label": driver.find_element("id", "mode").text,
            "counters": driver.find_element("id", "counters").text,
        }
        if screenshot is not None:
            driver.save_screenshot(str(screenshot))
        return {"code": proc.returncode, "summary": summary, "stderr": err, "page": page}
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


@pytest.mark.slow
def test_the_page_in_chromium_goes_through_the_runs_modes_at_its_transition_times(tmp_path):
    shot = tmp_path / "view.png"
    r = _run_in_browser(SWINGUP, ["--until", "9"], screenshot=shot)
    assert r["code"] == 4, r["stderr"]  # cut by --until 9, in balance
    summary, page = r["summary"], r["page"]
    trs = summary["transitions"]
    assert len(trs) >= 2
    log = page["log"]
    assert all(e["live"] for e in log), "the page opened before the run: nothing replayed"
    # the label's modes: the first atom's mode, then every transition's target, in order
    assert [e["mode"] for e in log] == [summary["atoms"][0]["name"]] + [t["to"] for t in trs]
    assert log[0]["t"] == 0.0
    dt = 1.0 / 60.0  # the script's rate
    for e, t in zip(log[1:], trs):
        assert e["t"] == pytest.approx(t["t"], abs=1e-9)
        # the label changed in the frame whose data span holds the transition
        assert e["t0"] - 1e-9 <= t["t"] <= e["t1"] + dt, (e, t)
    assert page["label"] == trs[-1]["to"]
    stats = page["stats"]
    view = summary["view"]
    assert stats["frames"] >= 1 and stats["ended"]
    assert stats["framesDropped"] == view["frames_dropped"] and stats["samplesDropped"] == view["dropped_samples"]
    assert view["published"] == summary["samples"]
    # the screenshot is a picture, not a blank page
    pixels = _png_pixels(shot.read_bytes())
    counts = Counter(pixels)
    assert len(counts) >= 16, len(counts)
    assert counts.most_common(1)[0][1] < 0.9 * len(pixels)


# -- by hand --------------------------------------------------------------------------------------


def _main(argv: list[str]) -> int:
    if len(argv) == 2 and argv[0] == "measure":
        t0 = time.monotonic()
        r = _run_in_browser(Path(argv[1]), [])
        print(f"wall time, Chromium's start to its last read: {time.monotonic() - t0:.1f} s")
        v, s = r["summary"]["view"], r["page"]["stats"]
        print(json.dumps({"exit": r["code"], "server": v, "page": {k: s.get(k) for k in
                          ("frames", "fpsAvg", "framesDropped", "samplesDropped", "seqGaps")},
                          "samples": r["summary"]["samples"]}, indent=2))
        return 0
    if len(argv) == 2 and argv[0] == "screenshot":
        tmp = Path(tempfile.mkdtemp()) / "shot.png"
        _run_in_browser(SWINGUP, ["--until", "9"], screenshot=tmp)
        shutil.copy(tmp, argv[1])
        print(argv[1])
        return 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
