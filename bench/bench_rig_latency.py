"""Host latency of the rig loop: SAMPLE received to COMMAND sent, per cycle (run by hand).

    python bench/bench_rig_latency.py                 # 50, 200, 1000 Hz; 10 s each; 3 loops
    python bench/bench_rig_latency.py --seconds 5 --rates 1000 --loops direct --devices light

The device runs in its own process (so that it does not share the host's interpreter lock) on
a pseudo-terminal with a fast link: no baud throttling, no added latency, no faults.  Two devices:

* ``emulator``: ``dmdl rig-emulator --pty --rate RATE`` (the RigEmulator: RK45 with rtol 1e-9
  between events, three threads).  On a loaded machine it cannot hold 1 kHz: it skips ticks
  and its SAMPLEs jitter by several ms, so the host watchdog (3 periods = 3 ms) stops the run;
* ``light``: :func:`serve_light` below, one thread, the same protocol, the rotary pendulum
  advanced by one RK4 step per tick and ticks kept by a busy wait: a device that keeps 1 kHz,
  so that the host's own latency can be measured there.

The host is one of three loops, all measuring with the numbers
:class:`dmdl.io.rig.RigBackend` records itself (``link_stats()["latency_ms"]``: from the moment
a SAMPLE's frame is decoded to the moment the COMMAND's bytes are written):

* ``direct``: ``RigBackend`` and an LQR hold about the hanging equilibrium, nothing else
  (``u = controller(t, x); t, x = rig.step(u)``);
* ``executor``: the same hold as a script, run by :class:`dmdl.automaton.executor.Executor`
  (invariant and guard checks, saturation), without log or display;
* ``cli``: ``dmdl run HOLD.chor --device PATH --json --log run.csv`` in a subprocess: what a
  user runs, with a log row written and flushed in every cycle.

The target is a p99 below 1 ms at 1 kHz.  The figures depend on the machine and its load (the
load average is printed); every row says how many cycles it used.
"""

from __future__ import annotations

__all__ = ["hold_script", "Emulator", "serve_light", "bench_direct", "bench_executor", "bench_cli", "main"]

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

HOLD = """\
# bench: hold the hanging rotary pendulum at {rate} Hz
plant rotary_pendulum
  input |u| <= 20 rad/s^2
  rate {rate} Hz
  start at down

point down = {{theta2: pi}}
atom rest = hold down with lqr(Q = diag(1, 1, 10, 1))

run rest for {seconds} s
"""


def hold_script(directory: Path, rate: int, seconds: float) -> Path:
    """Write the hold script for ``rate`` Hz lasting ``seconds`` s; return its path."""
    path = directory / f"hold_{rate}hz.chor"
    path.write_text(HOLD.format(rate=rate, seconds=seconds))
    return path


class Emulator:
    """A device subprocess on a pty; ``path`` is its /dev/pts/N (the first line it prints).

    ``device="emulator"``: ``dmdl rig-emulator --pty --rate RATE``; ``"light"``: this file's
    :func:`serve_light`.
    """

    def __init__(self, rate: int, device: str = "emulator") -> None:
        if device == "emulator":
            cmd = [sys.executable, "-m", "dmdl", "rig-emulator", "--pty", "--rate", str(rate)]
        else:
            cmd = [sys.executable, str(Path(__file__).resolve()), "--serve-light", str(rate)]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        assert self.proc.stdout is not None
        self.path = self.proc.stdout.readline().strip()
        if not self.path.startswith("/dev/"):
            self.close()
            raise RuntimeError(f"rig-emulator did not print a pty path (got {self.path!r})")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def __enter__(self) -> Emulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve_light(rate: int) -> int:
    """A minimal single-threaded rig protocol v1 device on a pty, until SIGINT/SIGTERM.

    HELLO: INFO (1 channel, 12 bits, ``rate`` Hz, watchdog 100 ms, u_max 20), then a SAMPLE
    per tick; ARM/DISARM: ACK, armed flag; COMMAND: the input held until the next tick
    (clamped to u_max).  The rotary pendulum (its catalogue model) takes one RK4 step of a
    period per tick; disarmed, the input is 0.  No watchdog, no limits: a timing source only.
    """
    import tty

    import numpy as np

    from dmdl.io.framing import FrameDecoder
    from dmdl.io.protocol import ARM, COMMAND, DISARM, HELLO, Ack, Info, Sample, SeqCounter, angle_to_counts, decode, encode
    from dmdl.plants import load

    plant = load("rotary_pendulum")
    u_max, period = 20.0, 1.0 / rate
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    print(os.ttyname(slave), flush=True)
    stop = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.append(1))
    dec, seq = FrameDecoder(), SeqCounter()
    x, u, armed, streaming = plant.equilibrium("down").astype(float), 0.0, False, False

    def send(msg: Any) -> None:
        try:
            os.write(master, encode(msg, seq.next()))
        except OSError:
            pass

    def rk4(x: Any, uu: float) -> Any:
        f, h, v = plant.f, period, np.array([uu])
        k1 = f(x, v)
        k2 = f(x + 0.5 * h * k1, v)
        k3 = f(x + 0.5 * h * k2, v)
        k4 = f(x + h * k3, v)
        return x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)

    t0 = time.monotonic()
    k = 1
    while not stop:
        tick = t0 + k * period
        while (now := time.monotonic()) < tick:  # read the host until the tick
            try:
                data = os.read(master, 4096)
            except (BlockingIOError, OSError):
                data = b""
            for body in dec.feed(data):
                try:
                    _, msg = decode(body)
                except ValueError:
                    continue
                if msg.TYPE == HELLO:
                    send(Info(1, 1, 12, 0, rate, 100, u_max, "bench-light"))
                    streaming = True
                elif msg.TYPE == ARM:
                    armed, u = True, 0.0
                    send(Ack(ARM))
                elif msg.TYPE == DISARM:
                    armed, u = False, 0.0
                    send(Ack(DISARM))
                elif msg.TYPE == COMMAND and armed:
                    u = min(u_max, max(-u_max, float(msg.u)))
            if not data and tick - now > 0.0005:
                time.sleep(0.0002)
        x = rk4(x, u if armed else 0.0)
        if streaming:
            t_us = int(round((tick - t0) * 1e6)) & 0xFFFFFFFF
            send(Sample(t_us, 1 if armed else 0, float(x[0]), float(x[1]), (angle_to_counts(float(x[2]), 12),)))
        k += 1
        if time.monotonic() > t0 + (k + 1) * period:  # overran: skip, as a board would
            k = int((time.monotonic() - t0) / period) + 1
    return 0


def _plan(script: Path) -> Any:
    from dmdl.checker import check_file

    result = check_file(script)
    if not result.ok or result.plan is None:
        raise RuntimeError(result.render())
    return result.plan


def bench_direct(path: str, script: Path, seconds: float) -> dict[str, Any]:
    """RigBackend and the hold's controller in a bare loop for ``seconds`` of device time."""
    from dmdl.io.rig import RigBackend

    plan = _plan(script)
    ctrl = plan.atoms[0].make_controller()
    rig = RigBackend(path, plan.plant, rate_hz=plan.rate_hz, u_max=float(plan.u_max[0]))
    with rig:
        rig.open()
        t0, x = rig.start()
        ctrl.reset(0.0, x)
        t = 0.0
        while t < seconds:
            t_dev, x = rig.step(ctrl(t, x))
            t = t_dev - t0
        rig.stop()
        return rig.link_stats()


def bench_executor(path: str, script: Path, seconds: float) -> dict[str, Any]:
    """The hold script run by the Executor on RigBackend, no log and no display."""
    from dmdl.automaton.executor import Executor
    from dmdl.io.rig import RigBackend

    plan = _plan(script)
    rig = RigBackend(path, plan.plant, rate_hz=plan.rate_hz, u_max=float(plan.u_max[0]))
    rig.open()
    res = Executor(plan, rig).run()
    if res.status != "completed":
        raise RuntimeError(f"executor run {res.status}: {res.fault}")
    assert res.link is not None
    return res.link


def bench_cli(path: str, script: Path, seconds: float) -> dict[str, Any]:
    """``dmdl run SCRIPT --device PATH --json --log`` in a subprocess."""
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.run(
            [sys.executable, "-m", "dmdl", "run", str(script), "--device", path, "--json",
             "--log", str(Path(tmp) / "run.csv")],
            cwd=ROOT, capture_output=True, text=True, timeout=seconds + 60,
        )
    if proc.returncode != 0:
        raise RuntimeError(f"dmdl run exited {proc.returncode}: {proc.stderr.strip()[-500:]}")
    return json.loads(proc.stdout)["link"]


LOOPS = {"direct": bench_direct, "executor": bench_executor, "cli": bench_cli}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rates", type=int, nargs="+", default=[50, 200, 1000], help="emulated sample rates (Hz)")
    ap.add_argument("--seconds", type=float, default=10.0, help="device time per row (s)")
    ap.add_argument("--loops", nargs="+", choices=list(LOOPS), default=list(LOOPS), help="host loops to measure")
    ap.add_argument("--devices", nargs="+", choices=["emulator", "light"], default=["emulator", "light"],
                    help="device processes to measure against")
    ap.add_argument("--serve-light", type=int, metavar="RATE", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.serve_light:
        return serve_light(args.serve_light)

    print(f"host latency, SAMPLE received -> COMMAND sent (RigBackend.link_stats); pty, unthrottled link; "
          f"{args.seconds:g} s per row; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPU(s)")
    head = f"{'rate':>6} {'device':>9} {'loop':>9} {'cycles':>7} {'median ms':>10} {'p99 ms':>8} {'max ms':>8} {'late':>5} {'gaps':>5}  p99 < 1 ms"
    print(head)
    print("-" * len(head))
    with tempfile.TemporaryDirectory() as tmp:
        for rate in args.rates:
            script = hold_script(Path(tmp), rate, args.seconds)
            for device in args.devices:
                for loop in args.loops:
                    t_wall = time.monotonic()
                    with Emulator(rate, device) as emu:
                        try:
                            lk = LOOPS[loop](emu.path, script, args.seconds)
                        except Exception as exc:  # noqa: BLE001 - a bench row that fails says why
                            print(f"{rate:>6} {device:>9} {loop:>9}  failed: {str(exc)[:150]}", flush=True)
                            continue
                    lat = lk["latency_ms"]
                    ok = "yes" if lat["p99"] < 1.0 else "NO"
                    print(f"{rate:>6} {device:>9} {loop:>9} {lk['commands_sent']:>7} {lat['median']:>10.3f} "
                          f"{lat['p99']:>8.3f} {lat['max']:>8.3f} {lk['late_samples']:>5} {lk['sample_gaps']:>5}  {ok}"
                          f"   ({time.monotonic() - t_wall:.1f} s wall)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
