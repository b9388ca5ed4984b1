"""Pictures of a run (the ``plot`` extra, matplotlib): of the run just done, or of a saved log.

Left: states and input against time, each axis with its unit, the modes as coloured bands
(named in a legend below the axes, clear of the traces), transitions as dashed lines, the
input bound as dotted lines.  An angle that goes round (turns, circling) is drawn wrapped to
one turn, broken at each wrap, instead of as a ramp to hundreds of radians: to (-pi, pi], or
to (0, 2 pi] when that wraps it fewer times (a link that rests hanging at pi while it is not
going round).  Right: the phase portrait of the pendulum link with the region of attraction
of each hold drawn as its slice through the hold's point in that link's plane (Thm 4.1.2's
``L``; for a certified region, :mod:`dmdl.control.certify`, the certified set solid inside the
``L`` of the linearisation, dashed).  Holds whose regions coincide share one legend entry.
The panel's limits cover both the trajectory and each region's slice (found by marching
rays out of the hold's point to the region's boundary); when the trajectory is small beside
the region, an inset shows it enlarged.

:func:`plot_run` draws from a run's :class:`~dmdl.automaton.history.History`, :func:`plot_log`
from a log read by :func:`dmdl.io.logread.read_log` (``dmdl plot LOG``), with
:func:`log_context` finding what the log needs: its plant, and the script's plan for the
bound and the regions.
"""

from __future__ import annotations

__all__ = ["plot_run", "plot_log", "plot_path", "log_context", "LogContext", "Trace", "PlotUnavailable",
           "PlotPathError", "LogMismatchError", "trace_of_log", "plot_roa", "ellipse_of_slice", "phase_panel", "PhaseView", "mode_colours", "units", "display_angle", "region_slice", "draw_time_axes",
           "save_figure"]

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dmdl import __version__
from dmdl.automaton.history import History, mode_segments
from dmdl.automaton.plan import Plan
from dmdl.control.certify import CertifiedRegion
from dmdl.errors import DmdlError
from dmdl.io.log import input_columns
from dmdl.io.outputs import MARK, OutputError, check_output, open_output


class PlotUnavailable(DmdlError, ImportError):
    """matplotlib is not installed."""


class PlotPathError(DmdlError, ValueError):
    """The picture cannot be written there: no such directory, not writable, unknown format."""


class LogMismatchError(DmdlError, ValueError):
    """A log and a script (or a plant) that do not belong together."""


def _need_matplotlib() -> Any:
    try:
        import matplotlib
    except ImportError:
        raise PlotUnavailable(
            "plotting needs matplotlib: install the plot extra with  pip install 'dmdl[plot]'"
        ) from None
    return matplotlib


def plot_path(path: str | Path, *, force: bool = False) -> Path:
    """The file :func:`plot_run` writes for ``path``, checked so that a run can refuse a bad
    ``--plot`` before it starts.

    As matplotlib's ``savefig`` does, the format is the suffix (any case) and a name without
    one gets matplotlib's default format, ``.png``, appended: ``run`` writes ``run.png``.
    Raises :class:`PlotUnavailable` without matplotlib, :class:`PlotPathError` for a format
    matplotlib cannot write, a directory that does not exist, a place that is not writable, a
    symlink, or an existing file that is not a picture dmdl drew (unless ``force``; see
    :mod:`dmdl.io.outputs`).
    """
    matplotlib = _need_matplotlib()
    from matplotlib.backend_bases import FigureCanvasBase

    out = Path(path)
    if out.is_dir() or str(path).endswith((os.sep, "/")):
        raise PlotPathError(f"cannot write the plot to {path}: it is a directory (give a file name, "
                            f"e.g. {out / 'run.png'})")
    fmt = os.path.splitext(out.name)[1][1:].lower()
    if not fmt:
        fmt = str(matplotlib.rcParams["savefig.format"]).lower()
        out = out.with_name(f"{out.name}.{fmt}")
    supported = FigureCanvasBase.get_supported_filetypes()
    if fmt not in supported or fmt == "pgf":  # pgf needs a LaTeX installation
        known = ", ".join(f".{k}" for k in sorted(supported) if k != "pgf")
        raise PlotPathError(f"cannot write the plot to {out}: unsupported picture format .{fmt} "
                            f"(supported: {known})")
    parent = out.parent
    if not parent.is_dir():
        raise PlotPathError(f"cannot write the plot to {out}: the directory {parent} does not exist")
    if out.is_dir():
        raise PlotPathError(f"cannot write the plot to {out}: it is a directory")
    if not os.access(out if out.exists() else parent, os.W_OK):
        raise PlotPathError(f"cannot write the plot to {out}: permission denied")
    try:
        check_output(out, "plot", force=force)
    except OutputError as exc:
        raise PlotPathError(str(exc)) from None
    return out


def _metadata(fmt: str) -> dict[str, str] | None:
    """dmdl's mark in the picture (what lets the next run overwrite it; dmdl.io.outputs)."""
    mark = f"{MARK} {__version__} (matplotlib)"
    return {"png": {"Software": mark}, "svg": {"Creator": mark}, "pdf": {"Creator": mark}}.get(fmt)


def save_figure(fig: Any, out: Path, *, force: bool = False, dpi: int = 110) -> Path:
    """Write ``fig`` to ``out`` (checked by :func:`plot_path`) with dmdl's mark; closes it."""
    import matplotlib.pyplot as plt

    fmt = out.suffix[1:].lower()
    try:
        with open_output(out, "plot", force=force, binary=True) as fh:
            fig.savefig(fh, format=fmt, dpi=dpi, metadata=_metadata(fmt))
    except OutputError as exc:
        raise PlotPathError(str(exc)) from None
    except (OSError, RuntimeError, ValueError) as exc:
        raise PlotPathError(f"cannot write the plot to {out}: {getattr(exc, 'strerror', None) or exc}") from None
    finally:
        plt.close(fig)
    return out


# -- what a figure draws ---------------------------------------------------------------------------


@dataclass
class Trace:
    """What the figures draw, from a run's History or a saved log.

    ``mode`` is each sample's mode; ``transitions`` the run's transition records (``t``, and
    ``t_located`` when a guard was located between samples); ``u_max`` the input bound (None
    when unknown: a CSV log without its script); ``plan`` the checked script, for the regions.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    mode: list[str]
    transitions: list[dict]
    plant: Any
    u_max: np.ndarray | None
    title: str
    plan: Plan | None = None
    atom: list[str] = field(default_factory=list)

    def segments(self) -> list[tuple[str, float, float]]:
        """Consecutive runs of one mode: ``(mode, t_start, t_end)``, each ending where the
        next begins."""
        return mode_segments(self.t.tolist(), self.mode)

    @property
    def dt(self) -> float:
        if self.plan is not None:
            return self.plan.dt
        d = np.diff(self.t)
        d = d[d > 0]
        return float(np.median(d)) if d.size else 1.0


def units(plant: Any) -> dict[str, str]:
    """The unit of each state and input column: rad for an angle, rad/s for its rate, the
    plant's input unit (none for a normalised model); ``""`` where dmdl knows none."""
    out: dict[str, str] = {}
    angles = set(plant.angles)
    for name in plant.state_names:
        if name in angles:
            out[name] = "rad"
        elif name.endswith("_dot") and name[:-4] in angles:
            out[name] = "rad/s"
        else:
            out[name] = ""
    u = plant.unit_of_input()
    for c, name in zip(input_columns(plant.n_inputs), plant.input_names):
        out[c] = out[name] = u if u else "normalised"
    return out


def _label(name: str, unit: str) -> str:
    return f"{name} ({unit})" if unit else name


def display_angle(a: np.ndarray) -> tuple[np.ndarray, bool, float]:
    """An angle column as drawn: ``(shown, wraps, centre)``.

    A link that stays within one turn is drawn as logged (made continuous where a rig's
    encoder wrapped it).  One that goes round is wrapped to ``(centre - pi, centre + pi]``,
    the centre 0 or pi, whichever wraps it fewer times; a line through it is broken where it
    jumps by more than pi (:func:`_breaks`).
    """
    a = np.asarray(a, dtype=float)
    finite = np.isfinite(a)
    if finite.sum() < 2:
        return a, False, 0.0
    un = a.copy()
    un[finite] = np.unwrap(a[finite])
    if float(np.ptp(un[finite])) <= 2 * np.pi:
        return un, False, 0.0
    best: tuple[int, float, np.ndarray] | None = None
    for centre in (0.0, np.pi):
        w = centre - ((centre - un) + np.pi) % (2 * np.pi) + np.pi  # in (centre - pi, centre + pi]
        n = int(np.sum(np.abs(np.diff(w[finite])) > np.pi))
        if best is None or n < best[0]:
            best = (n, centre, w)
    assert best is not None
    return best[2], True, best[1]


def _breaks(y: np.ndarray, *others: np.ndarray) -> tuple[np.ndarray, ...]:
    """Insert NaN where a wrapped angle jumps by more than pi (the line breaks at a wrap)."""
    if y.size < 2:
        return (y, *others)
    idx = np.flatnonzero(np.abs(np.diff(y)) > np.pi) + 1
    if not idx.size:
        return (y, *others)
    return tuple(np.insert(np.asarray(v, dtype=float), idx, np.nan) for v in (y, *others))


def _link_index(plant: Any) -> tuple[int, int] | None:
    """The pendulum link's angle and velocity columns: the last angle with a ``_dot`` partner."""
    names = plant.state_names
    for name in reversed(plant.angles):
        if f"{name}_dot" in names:
            return names.index(name), names.index(f"{name}_dot")
    if len(names) >= 2:
        return 0, 1
    return None


# -- regions on a slice ----------------------------------------------------------------------------


def region_slice(region: Any, point: np.ndarray, i: int, j: int, *, scale: tuple[float, float] = (1.0, 1.0),
                 rays: int = 96, r_max: float = 1e3, periodic: tuple[bool, bool] = (False, False)
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The boundary of ``region`` on the plane of states ``i``, ``j`` through ``point``.

    Returns ``(boundary, bounded)``: for each of ``rays`` directions the point (in the two
    coordinates) where the region's margin changes sign along the ray out of ``point``, found
    by doubling then bisection, and whether the ray left the region before ``r_max`` (a region
    that is a cylinder along the slice, Remark 4.1.2, does not).  ``periodic`` marks angle
    coordinates: a ray stops half a turn along them (beyond, a region that wraps its angles
    repeats), and one that gets there counts as unbounded.  Rays grow by a quarter at a time,
    so a gap narrower than that between the region and its next copy can be missed.  Exact for
    a star-shaped slice about the point (an ellipse, the certified set of
    :mod:`dmdl.control.certify`); for the union of ellipsoids ``L`` of Thm 4.1.2 the first exit
    along each ray.
    """
    point = np.asarray(point, dtype=float)
    th = np.linspace(0.0, 2 * np.pi, rays, endpoint=False)
    d = np.stack([np.cos(th) * scale[0], np.sin(th) * scale[1]], axis=1)

    def margin(r: np.ndarray) -> np.ndarray:
        pts = np.tile(point, (r.size, 1))
        pts[:, i] += r * d[:, 0]
        pts[:, j] += r * d[:, 1]
        return np.asarray(region.margin(pts), dtype=float).reshape(r.size)

    cap = np.full(rays, float(r_max))
    for k, per in enumerate(periodic):
        if per:
            with np.errstate(divide="ignore"):
                cap = np.minimum(cap, np.pi / np.abs(d[:, k]))
    lo = np.zeros(rays)
    hi = np.minimum(np.full(rays, 1e-3), cap)
    inside = margin(hi) >= 0
    while True:
        grow = inside & (hi < cap)
        if not grow.any():
            break
        lo = np.where(grow, hi, lo)
        hi = np.where(grow, np.minimum(hi * 1.25, cap), hi)
        inside = np.where(grow, margin(hi) >= 0, inside)
    bounded = ~inside
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        ok = margin(mid) >= 0
        lo = np.where(ok, mid, lo)
        hi = np.where(ok, hi, mid)
    r = np.where(bounded, 0.5 * (lo + hi), hi)
    pts = np.stack([point[i] + r * d[:, 0], point[j] + r * d[:, 1]], axis=1)
    return pts, bounded


@dataclass
class _Region:
    names: list[str]
    region: Any
    point: np.ndarray
    certified: bool


def _distinct_regions(plan: Plan | None) -> list[_Region]:
    """Each hold's region once: holds with the same region object, or the same point and the
    same margin on probe states, share one entry (``L of rest, settle``)."""
    if plan is None:
        return []
    out: list[_Region] = []
    rng = np.random.default_rng(0)
    for atom in plan.atoms:
        if atom.region is None or atom.point is None:
            continue
        point = np.asarray(atom.point, dtype=float)
        probe = point + rng.normal(scale=0.3, size=(16, point.size))
        match = None
        for r in out:
            if atom.name in r.names:
                match = r
                break
            if r.region is atom.region:
                match = r
                break
            try:
                if np.allclose(r.point, point) and np.allclose(
                        np.asarray(r.region.margin(probe), dtype=float),
                        np.asarray(atom.region.margin(probe), dtype=float), rtol=1e-9, atol=1e-12):
                    match = r
                    break
            except Exception:  # noqa: BLE001 - regions that cannot be compared are kept apart
                continue
        if match is not None:
            if atom.name not in match.names:
                match.names.append(atom.name)
            continue
        out.append(_Region([atom.name], atom.region, point, isinstance(atom.region, CertifiedRegion)))
    return out


# -- the figure ------------------------------------------------------------------------------------


def mode_colours(modes: list[str]) -> dict[str, Any]:
    import matplotlib.pyplot as plt

    palette = plt.get_cmap("tab10")
    return {mode: palette(k % 10) for k, mode in enumerate(modes)}


def draw_time_axes(axes: list[Any], tr: Trace, colour: dict[str, Any]) -> None:
    """The time panels: every state, then every input, with the mode bands and transitions."""
    plant = tr.plant
    unit = units(plant)
    n = plant.n_states
    segments = tr.segments()
    for ax in axes:
        for mode, t0, t1 in segments:
            ax.axvspan(t0, t1 if t1 > t0 else t0 + tr.dt, color=colour[mode], alpha=0.13, lw=0)
        for rec in tr.transitions:
            ax.axvline(float(rec.get("t_located", rec["t"])), color="0.35", ls="--", lw=0.7)
        ax.grid(alpha=0.3)
    for k, name in enumerate(plant.state_names):
        y = tr.x[:, k]
        tt = tr.t
        if name in plant.angles:
            y, wraps, centre = display_angle(y)
            if wraps:
                y, tt = _breaks(y, tt)
                lo = centre - np.pi
                axes[k].set_ylim(lo - 0.25, lo + 2 * np.pi + 0.25)
                axes[k].set_yticks(lo + np.pi * np.array([0, 0.5, 1, 1.5, 2]))
                axes[k].set_yticklabels(_pi_labels(lo))
                name_shown = f"{name}, wrapped"
                axes[k].set_ylabel(_label(name_shown, unit[name]), fontsize=8)
                axes[k].plot(tt, y, color="C0", lw=1.2)
                continue
        axes[k].plot(tt, y, color="C0", lw=1.2)
        axes[k].set_ylabel(_label(name, unit[name]), fontsize=8)
    for k in range(plant.n_inputs):
        ax = axes[n + k]
        ax.step(tr.t, tr.u[:, k], where="post", color="C3", lw=1.0)
        if tr.u_max is not None:
            ax.axhline(tr.u_max[k], color="C3", ls=":", lw=0.8)
            ax.axhline(-tr.u_max[k], color="C3", ls=":", lw=0.8)
        name = plant.input_names[k]
        ax.set_ylabel(_label(name, unit[name]), fontsize=8)  # units() names every input
    axes[-1].set_xlabel("t (s)")


def _pi_labels(lo: float) -> list[str]:
    names = {-1.0: "-π", -0.5: "-π/2", 0.0: "0", 0.5: "π/2", 1.0: "π", 1.5: "3π/2", 2.0: "2π"}
    base = lo / np.pi
    return [names.get(round(base + s, 1), f"{base + s:g}π") for s in (0, 0.5, 1, 1.5, 2)]


#: how far past the trajectory and the holds' own regions the phase panel reaches to show an L
#: of the linearisation, in widths of them (an L much larger is cut there)
CLIP = 1.5


@dataclass
class PhaseView:
    """The phase panel's columns as drawn: the link's angle ``a`` (wrapped when it goes round,
    ``wraps``, to one turn about ``centre``) and velocity ``v``, columns ``i`` and ``j``."""

    i: int
    j: int
    a: np.ndarray
    v: np.ndarray
    wraps: bool
    centre: float


def phase_panel(ph: Any, tr: Trace, colour: dict[str, Any], *, trajectory: bool = True, inset: bool = True,
                legend: bool = True, figure_legend: Any = None) -> PhaseView | None:
    """Draw the phase panel on ``ph``: each hold's region, limits for the whole trajectory and
    every region, and (``trajectory``) the trajectory coloured by mode.  The legend goes below
    the axes (in the bottom margin of ``figure_legend``, a figure, when given); without
    ``legend`` each region is named at its point.  None for a plant of one state (no plane)."""
    plant = tr.plant
    link = _link_index(plant)
    if link is None:
        ph.set_visible(False)
        return None
    i, j = link
    unit = units(plant)
    is_angle = plant.state_names[i] in plant.angles
    a = tr.x[:, i].astype(float)
    v = tr.x[:, j].astype(float)
    centre = 0.0
    wraps = False
    if is_angle:
        a, wraps, centre = display_angle(a)
    segs = tr.segments()
    t = tr.t

    def draw(ax: Any) -> None:
        for mode, t0, t1 in segs:
            sel = (t >= t0) & (t <= t1)
            aa, vv = a[sel], v[sel]
            if wraps:
                aa, vv = _breaks(aa, vv)
            ax.plot(aa, vv, color=colour[mode], lw=1.0)
        ax.plot(a[0], v[0], "ko", ms=4)
        ax.plot(a[-1], v[-1], "k*", ms=8)

    if trajectory:
        draw(ph)
    fin = np.isfinite(a) & np.isfinite(v)
    if fin.any():
        box = [float(a[fin].min()), float(a[fin].max()), float(v[fin].min()), float(v[fin].max())]
    else:
        box = [-1.0, 1.0, -1.0, 1.0]
    traj_box = list(box)
    scale = (max(box[1] - box[0], 0.05), max(box[3] - box[2], 0.05))
    regions = _distinct_regions(tr.plan)
    handles: list[Any] = []
    import matplotlib.lines as mlines
    import matplotlib.patches as mpatches

    slices = []
    for reg in regions:
        point = reg.point.copy()
        if is_angle and wraps:
            point[i] = centre - ((centre - point[i]) + np.pi) % (2 * np.pi) + np.pi
        try:
            per = (is_angle, plant.state_names[j] in plant.angles)
            outer = region_slice(reg.region.linear if reg.certified else reg.region, point, i, j, scale=scale,
                                 periodic=per)
            inner = region_slice(reg.region, point, i, j, scale=scale, periodic=per) if reg.certified else None
        except Exception:  # noqa: BLE001 - a region that cannot be sliced is simply not drawn
            continue
        slices.append((reg, point, outer, inner))
    # the core: the trajectory and each hold's own region (the certified set, or L when it is the
    # hold's region); an L of the linearisation many times larger is cut at CLIP core widths
    core = list(box)
    for _, _, outer, inner in slices:
        for which, (pts, bounded) in (("core", inner if inner is not None else outer), ("outer", outer)):
            if not bounded.any():
                continue
            b = pts[bounded]
            ext = [float(b[:, 0].min()), float(b[:, 0].max()), float(b[:, 1].min()), float(b[:, 1].max())]
            box = [min(box[0], ext[0]), max(box[1], ext[1]), min(box[2], ext[2]), max(box[3], ext[3])]
            if which == "core":
                core = [min(core[0], ext[0]), max(core[1], ext[1]), min(core[2], ext[2]), max(core[3], ext[3])]
    clipped = False
    for lo, hi in ((0, 1), (2, 3)):
        span = max(core[hi] - core[lo], 1e-3)
        if box[lo] < core[lo] - CLIP * span or box[hi] > core[hi] + CLIP * span:
            clipped = True
        box[lo], box[hi] = max(box[lo], core[lo] - CLIP * span), min(box[hi], core[hi] + CLIP * span)
    pad_a = 0.08 * (box[1] - box[0]) + 0.05
    pad_v = 0.08 * (box[3] - box[2]) + 0.05
    xlim = (box[0] - pad_a, box[1] + pad_a)
    ylim = (box[2] - pad_v, box[3] + pad_v)
    A, V = np.meshgrid(np.linspace(*xlim, 300), np.linspace(*ylim, 240))
    greys = ["0.25", "0.45", "0.6", "0.15"]
    for k, (reg, point, outer, inner) in enumerate(slices):
        pts = np.tile(point, (A.size, 1))
        pts[:, i] = A.ravel()
        pts[:, j] = V.ravel()
        who = ", ".join(reg.names)
        edge = greys[k % len(greys)]
        try:
            if reg.certified:
                lm = np.asarray(reg.region.linear.margin(pts), dtype=float).reshape(A.shape)
                if np.any(lm >= 0) and np.any(lm < 0):
                    ph.contour(A, V, lm, levels=[0], colors=[edge], linewidths=1.0, linestyles="--")
                    handles.append(mlines.Line2D([], [], color=edge, ls="--", lw=1.0,
                                                 label=f"L (linearisation) of {who}"
                                                 + (", cut by the panel" if clipped else "")))
                elif np.all(lm >= 0):
                    handles.append(mlines.Line2D([], [], color=edge, ls="--", lw=1.0,
                                                 label=f"L (linearisation) of {who}: beyond the panel"))
            m = np.asarray(reg.region.margin(pts), dtype=float).reshape(A.shape)
        except Exception:  # noqa: BLE001 - as above
            continue
        if np.any(m >= 0):
            ph.contourf(A, V, m, levels=[0, np.inf], colors=[edge], alpha=0.13)
            if np.any(m < 0):
                ph.contour(A, V, m, levels=[0], colors=[edge], linewidths=1.2,
                           linestyles="-" if reg.certified else "--")
            label = f"certified region of {who}" if reg.certified else f"L of {who}"
            handles.append(mpatches.Patch(facecolor=edge, alpha=0.3, edgecolor=edge,
                                          ls="-" if reg.certified else "--", label=label))
            if not legend:  # no legend (an animation): the hold's name beside its point
                ph.annotate(who, (point[i], point[j]), xytext=(4, 4), textcoords="offset points", fontsize=7,
                            color="0.25")
    ph.set_xlim(*xlim)
    ph.set_ylim(*ylim)
    name_a = plant.state_names[i] + (", wrapped" if wraps else "")
    ph.set_xlabel(_label(name_a, unit[plant.state_names[i]]))
    ph.set_ylabel(_label(plant.state_names[j], unit[plant.state_names[j]]))
    what = (f"phase portrait of {plant.state_names[i]}" if plant.state_names[j].endswith("_dot")
            else f"{plant.state_names[j]} against {plant.state_names[i]}")
    ph.set_title(what + ("\nregions: slices through each hold's point" if slices else ""), fontsize=9, loc="left")
    handles += [mlines.Line2D([], [], color="k", marker="o", ls="", ms=4, label="start"),
                mlines.Line2D([], [], color="k", marker="*", ls="", ms=8, label="end")]
    if legend and figure_legend is not None:
        box_ph = ph.get_position()
        figure_legend.legend(handles=handles, fontsize=7, loc="lower left", ncol=2, frameon=False,
                             bbox_to_anchor=(box_ph.x0 - 0.01, 0.1 / figure_legend.get_figheight()))
    elif legend:
        ph.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(0.0, -0.09), ncol=2,
                  frameon=False)
    ph.grid(alpha=0.3)
    view = PhaseView(i, j, a, v, wraps, centre)
    if not trajectory:
        return view
    # a trajectory small beside the region: an inset shows it enlarged
    tw, th = traj_box[1] - traj_box[0], traj_box[3] - traj_box[2]
    if inset and fin.any() and (tw < 0.12 * (xlim[1] - xlim[0]) and th < 0.12 * (ylim[1] - ylim[0])):
        ins = ph.inset_axes((0.62, 0.62, 0.36, 0.36))
        draw(ins)
        pa, pv = 0.15 * tw + 1e-3, 0.15 * th + 1e-3
        ins.set_xlim(traj_box[0] - pa, traj_box[1] + pa)
        ins.set_ylim(traj_box[2] - pv, traj_box[3] + pv)
        ins.tick_params(labelsize=6)
        ins.set_title("trajectory, enlarged", fontsize=7)
        ins.grid(alpha=0.3)
        ph.indicate_inset_zoom(ins, edgecolor="0.4")
    return view


def _figure(tr: Trace) -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plant = tr.plant
    n, m = plant.n_states, plant.n_inputs
    height = 1.9 * (n + m) ** 0.8 + 3.2
    fig = plt.figure(figsize=(14, height))
    # fixed margins, not a constrained layout (which costs seconds: a REPL's :plot waits for it);
    # the bottom inch holds the x label and the two legends, below the axes and clear of them
    grid = fig.add_gridspec(n + m, 2, width_ratios=[2.2, 1], left=0.065, right=0.985, top=1 - 0.45 / height,
                            bottom=1.25 / height, wspace=0.14, hspace=0.14)
    axes = [fig.add_subplot(grid[k, 0]) for k in range(n + m)]
    for a in axes[1:]:
        a.sharex(axes[0])
    for a in axes[:-1]:
        a.tick_params(labelbottom=False)
    modes = list(dict.fromkeys(tr.mode))
    colour = mode_colours(modes)
    draw_time_axes(axes, tr, colour)
    import matplotlib.patches as mpatches

    handles = [mpatches.Patch(color=colour[mo], alpha=0.35, label=mo) for mo in modes]
    fig.legend(handles=handles, loc="lower left", bbox_to_anchor=(0.06, 0.1 / height), fontsize=8,
               ncol=min(len(modes), 6), frameon=False, title="modes", title_fontsize=8)
    axes[0].set_title(tr.title, loc="left", fontsize=10)
    ph = fig.add_subplot(grid[:, 1])
    phase_panel(ph, tr, colour, figure_legend=fig)
    return fig


def plot_run(history: History, plan: Plan, path: str | Path, result: Any = None, *, force: bool = False) -> Path:
    """Write the run's picture to ``path`` (PNG, SVG or PDF by suffix; see :func:`plot_path`,
    which gives the file written, also returned)."""
    out = plot_path(path, force=force)
    t, x, u = history.arrays()
    mode = list(history.mode)
    title = f"{Path(plan.filename).name}: {plan.plant.name}"
    if result is not None:
        title += f"  ({result.status}, {result.duration_s:.2f} s, max |u| = {result.max_abs_u:.3g})"
    tr = Trace(t=t, x=x, u=u, mode=mode, transitions=list(history.transitions), plant=plan.plant,
               u_max=np.asarray(plan.u_max, dtype=float), title=title, plan=plan, atom=list(history.atom))
    return save_figure(_figure(tr), out, force=force)


# -- saved logs ------------------------------------------------------------------------------------


@dataclass
class LogContext:
    """What a saved log is drawn with: the plant, the script's plan (None: no regions), the
    input bound (None: unknown), and warnings to show the user."""

    plant: Any
    plan: Plan | None
    u_max: np.ndarray | None
    script: Path | None
    warnings: list[str] = field(default_factory=list)


def _find_script(log: Any) -> Path | None:
    rec = log.meta.get("script")
    if not isinstance(rec, str) or not rec:
        return None
    p = Path(rec)
    for cand in (p, log.path.parent / p.name):
        if cand.is_file():
            return cand
    return None


def log_context(log: Any, script: str | Path | None = None) -> LogContext:
    """The plant and plan a log is drawn with.

    ``script`` (``--script``) wins; else the script the log's run record names (when it is
    still there); else no plan, and the plant is the run record's or inferred from the columns
    and dynamics (:func:`dmdl.io.logread.infer_plant`).  Raises :class:`LogMismatchError` when
    the log's columns are not the plant's (a log from another plant) or no plant has them.
    """
    from dmdl import plants
    from dmdl.io.logread import infer_plant

    warnings: list[str] = []
    plan: Plan | None = None
    given = script is not None
    path = Path(script) if script is not None else _find_script(log)
    if path is None and isinstance(log.meta.get("script"), str):
        warnings.append(f"the script {log.meta['script']} that made this log is gone: drawing without its regions "
                        "(--script SCRIPT to give it)")
    if path is not None:
        from dmdl.checker import check_file

        res = check_file(path, simulate=False)
        if not res.ok or res.plan is None:
            if given:
                raise LogMismatchError(f"the script {path} does not check (dmdl check {path}): cannot draw with it")
            warnings.append(f"the script {path} no longer checks: drawing without its regions")
        else:
            plan = res.plan
            sha = log.meta.get("script_sha256")
            if sha and not given:
                import hashlib

                try:
                    if hashlib.sha256(path.read_bytes()).hexdigest() != sha:
                        warnings.append(f"the script {path} changed since the log was written: its regions are "
                                        "today's")
                except OSError:
                    pass
    if plan is not None:
        plant = plan.plant
        recorded = log.meta.get("plant")
        if isinstance(recorded, str) and recorded and recorded != plant.name:
            raise LogMismatchError(f"{log.path} is a log of {recorded}, but {path} is a script for {plant.name}")
        if not recorded and tuple(plant.state_names) == tuple(log.state_names):
            name, cands = infer_plant(log)  # a CSV log: its samples tell the plants of its columns apart
            if len(cands) > 1 and name != plant.name:
                raise LogMismatchError(f"{log.path} is not a log of {plant.name} ({path}): its samples follow "
                                       f"the model of {name}, which has the same columns")
    else:
        name, cands = infer_plant(log)
        if name is None:
            raise LogMismatchError(f"{log.path}: no plant has the columns {', '.join(log.state_names)} "
                                   f"(plants: {', '.join(plants.names())})")
        params = log.meta.get("params") if isinstance(log.meta.get("params"), dict) else {}
        try:
            plant = plants.load(name, **{k: float(v) for k, v in params.items()})
        except DmdlError:
            plant = plants.load(name)
        if len(cands) > 1 and not log.meta.get("plant"):
            warnings.append(f"this CSV log does not say which plant made it: {' and '.join(cands)} have its "
                            f"columns; its samples follow {name}'s model (--script SCRIPT to say)")
    if tuple(plant.state_names) != tuple(log.state_names):
        raise LogMismatchError(f"{log.path} is not a log of {plant.name}: its states are "
                               f"{', '.join(log.state_names)}, {plant.name}'s are {', '.join(plant.state_names)}")
    if len(log.input_names) != plant.n_inputs:
        raise LogMismatchError(f"{log.path} has {len(log.input_names)} input columns, {plant.name} has "
                               f"{plant.n_inputs} inputs")
    u_max: np.ndarray | None = None
    if plan is not None:
        u_max = np.asarray(plan.u_max, dtype=float)
    elif isinstance(log.meta.get("u_max"), list) and len(log.meta["u_max"]) == plant.n_inputs:
        u_max = np.asarray(log.meta["u_max"], dtype=float)
    return LogContext(plant=plant, plan=plan, u_max=u_max, script=path if plan is not None else None,
                      warnings=warnings)


def trace_of_log(log: Any, ctx: LogContext) -> Trace:
    """A :class:`Trace` of a log read by :func:`dmdl.io.logread.read_log`."""
    dur = float(log.t[-1] - log.t[0]) if log.n else 0.0
    title = f"{log.path.name}: {ctx.plant.name}, {dur:.2f} s logged"
    if ctx.script is not None:
        title += f" ({ctx.script.name})"
    if log.truncated:
        title += ", log cut short"
    return Trace(t=log.t, x=log.x, u=log.u, mode=list(log.mode), transitions=list(log.transitions),
                 plant=ctx.plant, u_max=ctx.u_max, title=title, plan=ctx.plan, atom=list(log.atom))


def plot_log(log: Any, path: str | Path, ctx: LogContext | None = None, *, force: bool = False) -> Path:
    """Write the figure of ``dmdl run --plot`` for a saved log (see :func:`log_context`)."""
    out = plot_path(path, force=force)
    if ctx is None:
        ctx = log_context(log)
    if log.n < 2:
        raise LogMismatchError(f"{log.path}: {log.n} sample(s) in the log: nothing to draw")
    return save_figure(_figure(trace_of_log(log, ctx)), out, force=force)



# -- a hold's region on a chosen slice (dmdl roa) --------------------------------------------------


def ellipse_of_slice(M: np.ndarray, c: float, i: int, j: int, n: int = 361) -> np.ndarray | None:
    """The boundary of ``{dx : dx'M dx <= c}`` on the plane of coordinates ``i``, ``j`` through
    its centre (the other deviations 0): ``z'S z = c`` with ``S`` the 2x2 submatrix of ``M``,
    as ``n`` points ``sqrt(c) R^-1 (cos t, sin t)`` (``S = R'R``, Cholesky).  None when ``S``
    is not positive definite (a cylinder along the slice: no ellipse)."""
    S = np.array([[M[i, i], M[i, j]], [M[j, i], M[j, j]]], dtype=float)
    ev = np.linalg.eigvalsh(0.5 * (S + S.T))
    if not ev[0] > 1e-9 * max(abs(ev[1]), 1e-300):  # a cylinder along the slice (rounding aside)
        return None
    try:
        R = np.linalg.cholesky(S).T  # S = R'R
    except np.linalg.LinAlgError:
        return None
    th = np.linspace(0.0, 2 * np.pi, n)
    return (math.sqrt(max(c, 0.0)) * np.linalg.solve(R, np.stack([np.cos(th), np.sin(th)]))).T


def plot_roa(plan: Plan, atom: str, path: str | Path, *, slice_: tuple[str, str] | None = None,
             force: bool = False, samples: int = 0, seed: int = 0) -> Path:
    """Write the picture of hold ``atom``'s region on the slice of states ``slice_`` (default:
    the pendulum link's angle and rate) through its point: the certified set ``x'Px <= c``
    (:mod:`dmdl.control.certify`), exactly an ellipse there, solid; the ``L`` of the
    linearisation (Thm 4.1.2), dashed; the lines where the hold's linear law ``u = u_eq - k dx``
    (4.7) reaches the bound, dotted.  With ``samples``, the empirical basin: that many starts
    uniform over the picture's window (the other states at the point), each running the hold
    alone in the batch engine (:func:`empirical_basin`), drawn caught or not.  Raises
    :class:`LogMismatchError` for an atom that is not a hold with a region,
    :class:`~dmdl.errors.UnknownNameError` for unknown names."""
    from dmdl.errors import UnknownNameError

    out = plot_path(path, force=force)
    plant = plan.plant
    holds = {a.name: a for a in plan.atoms if a.region is not None and a.point is not None}
    if atom not in holds:
        kinds = {a.name: a.kind for a in plan.atoms}
        if atom in kinds:
            raise LogMismatchError(f"atom {atom} is a {kinds[atom]}, not a hold: it has no region of attraction "
                                   f"(holds: {', '.join(holds) or 'none'})")
        raise UnknownNameError(f"hold of {Path(plan.filename).name}", atom, holds)
    a = holds[atom]
    names = list(plant.state_names)
    if slice_ is None:
        link = _link_index(plant)
        if link is None:
            raise LogMismatchError(f"{plant.name} has one state: no plane to slice")
        i, j = link
    else:
        for s in slice_:
            if s not in names:
                raise UnknownNameError(f"state of {plant.name}", s, names)
        if slice_[0] == slice_[1]:
            raise LogMismatchError(f"--slice needs two different states, got {slice_[0]},{slice_[1]}")
        i, j = names.index(slice_[0]), names.index(slice_[1])
    region = a.region
    certified = isinstance(region, CertifiedRegion)
    linear = region.linear if certified else region
    point = np.asarray(a.point, dtype=float)
    unit = units(plant)
    per = (names[i] in plant.angles, names[j] in plant.angles)
    matplotlib = _need_matplotlib()
    matplotlib.use("Agg")
    import matplotlib.lines as mlines
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 6.2), layout="constrained")
    box = [point[i] - 0.05, point[i] + 0.05, point[j] - 0.05, point[j] + 0.05]
    ell = None
    if certified and not region.empty:
        ell = ellipse_of_slice(region.M, region.c, i, j)
    handles: list[Any] = []
    for reg in (linear, region) if certified else (linear,):
        pts, bounded = region_slice(reg, point, i, j, periodic=per)
        if bounded.any():
            b = pts[bounded]
            box = [min(box[0], b[:, 0].min()), max(box[1], b[:, 0].max()),
                   min(box[2], b[:, 1].min()), max(box[3], b[:, 1].max())]
    if ell is not None:
        box = [min(box[0], point[i] + ell[:, 0].min()), max(box[1], point[i] + ell[:, 0].max()),
               min(box[2], point[j] + ell[:, 1].min()), max(box[3], point[j] + ell[:, 1].max())]
    pa, pv = 0.12 * (box[1] - box[0]), 0.12 * (box[3] - box[2])
    xlim, ylim = (box[0] - pa, box[1] + pa), (box[2] - pv, box[3] + pv)
    A, V = np.meshgrid(np.linspace(*xlim, 400), np.linspace(*ylim, 400))
    pts = np.tile(point, (A.size, 1))
    pts[:, i], pts[:, j] = A.ravel(), V.ravel()
    lm = np.asarray(linear.margin(pts), dtype=float).reshape(A.shape)
    if np.any(lm >= 0):
        ax.contourf(A, V, lm, levels=[0, np.inf], colors=["0.75"], alpha=0.35)
        if np.any(lm < 0):
            ax.contour(A, V, lm, levels=[0], colors=["0.3"], linewidths=1.2, linestyles="--")
        handles.append(mlines.Line2D([], [], color="0.3", ls="--", label="L of the linearisation (Thm 4.1.2)"))
    if certified:
        if ell is not None:
            ax.fill(point[i] + ell[:, 0], point[j] + ell[:, 1], color="C0", alpha=0.25, lw=0)
            ax.plot(point[i] + ell[:, 0], point[j] + ell[:, 1], color="C0", lw=1.8)
            handles.append(mlines.Line2D([], [], color="C0", lw=1.8,
                                         label=f"certified: x'Px <= c = {region.c:.4g}  (an ellipse on this slice)"))
        else:
            m = np.asarray(region.margin(pts), dtype=float).reshape(A.shape)
            if np.any(m >= 0):
                ax.contourf(A, V, m, levels=[0, np.inf], colors=["C0"], alpha=0.25)
                if np.any(m < 0):
                    ax.contour(A, V, m, levels=[0], colors=["C0"], linewidths=1.8)
            handles.append(mlines.Line2D([], [], color="C0", lw=1.8,
                                         label="certified (a cylinder along this slice)" if region.quotient
                                         else "certified region"))
    # where the linear law u = u_eq - k dx (4.7) meets the bound on this slice
    k = np.asarray(linear.gain, dtype=float).reshape(-1, plant.n_states)
    ueq = np.atleast_1d(np.asarray(linear.u_eq, dtype=float))
    umax = np.atleast_1d(np.asarray(linear.u_max, dtype=float))
    da, dv = A - point[i], V - point[j]
    # (not for a hyper-cylinder, Remark 4.1.2: there the law acts on the state less its shift
    # along Ker A, which a line on the slice does not show)
    if linear.kind != "line":
        for r in range(k.shape[0]):
            u = ueq[r] - k[r, i] * da - k[r, j] * dv
            if np.nanmax(np.abs(u)) >= umax[r]:
                ax.contour(A, V, np.abs(u) - umax[r], levels=[0], colors=["C3"], linewidths=0.9, linestyles=":")
        handles.append(mlines.Line2D([], [], color="C3", ls=":",
                                     label="the linear law at the input bound |u| = u_max"))
    # a certified set small beside L: an inset shows it enlarged
    if certified and not region.empty:
        if ell is not None:
            cb = [point[i] + ell[:, 0].min(), point[i] + ell[:, 0].max(),
                  point[j] + ell[:, 1].min(), point[j] + ell[:, 1].max()]
        else:
            cp, cbnd = region_slice(region, point, i, j, periodic=per)
            cb = ([cp[cbnd, 0].min(), cp[cbnd, 0].max(), cp[cbnd, 1].min(), cp[cbnd, 1].max()]
                  if cbnd.all() else list(box))
        if cb[1] - cb[0] < 0.1 * (xlim[1] - xlim[0]) and cb[3] - cb[2] < 0.1 * (ylim[1] - ylim[0]):
            ins = ax.inset_axes((0.04, 0.04, 0.36, 0.36))
            wa, wv = 0.25 * (cb[1] - cb[0]) + 1e-12, 0.25 * (cb[3] - cb[2]) + 1e-12
            ix, iy = (cb[0] - wa, cb[1] + wa), (cb[2] - wv, cb[3] + wv)
            Ai, Vi = np.meshgrid(np.linspace(*ix, 200), np.linspace(*iy, 200))
            q = np.tile(point, (Ai.size, 1))
            q[:, i], q[:, j] = Ai.ravel(), Vi.ravel()
            mi = np.asarray(region.margin(q), dtype=float).reshape(Ai.shape)
            ins.contourf(Ai, Vi, mi, levels=[0, np.inf], colors=["C0"], alpha=0.25)
            if np.any(mi < 0) and np.any(mi >= 0):
                ins.contour(Ai, Vi, mi, levels=[0], colors=["C0"], linewidths=1.5)
            ins.plot(point[i], point[j], "k+", ms=8)
            ins.set_xlim(*ix)
            ins.set_ylim(*iy)
            ins.tick_params(labelsize=6)
            ins.set_title("certified set, enlarged", fontsize=7)
            ins.grid(alpha=0.3)
            ax.indicate_inset_zoom(ins, edgecolor="0.4")
    if samples > 0:
        starts, ok, held_s = empirical_basin(plan, a, i, j, xlim, ylim, samples, seed)
        ax.scatter(starts[ok, i], starts[ok, j], s=6, c="#2a9d55", linewidths=0, zorder=3)
        ax.scatter(starts[~ok, i], starts[~ok, j], s=9, c="#d1495b", marker="x", linewidths=0.8, zorder=3)
        handles.append(mlines.Line2D([], [], color="#2a9d55", marker="o", ls="", ms=4,
                                     label=f"caught and held {held_s:g} s ({int(ok.sum())} of {samples})"))
        handles.append(mlines.Line2D([], [], color="#d1495b", marker="x", ls="", ms=5,
                                     label=f"not ({int((~ok).sum())})"))
    ax.plot(point[i], point[j], "k+", ms=10, mew=1.5)
    handles.append(mlines.Line2D([], [], color="k", marker="+", ls="", ms=10, label="the hold's point"))
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_xlabel(_label(names[i], unit[names[i]]))
    ax.set_ylabel(_label(names[j], unit[names[j]]))
    others = [f"{n} = {point[q]:.3g}" for q, n in enumerate(names) if q not in (i, j)]
    title = f"{Path(plan.filename).name}: region of {atom} ({a.controller_name or 'hold'}) on the {names[i]}, {names[j]} slice"
    sub = ("through its point" + (f" ({', '.join(others)})" if others else ""))
    if certified:
        sub += (f"\ncertified on {region.n_samples:,} samples: the fraction failing is below "
                f"{region.confidence_bound:.1e} (95 % confidence)")
    ax.set_title(title + "\n" + sub, fontsize=9, loc="left")
    ax.legend(handles=handles, fontsize=8, loc="upper right", framealpha=0.85)
    ax.grid(alpha=0.3)
    return save_figure(fig, out, force=force)


def empirical_basin(plan: Plan, atom: Any, i: int, j: int, xlim: tuple[float, float], ylim: tuple[float, float],
                    samples: int, seed: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Which starts on the slice the hold catches: ``samples`` starts uniform over the window
    (coordinates ``i``, ``j``; the others at the hold's point), each running the hold alone on
    the simulated plant in the batch engine for its own duration, or for twice its catch dwell
    when it has none.  A start succeeds when that run completes (caught within the dwell, never
    leaving the region after).  Returns the starts, the successes and the time held."""
    import dataclasses

    from dmdl.automaton.batch import BatchExecutor

    held = atom.duration if atom.duration is not None else 2.0 * atom.catch_dwell
    one = dataclasses.replace(atom, duration=held, make_until=None, until=None)
    sub = dataclasses.replace(plan, atoms=[one], duration=None)
    rng = np.random.default_rng(seed)
    X = np.tile(np.asarray(atom.point, dtype=float), (samples, 1))
    X[:, i] = rng.uniform(*xlim, samples)
    X[:, j] = rng.uniform(*ylim, samples)
    res = BatchExecutor(sub, samples, x0=X).run()
    return X, np.array([s == "completed" for s in res.status]), float(held)
