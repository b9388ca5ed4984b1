"""Animations of a run (the ``plot`` extra): the plant drawn as it moves, at real speed.

One frame shows, left, the plant: the rotary arm and its link(s) in perspective (the arm turns
in the horizontal plane, each link swings in the vertical plane across the arm's tip), the cart
and its pole(s) on the track, the damped pendulum (2.5), the torus as a point on its unwrapped
square; above it the time, the atom and the mode.  Right, the link's phase portrait traced as
far as the frame's time over each hold's region (the static figure's phase panel,
:func:`dmdl.automaton.plot.phase_panel`), and below it each input as a bar against its bound.
A plant dmdl has no drawing for gets its states as bars.

Frames are 30 a second of the run's time (``fps``, ``speed``), whatever its sample rate: each
shows the latest sample at or before its time.  Only what moves is redrawn: the figure is drawn
once without the moving artists, and each frame restores that background and draws them on it
(blitting), then hands the pixels to the writer:

* ``.gif``: Pillow, streamed frame by frame on one palette, each frame only the rectangle that
  changed since the previous one; GIF delays are whole centiseconds, so they alternate (3, 3, 4
  cs at 30 fps) to keep real speed.
* ``.mp4``: ffmpeg (H.264), fed raw frames on a pipe; it must be on PATH
  (:class:`AnimationToolMissing` otherwise, raised before any work).
* ``.png``: one frame (``frame_at``), e.g. for a README.

The files carry dmdl's mark (the GIF's comment, the MP4's ``comment`` tag) so that the next
animation may replace them; anything else is refused without ``force`` (:mod:`dmdl.io.outputs`).
"""

from __future__ import annotations

__all__ = ["animation_path", "animate", "animate_run", "frame_indices", "AnimationInfo", "AnimationToolMissing",
           "FORMATS", "link_lengths"]

import math
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dmdl import __version__
from dmdl.automaton.plot import (PlotPathError, Trace, _need_matplotlib, mode_colours, phase_panel, plot_path,
                                 save_figure, units)
from dmdl.errors import DmdlError
from dmdl.io.outputs import MARK, OutputError, check_output, open_output

FORMATS = (".gif", ".mp4", ".png")
_MARK = f"{MARK} {__version__} animation".encode()


class AnimationToolMissing(DmdlError, FileNotFoundError):
    """The tool a format needs (ffmpeg for MP4) is not installed."""


@dataclass(frozen=True)
class AnimationInfo:
    """What :func:`animate` wrote: the file, its frames, the run time they cover (seconds) and
    the playing time (seconds), the frame size in pixels and the file's size in bytes."""

    path: Path
    frames: int
    run_time: float
    play_time: float
    width: int
    height: int
    bytes: int


def animation_path(path: str | Path, *, force: bool = False) -> Path:
    """Check before any work that an animation can be written to ``path``: a known format
    (:data:`FORMATS`), matplotlib, ffmpeg on PATH for ``.mp4``, a writable place, and no file
    there dmdl did not write (unless ``force``).  Raises :class:`PlotPathError`,
    :class:`AnimationToolMissing` or :class:`~dmdl.automaton.plot.PlotUnavailable`."""
    _need_matplotlib()
    out = Path(path)
    suffix = out.suffix.lower()
    if out.is_dir() or str(path).endswith((os.sep, "/")):
        raise PlotPathError(f"cannot write the animation to {path}: it is a directory")
    if suffix not in FORMATS:
        raise PlotPathError(f"cannot write the animation to {out}: expected a .gif or .mp4 file (or .png for one "
                            f"frame), got {suffix or 'no suffix'!r}")
    if suffix == ".png":
        return plot_path(out, force=force)
    if suffix == ".mp4" and _ffmpeg() is None:
        raise AnimationToolMissing(f"cannot write {out}: an MP4 needs ffmpeg, which is not on PATH; install it "
                                   "(apt install ffmpeg, brew install ffmpeg) or write a .gif")
    if not out.parent.is_dir():
        raise PlotPathError(f"cannot write the animation to {out}: the directory {out.parent} does not exist")
    try:
        check_output(out, "plot", force=force, what="picture or animation")
    except OutputError as exc:
        raise PlotPathError(str(exc)) from None
    return out


def _ffmpeg() -> str | None:
    return shutil.which("ffmpeg")


# -- drawing the plant -----------------------------------------------------------------------------


def link_lengths(plant: Any) -> list[float]:
    """The drawn lengths of a plant's arm and links, from its parameters: the arm ``L1``, a
    link ``L2`` when the model has it, else ``1.5 I / ml``, a uniform rod's length from its
    inertia about the pivot and first moment (``I = m l^2 / 3``, ``ml = m l / 2``)."""
    p = plant.params

    def rod(i: str, ml: str, fallback: float) -> float:
        if i in p and ml in p and p[ml] > 0 and p[i] > 0:
            return 1.5 * p[i] / p[ml]
        return fallback

    if plant.name == "rotary_pendulum":
        return [p["L1"], rod("I2", "m2l2", p["L1"])]
    if plant.name == "rotary_double_pendulum":
        return [p["L1"], p["L2"], rod("I3", "m3l3", p["L2"])]
    if plant.name == "cart_double_pendulum":
        return [p["L2"], rod("I3", "m3l3", p["L2"])]
    return [1.0]


class _Drawer:
    """The plant's picture on one axes; ``update(x)`` moves it to state ``x``."""

    artists: list[Any]

    def update(self, x: np.ndarray) -> None:
        raise NotImplementedError


class _Rotary(_Drawer):
    """The rotary (double) pendulum in perspective: the arm in the horizontal plane, theta1
    about the vertical; each link in the vertical plane across the arm's tip, 0 up (Section
    3.1).  Angles of the double's links are both from the vertical (3.11)."""

    AZ, EL, DIST = math.radians(212.0), math.radians(24.0), 4.0

    def __init__(self, ax: Any, plant: Any) -> None:
        self.plant = plant
        self.lens = link_lengths(plant)
        self.scale = 1.0 / max(sum(self.lens), 1e-9)
        L1 = self.lens[0] * self.scale
        self.idx = [plant.state_names.index(n) for n in plant.angles]
        th = np.linspace(0, 2 * np.pi, 120)
        cx, cy = self._project(np.stack([L1 * np.cos(th), L1 * np.sin(th), 0 * th], axis=1))
        ax.plot(cx, cy, color="0.75", lw=0.8, ls="--")
        bx, by = self._project(np.array([[0, 0, -0.55], [0, 0, 0]]))
        ax.plot(bx, by, color="0.3", lw=6, solid_capstyle="butt")
        ax.plot(*self._project(np.array([[0, 0, -0.55]])), marker="s", color="0.3", ms=14)
        ax.set_xlim(-1.05, 1.05)
        ax.set_ylim(-0.75, 1.15)
        self.arm, = ax.plot([], [], color="0.2", lw=4, solid_capstyle="round", animated=True)
        self.links = [ax.plot([], [], color=c, lw=3, solid_capstyle="round", animated=True)[0]
                      for c in ("C0", "C1")[:len(self.lens) - 1]]
        self.tips, = ax.plot([], [], "o", color="0.1", ms=4, animated=True)
        self.artists = [self.arm, *self.links, self.tips]

    def _project(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        # the camera looks at the pivot from azimuth AZ, elevation EL, DIST away (in drawn units)
        X, Y, Z = P[:, 0], P[:, 1], P[:, 2]
        ca, sa, ce, se = math.cos(self.AZ), math.sin(self.AZ), math.cos(self.EL), math.sin(self.EL)
        right = -X * sa + Y * ca
        depth = X * ca + Y * sa
        up = Z * ce - depth * se
        toward = depth * ce + Z * se
        k = self.DIST / (self.DIST + toward)
        return right * k, up * k

    def update(self, x: np.ndarray) -> None:
        th1 = x[self.idx[0]]
        L = [v * self.scale for v in self.lens]
        tip = np.array([L[0] * math.cos(th1), L[0] * math.sin(th1), 0.0])
        across = np.array([-math.sin(th1), math.cos(th1), 0.0])
        pts = [np.zeros(3), tip]
        for k, link in enumerate(self.links):
            th = x[self.idx[k + 1]]
            pts.append(pts[-1] + L[k + 1] * (math.sin(th) * across + np.array([0.0, 0.0, math.cos(th)])))
        sx, sy = self._project(np.array(pts))
        self.arm.set_data(sx[:2], sy[:2])
        for k, link in enumerate(self.links):
            link.set_data(sx[k + 1:k + 3], sy[k + 1:k + 3])
        self.tips.set_data(sx[1:], sy[1:])


class _Cart(_Drawer):
    """The cart and its pole(s): the cart at theta1 along the track, each pole at its angle
    from the vertical, 0 up (3.19), (5.6); lengths in the pole's length (the normalised cart)
    or the model's link lengths."""

    def __init__(self, ax: Any, plant: Any, x_range: tuple[float, float]) -> None:
        self.lens = link_lengths(plant)
        self.scale = 1.0 / max(sum(self.lens), 1e-9)
        self.ic = plant.state_names.index("theta1")
        self.ip = [plant.state_names.index(n) for n in plant.angles if n != "theta1"]
        lo, hi = x_range
        span = max(hi - lo, 1e-9)
        # the track in pole lengths when it fits, else squeezed to the frame
        self.k = min(1.0, 3.0 / span) if span > 3.0 else 1.0
        self.mid = 0.5 * (lo + hi)
        w = max(1.4, self.k * span / 2 + 0.6)
        ax.plot([-w, w], [0, 0], color="0.5", lw=1.5)
        ax.set_xlim(-w - 0.1, w + 0.1)
        ax.set_ylim(-1.2, 1.2)
        import matplotlib.patches as mpatches

        self.cart = mpatches.Rectangle((0, -0.08), 0.3, 0.16, color="0.3", animated=True)
        ax.add_patch(self.cart)
        self.poles = [ax.plot([], [], color=c, lw=3, solid_capstyle="round", animated=True)[0]
                      for c in ("C0", "C1")[:len(self.lens)]]
        self.artists = [self.cart, *self.poles]

    def update(self, x: np.ndarray) -> None:
        c = (x[self.ic] - self.mid) * self.k
        self.cart.set_x(c - 0.15)
        px, py = c, 0.0
        for k, pole in enumerate(self.poles):
            th = x[self.ip[k]]
            L = self.lens[k] * self.scale
            nx, ny = px + L * math.sin(th), py + L * math.cos(th)
            pole.set_data([px, nx], [py, ny])
            px, py = nx, ny


class _Pendulum(_Drawer):
    """The damped pendulum (2.5): x from the bottom, down is 0."""

    def __init__(self, ax: Any, plant: Any) -> None:
        self.i = plant.state_names.index(plant.angles[0])
        th = np.linspace(0, 2 * np.pi, 120)
        ax.plot(np.cos(th), np.sin(th), color="0.8", lw=0.8, ls="--")
        ax.plot([0], [0], "s", color="0.3", ms=8)
        ax.set_xlim(-1.3, 1.3)
        ax.set_ylim(-1.3, 1.3)
        self.rod, = ax.plot([], [], color="C0", lw=3, solid_capstyle="round", animated=True)
        self.bob, = ax.plot([], [], "o", color="C0", ms=12, animated=True)
        self.artists = [self.rod, self.bob]

    def update(self, x: np.ndarray) -> None:
        a = x[self.i]
        self.rod.set_data([0, math.sin(a)], [0, -math.cos(a)])
        self.bob.set_data([math.sin(a)], [-math.cos(a)])


class _Torus(_Drawer):
    """The torus as its unwrapped square [0, 2 pi)^2: the point and its trail (broken at the
    square's edges, where the torus wraps)."""

    def __init__(self, ax: Any, plant: Any, x: np.ndarray) -> None:
        self.i, self.j = 0, 1
        ax.add_patch(__import__("matplotlib.patches", fromlist=["Rectangle"]).Rectangle(
            (0, 0), 2 * np.pi, 2 * np.pi, fill=False, edgecolor="0.4", lw=1))
        ax.set_xlim(-0.3, 2 * np.pi + 0.3)
        ax.set_ylim(-0.3, 2 * np.pi + 0.3)
        ticks = [0, np.pi, 2 * np.pi]
        ax.set_xticks(ticks, ["0", "π", "2π"])
        ax.set_yticks(ticks, ["0", "π", "2π"])
        ax.set_xlabel(plant.state_names[0], fontsize=8)
        ax.set_ylabel(plant.state_names[1], fontsize=8)
        w = np.mod(x[:, :2], 2 * np.pi)
        jump = np.any(np.abs(np.diff(w, axis=0)) > np.pi, axis=1)
        self.w, self.jump = w, np.concatenate([[False], jump])
        self.trail, = ax.plot([], [], color="C0", lw=1, animated=True)
        self.dot, = ax.plot([], [], "o", color="C3", ms=8, animated=True)
        self.artists = [self.trail, self.dot]
        self.k = 0

    def update(self, x: np.ndarray) -> None:
        w = self.w[:self.k + 1]
        if w.shape[0] > 1 and self.jump[1:self.k + 1].any():
            idx = np.flatnonzero(self.jump[1:self.k + 1]) + 1
            a, b = np.insert(w[:, 0], idx, np.nan), np.insert(w[:, 1], idx, np.nan)
        else:
            a, b = w[:, 0], w[:, 1]
        self.trail.set_data(a, b)
        p = np.mod(x[:2], 2 * np.pi)
        self.dot.set_data([p[0]], [p[1]])


class _Bars(_Drawer):
    """A plant dmdl has no picture of: each state as a bar, scaled to its range over the run."""

    def __init__(self, ax: Any, plant: Any, x: np.ndarray) -> None:
        n = plant.n_states
        lo = np.nanmin(x, axis=0)
        hi = np.nanmax(x, axis=0)
        self.mid = 0.5 * (lo + hi)
        self.half = np.where(hi - lo > 0, 0.5 * (hi - lo), 1.0)
        self.bars = ax.barh(range(n), np.zeros(n), color="C0", animated=True)
        ax.set_yticks(range(n), plant.state_names, fontsize=8)
        ax.set_xlim(-1.1, 1.1)
        ax.set_xlabel("each state within its range over the run", fontsize=8)
        self.artists = list(self.bars)

    def update(self, x: np.ndarray) -> None:
        for b, v in zip(self.bars, (x - self.mid) / self.half):
            b.set_width(float(v) if math.isfinite(v) else 0.0)


def _drawer(ax: Any, tr: Trace) -> _Drawer:
    name = tr.plant.name
    if name in ("rotary_pendulum", "rotary_double_pendulum"):
        ax.set_aspect("equal")
        ax.axis("off")
        return _Rotary(ax, tr.plant)
    if name in ("cart_pendulum", "cart_double_pendulum"):
        ax.set_aspect("equal")
        ax.axis("off")
        c = tr.x[:, tr.plant.state_names.index("theta1")]
        fin = c[np.isfinite(c)]
        return _Cart(ax, tr.plant, (float(fin.min()), float(fin.max())) if fin.size else (0.0, 0.0))
    if name == "pendulum":
        ax.set_aspect("equal")
        ax.axis("off")
        return _Pendulum(ax, tr.plant)
    if name == "torus":
        ax.set_aspect("equal")
        return _Torus(ax, tr.plant, tr.x)
    return _Bars(ax, tr.plant, tr.x)


# -- the frames ------------------------------------------------------------------------------------


class _Scene:
    """The figure and its moving artists; ``frame(k)`` draws sample ``k`` by blitting."""

    def __init__(self, tr: Trace, *, width: float = 8.0, height: float = 4.5, dpi: int = 100) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        self.tr = tr
        plant = tr.plant
        m = plant.n_inputs
        self.fig = fig = plt.figure(figsize=(width, height), dpi=dpi, layout="constrained")
        grid = fig.add_gridspec(2 + m, 2, width_ratios=[1.0, 1.05], height_ratios=[3.0, 3.0] + [0.55] * m)
        left = grid[:, 0].subgridspec(2, 1, height_ratios=[1.0, 5.0])
        ax_t = fig.add_subplot(left[0])
        ax_t.axis("off")
        ax_p = fig.add_subplot(left[1])
        ax_ph = fig.add_subplot(grid[:2, 1])
        ax_u = [fig.add_subplot(grid[2 + k, 1]) for k in range(m)]
        modes = list(dict.fromkeys(tr.mode))
        self.colour = mode_colours(modes)
        self.drawer = _drawer(ax_p, tr)
        ax_t.set_title(tr.title, fontsize=8, loc="left")
        # the time, atom and mode, above the plant (never over a torus's square)
        self.text = ax_t.text(0.0, 1.0, "", transform=ax_t.transAxes, va="top", ha="left", fontsize=9,
                              family="monospace", animated=True)
        # the atom and mode change rarely: drawn into a second background when they do
        self.label = ax_t.text(0.0, 1.0, "", transform=ax_t.transAxes, va="top", ha="left", fontsize=9,
                               family="monospace", animated=True)
        self.shown: tuple[str, str] | None = None
        # the phase panel: regions and limits as in the figure; the trail grows mode by mode
        self.view = phase_panel(ax_ph, tr, self.colour, trajectory=False, inset=False, legend=False)
        self.trails: list[tuple[Any, np.ndarray, np.ndarray]] = []
        self.head = None
        if self.view is not None:
            a, v = self.view.a, self.view.v
            for mode in modes:
                sel = np.array([mo == mode for mo in tr.mode])
                am, vm = np.where(sel, a, np.nan), np.where(sel, v, np.nan)
                if self.view.wraps:  # no line across a wrap
                    jump = np.concatenate([[False], np.abs(np.diff(a)) > np.pi])
                    am, vm = np.where(jump, np.nan, am), np.where(jump, np.nan, vm)
                line, = ax_ph.plot([], [], color=self.colour[mode], lw=1.0, animated=True)
                self.trails.append((line, am, vm))
            self.head, = ax_ph.plot([], [], "o", color="k", ms=5, animated=True)
            ax_ph.title.set_fontsize(8)
            ax_ph.tick_params(labelsize=7)
            ax_ph.xaxis.label.set_fontsize(8)
            ax_ph.yaxis.label.set_fontsize(8)
        # the inputs as bars against their bounds
        unit = units(plant)
        self.bars = []
        for k, ax in enumerate(ax_u):
            if tr.u_max is not None:
                bound = float(tr.u_max[k])
            else:  # no bound known: the largest |u| logged
                finite = np.abs(tr.u[:, k])[np.isfinite(tr.u[:, k])]
                bound = float(finite.max()) if finite.size and finite.max() > 0 else 1.0
            ax.set_xlim(-1.08 * bound, 1.08 * bound)
            ax.set_ylim(-0.5, 0.5)
            ax.set_yticks([])
            ax.tick_params(labelsize=7)
            for s in (-1, 1):
                ax.axvline(s * bound, color="C3", ls=":" if tr.u_max is not None else "-", lw=1)
            ax.axvline(0, color="0.5", lw=0.6)
            name = plant.input_names[k]
            what = "bound" if tr.u_max is not None else "largest |u| logged (bound unknown)"
            ax.set_ylabel(name, fontsize=8, rotation=0, ha="right", va="center")
            if k == m - 1:
                ax.set_xlabel(f"{name} ({unit.get(name, '')}); dotted: the {what}" if unit.get(name)
                              else f"dotted: the {what}", fontsize=7)
            bar = ax.barh([0], [0.0], height=0.6, color="C3", animated=True)[0]
            self.bars.append(bar)
        self.animated = [*self.drawer.artists, self.text, *(t[0] for t in self.trails),
                         *([self.head] if self.head is not None else []), *self.bars]
        canvas: Any = fig.canvas  # Agg: blitting (copy_from_bbox, restore_region, buffer_rgba)
        self.canvas = canvas
        canvas.draw()
        self.background = canvas.copy_from_bbox(fig.bbox)
        w, h = canvas.get_width_height()
        self.size = (int(w), int(h))

    def frame(self, k: int) -> np.ndarray:
        """The pixels (h, w, 3) of the frame showing sample ``k``."""
        tr = self.tr
        canvas = self.canvas
        atom = tr.atom[k] if tr.atom else ""
        colour = self.colour.get(tr.mode[k], "k")
        if self.shown != (atom, tr.mode[k]):
            canvas.restore_region(self.background)
            self.label.set_text(f"\natom {atom}\nmode {tr.mode[k]}")
            self.label.set_color(colour)
            self.fig.draw_artist(self.label)
            self.labelled = canvas.copy_from_bbox(self.fig.bbox)
            self.shown = (atom, tr.mode[k])
        canvas.restore_region(self.labelled)
        x = tr.x[k]
        if isinstance(self.drawer, _Torus):
            self.drawer.k = k
        self.drawer.update(x)
        self.text.set_text(f"t = {tr.t[k]:7.2f} s")
        self.text.set_color(colour)
        for line, am, vm in self.trails:
            line.set_data(am[:k + 1], vm[:k + 1])
        if self.head is not None and self.view is not None:
            self.head.set_data([self.view.a[k]], [self.view.v[k]])
        for i, bar in enumerate(self.bars):
            u = float(tr.u[k, i])
            bar.set_width(u if math.isfinite(u) else 0.0)
        for a in self.animated:
            self.fig.draw_artist(a)
        buf = np.asarray(canvas.buffer_rgba())
        return buf[:, :, :3].copy()

    def close(self) -> None:
        import matplotlib.pyplot as plt

        plt.close(self.fig)


def frame_indices(t: np.ndarray, fps: float, speed: float = 1.0) -> np.ndarray:
    """The sample each frame shows: frame ``f`` is at run time ``t[0] + f speed / fps``, and
    shows the latest sample at or before it (so the animation plays at ``speed`` times real
    time whatever the sample rate); the last frame shows the last sample."""
    if t.size == 0:
        return np.zeros(0, dtype=int)
    span = float(t[-1] - t[0])
    n = int(math.floor(span * fps / speed + 1e-9)) + 1
    times = t[0] + np.arange(n) * speed / fps
    idx = np.searchsorted(t, times + 1e-9, side="right") - 1
    idx = np.clip(idx, 0, t.size - 1)
    if idx[-1] != t.size - 1:
        idx = np.append(idx, t.size - 1)
    return idx


# -- writers ---------------------------------------------------------------------------------------


class _GifWriter:
    """A GIF written as it goes (Pillow): one global palette made from the first frame and the
    colours of everything that moves, each later frame only its changed rectangle."""

    def __init__(self, fh: Any, fps: float, colours: list[tuple[int, int, int]]) -> None:
        self.fh, self.fps = fh, fps
        self.count = 0
        self.prev: np.ndarray | None = None
        self.palette: Any = None
        self.colours = colours

    def _delay_ms(self) -> int:
        # GIF delays are centiseconds: alternate so that the sum stays on real time
        cs = round((self.count + 1) * 100 / self.fps) - round(self.count * 100 / self.fps)
        return 10 * max(int(cs), 2)

    def _indices(self, rgb: np.ndarray) -> np.ndarray:
        """Each pixel's nearest palette entry, exactly (Pillow's own mapping to a given palette
        is approximate), through a table of the colours seen so far."""
        code = (rgb[:, :, 0].astype(np.int32) << 16) | (rgb[:, :, 1].astype(np.int32) << 8) | rgb[:, :, 2]
        new = np.unique(code[~self.known[code]])
        if new.size:
            cols = np.stack([(new >> 16) & 255, (new >> 8) & 255, new & 255], axis=1).astype(np.int32)
            for a in range(0, new.size, 4096):
                d = ((cols[a:a + 4096, None, :] - self.pal[None, :, :]) ** 2).sum(axis=2)
                self.lut[new[a:a + 4096]] = np.argmin(d, axis=1).astype(np.uint8)
            self.known[new] = True
        return np.asarray(self.lut[code], dtype=np.uint8)

    def write(self, rgb: np.ndarray) -> None:
        from PIL import GifImagePlugin, Image

        if self.palette is None:
            swatch = np.zeros((4, rgb.shape[1], 3), dtype=np.uint8)
            for k, c in enumerate(self.colours[: rgb.shape[1]]):
                swatch[:, k] = c
            src = Image.fromarray(np.concatenate([rgb, swatch], axis=0))
            q = src.quantize(colors=255, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
            # median cut averages: put the exact background and the moving colours back
            pal = np.array((q.getpalette() or [])[: 255 * 3] + [0] * (255 * 3), dtype=np.int32)[: 255 * 3]
            pal = pal.reshape(255, 3)
            used: set[int] = set()
            for c in [(255, 255, 255), (0, 0, 0), *self.colours]:
                order = np.argsort(np.sum((pal - np.array(c)) ** 2, axis=1))
                k = next(int(o) for o in order if int(o) not in used)
                pal[k] = c
                used.add(k)
            self.pal = pal
            self.lut = np.zeros(1 << 24, dtype=np.uint8)
            self.known = np.zeros(1 << 24, dtype=bool)
            self.palette = [int(v) for v in pal.ravel()] + [255, 255, 255]
            first = Image.fromarray(self._indices(rgb), "P")
            first.putpalette(self.palette)
            header, _ = GifImagePlugin.getheader(first, None, {"loop": 0, "comment": _MARK})
            for chunk in header:
                self.fh.write(chunk)
            self._frame(first, (0, 0))
            self.prev = np.asarray(first)
            return
        idx = self._indices(rgb)
        diff = np.argwhere(idx != self.prev)
        if diff.size:
            (y0, x0), (y1, x1) = diff.min(axis=0), diff.max(axis=0) + 1
        else:
            y0, x0, y1, x1 = 0, 0, 1, 1  # nothing moved: a 1-pixel frame keeps the timing
        im = Image.fromarray(np.ascontiguousarray(idx[y0:y1, x0:x1]), "P")
        im.putpalette(self.palette)
        self._frame(im, (int(x0), int(y0)))
        self.prev = idx

    def _frame(self, im: Any, offset: tuple[int, int]) -> None:
        from PIL import GifImagePlugin

        for chunk in GifImagePlugin.getdata(im, offset=offset, duration=self._delay_ms(), disposal=1):
            self.fh.write(chunk)
        self.count += 1

    def close(self) -> None:
        self.fh.write(b";")


def _rgb(c: Any) -> tuple[int, int, int]:
    from matplotlib.colors import to_rgb

    r, g, b = to_rgb(c)
    return int(round(255 * r)), int(round(255 * g)), int(round(255 * b))


def animate(tr: Trace, path: str | Path, *, fps: float = 30.0, speed: float = 1.0, force: bool = False,
            frame_at: float | None = None, dpi: int = 100) -> AnimationInfo:
    """Write the animation of ``tr`` to ``path`` (.gif, .mp4; .png: the one frame at run time
    ``frame_at``, default the last), checked first by :func:`animation_path`."""
    out = animation_path(path, force=force)
    if tr.t.size < 1:
        raise PlotPathError(f"nothing to animate: the run has no samples ({out} not written)")
    if not (fps > 0 and math.isfinite(fps)) or not (speed > 0 and math.isfinite(speed)):
        raise PlotPathError(f"expected fps and speed > 0, got fps = {fps}, speed = {speed}")
    scene = _Scene(tr, dpi=dpi)
    w, h = scene.size
    suffix = out.suffix.lower()
    try:
        if suffix == ".png":
            k = tr.t.size - 1 if frame_at is None else int(np.clip(
                np.searchsorted(tr.t, frame_at + 1e-9, side="right") - 1, 0, tr.t.size - 1))
            scene.frame(k)
            save_figure(scene.fig, out, force=True, dpi=dpi)  # checked above; the figure holds the frame
            return AnimationInfo(out, 1, 0.0, 0.0, w, h, out.stat().st_size)
        idx = frame_indices(tr.t, fps, speed)
        if suffix == ".gif":
            colours = [_rgb(c) for c in scene.colour.values()] + [_rgb(c) for c in ("C0", "C1", "C3", "0.2", "k")]
            try:
                fh = open_output(out, "plot", force=True, binary=True, what="picture or animation")  # checked above
            except OutputError as exc:
                raise PlotPathError(str(exc)) from None
            with fh:
                gif = _GifWriter(fh, fps, colours)
                try:
                    for k in idx:
                        gif.write(scene.frame(int(k)))
                    gif.close()
                except OSError as exc:
                    raise PlotPathError(f"cannot write the animation to {out}: {exc.strerror or exc}") from None
        else:
            _mp4(scene, idx, out, fps)
    finally:
        scene.close()
    span = float(tr.t[idx[-1]] - tr.t[0])
    return AnimationInfo(out, int(idx.size), span, idx.size / fps, w, h, out.stat().st_size)


def _mp4(scene: _Scene, idx: np.ndarray, out: Path, fps: float) -> None:
    """Pipe raw frames to ffmpeg into a temporary file beside ``out``, then move it there (ffmpeg
    opens its output by name, and would follow a symlink planted there)."""
    exe = _ffmpeg()
    if exe is None:
        raise AnimationToolMissing(f"cannot write {out}: an MP4 needs ffmpeg, which is not on PATH")
    w, h = scene.size
    fd, tmp = tempfile.mkstemp(prefix=f".{out.stem}.", suffix=".mp4", dir=out.parent)
    os.close(fd)
    # H.264 in yuv420p wants even sizes: pad by a pixel where needed
    cmd = [exe, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}",
           "-r", f"{fps:g}", "-i", "-", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2:color=white",
           "-c:v", "libx264", "-pix_fmt", "yuv420p", "-movflags", "+faststart",
           "-metadata", f"comment={_MARK.decode()}", tmp]
    try:
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE)
        assert proc.stdin is not None
        try:
            for k in idx:
                proc.stdin.write(scene.frame(int(k)).tobytes())
            proc.stdin.close()
        except BrokenPipeError:
            pass
        err = proc.stderr.read().decode("utf-8", "replace") if proc.stderr else ""
        if proc.wait() != 0:
            raise PlotPathError(f"ffmpeg could not write {out}: {err.strip().splitlines()[-1] if err.strip() else proc.returncode}")
        try:
            check_output(out, "plot", force=True, what="picture or animation")  # still no symlink there
        except OutputError as exc:
            raise PlotPathError(str(exc)) from None
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def animate_run(history: Any, plan: Any, path: str | Path, result: Any = None, *, force: bool = False,
                fps: float = 30.0) -> AnimationInfo:
    """The animation of a run just done (``dmdl run --animate PATH``), from its History."""
    t, x, u = history.arrays()
    title = f"{Path(plan.filename).name}: {plan.plant.name}"
    if result is not None:
        title += f" ({result.status})"
    tr = Trace(t=t, x=x, u=u, mode=list(history.mode), transitions=list(history.transitions), plant=plan.plant,
               u_max=np.asarray(plan.u_max, dtype=float), title=title, plan=plan, atom=list(history.atom))
    return animate(tr, path, fps=fps, force=force)

