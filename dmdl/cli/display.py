"""Live progress of a run: a rich display on a terminal, plain lines otherwise."""

from __future__ import annotations

__all__ = ["make_observer"]

import time
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from dmdl.automaton.executor import Observer


class PlainObserver(Observer):
    """One line per transition (and nothing per sample): readable in logs and pipes."""

    def __init__(self, stream: TextIO):
        self.stream = stream

    def on_transition(self, record: dict[str, Any]) -> None:
        loc = f" (located at {record['t_located']:.4f} s)" if "t_located" in record else ""
        print(f"t = {record['t']:8.3f} s  j = {record['j']:3d}  {record['from']} -> {record['to']}  "
              f"[{record['guard']}]{loc}", file=self.stream, flush=True)


class LiveObserver(Observer):
    """A rich Live panel: progress over the script's duration, atom and mode, key states, u."""

    def __init__(self, stream: TextIO, state_names: list[str], total: float | None, u_max: NDArray,
                 refresh_hz: float = 12.0, link: Any = None):
        from rich.console import Console
        from rich.live import Live

        self.console = Console(file=stream)
        self.state_names = state_names
        self.total = total
        self.u_max = u_max
        self.period = 1.0 / refresh_hz
        self._last = 0.0
        self._events: list[str] = []
        self.link = link
        # the latest sample and transition seen, throttled or not: the final frame is drawn from them
        self._frame: tuple[float, int, str, str, NDArray, NDArray] | None = None
        self.live = Live(console=self.console, refresh_per_second=refresh_hz, transient=False)
        self.live.start()

    def _render(self, t: float, j: int, mode: str, atom: str, x: NDArray, u: NDArray, end: str = "") -> Any:
        from rich.table import Table
        from rich.progress_bar import ProgressBar

        tab = Table.grid(padding=(0, 2))
        tab.add_column(justify="right", style="bold")
        tab.add_column()
        if self.total:
            tab.add_row("time", ProgressBar(total=self.total, completed=min(t, self.total), width=40))
            tab.add_row("", f"{t:7.2f} / {self.total:.2f} s")
        else:
            tab.add_row("time", f"{t:7.2f} s")
        tab.add_row("atom", f"[cyan]{atom}[/]   mode [magenta]{mode}[/]   j = {j}")
        tab.add_row("state", "  ".join(f"{n} {v:+.3f}" for n, v in zip(self.state_names, x)))
        frac = float(np.max(np.abs(u) / self.u_max))
        colour = "red" if frac >= 0.999 else "yellow" if frac > 0.8 else "green"
        tab.add_row("u", f"[{colour}]" + "  ".join(f"{v:+8.3f}" for v in u) + "[/]"
                    + f"   (|u| <= {'/'.join(f'{b:g}' for b in self.u_max)})")
        if self.link is not None:
            lk = self.link() or {}
            lat = lk.get("latency_ms") or {}
            med, p99 = lat.get("median"), lat.get("p99")
            tab.add_row("link", f"latency median {med if med is None else round(med, 3)} ms, p99 "
                        f"{p99 if p99 is None else round(p99, 3)} ms; gaps {lk.get('sample_gaps')}, "
                        f"crc errors {lk.get('crc_errors')}, dropped {lk.get('dropped_frames')}")
        for e in self._events[-4:]:
            tab.add_row("", f"[dim]{e}[/]")
        if end:
            tab.add_row("end", end)
        return tab

    def on_sample(self, t: float, j: int, mode: str, atom: str, x: NDArray, u: NDArray) -> None:
        self._frame = (t, j, mode, atom, x, u)
        now = time.monotonic()
        if now - self._last >= self.period:
            self._last = now
            self.live.update(self._render(t, j, mode, atom, x, u))

    def on_transition(self, record: dict[str, Any]) -> None:
        self._events.append(f"t = {record['t']:.3f} s: {record['from']} -> {record['to']} [{record['guard']}]")
        if self._frame is not None:
            t, _, _, atom, x, u = self._frame
            self._frame = (t, int(record["j"]), str(record["to"]), atom, x, u)

    def final_frame(self, result: Any) -> Any:
        """The display at the end of the run: its time, the last transition's count and mode,
        the final state (a throttled display would otherwise keep the last frame it drew)."""
        t, j, mode, atom, x, u = self._frame or (0.0, 0, "-", "-", np.zeros(len(self.state_names)),
                                                 np.zeros(len(self.u_max)))
        end = ""
        if result is not None:
            t = float(result.duration_s)
            j = int(result.transitions[-1]["j"]) if result.transitions else 0
            x = np.array([result.final_state.get(n, v) for n, v in zip(self.state_names, x)], dtype=float)
            end = _end_text(result)
        return self._render(t, j, mode, atom, x, u, end)

    def close(self, result: Any = None) -> None:
        """Stop the display, first drawing the run's end (``result``: its RunResult, if it ended)."""
        try:
            if result is not None or self._frame is not None:
                self.live.update(self.final_frame(result), refresh=True)
        finally:
            self.live.stop()


def _end_text(result: Any) -> str:
    """How the run ended, for the display's last frame: a cut or a fault says where."""
    from rich.markup import escape

    status = str(getattr(result, "status", ""))
    cut, fault = getattr(result, "cut", None), getattr(result, "fault", None)
    if status == "cut" and cut:
        return f"[yellow]cut[/] by {escape(str(cut['by']))} in atom {escape(str(cut['atom']))} at t = {cut['t']:.3f} s"
    if status == "faulted" and fault:
        return f"[red]faulted[/] {escape('[' + str(fault['kind']) + ']')} {escape(str(fault['message']))}"
    return f"[green]{status}[/]" if status == "completed" else status


def make_observer(stream: TextIO | None, state_names: list[str], total: float | None,
                  u_max: NDArray, link: Any = None) -> Observer:
    """A live display on a terminal, plain transition lines otherwise, nothing for None."""
    if stream is None:
        return Observer()
    if stream.isatty():
        return LiveObserver(stream, state_names, total, u_max, link=link)
    return PlainObserver(stream)


