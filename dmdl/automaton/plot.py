"""Pictures of a run (the ``plot`` extra, matplotlib).

Left: states and input against time, the modes as coloured bands, transitions as dashed
lines, the input bound as dotted lines.  Right: the phase portrait of the pendulum link with
the region of attraction of each hold drawn as the slice of ``L`` (Thm 4.1.2) through the
hold's point in that link's plane; for a certified region (:mod:`dmdl.control.certify`) the
certified set solid and the ``L`` of the linearisation it lies in dashed.
"""

from __future__ import annotations

__all__ = ["plot_run", "plot_path", "PlotUnavailable", "PlotPathError"]

import os
from pathlib import Path
from typing import Any

import numpy as np

from dmdl import __version__
from dmdl.automaton.history import History
from dmdl.automaton.plan import Plan
from dmdl.control.certify import CertifiedRegion
from dmdl.errors import DmdlError
from dmdl.io.outputs import MARK, OutputError, check_output, open_output


class PlotUnavailable(DmdlError, ImportError):
    """matplotlib is not installed."""


class PlotPathError(DmdlError, ValueError):
    """The picture cannot be written there: no such directory, not writable, unknown format."""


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


def _link_index(plan: Plan) -> tuple[int, int] | None:
    """The pendulum link's angle and velocity columns: the last angle with a ``_dot`` partner."""
    names = plan.plant.state_names
    for name in reversed(plan.plant.angles):
        if f"{name}_dot" in names:
            return names.index(name), names.index(f"{name}_dot")
    if len(names) >= 2:
        return 0, 1
    return None


def plot_run(history: History, plan: Plan, path: str | Path, result: Any = None, *, force: bool = False) -> Path:
    """Write the run's picture to ``path`` (PNG, SVG or PDF by suffix; see :func:`plot_path`,
    which gives the file written, also returned)."""
    out = plot_path(path, force=force)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise PlotUnavailable(
            "plotting needs matplotlib: install the plot extra with  pip install 'dmdl[plot]'"
        ) from None
    t, x, u = history.arrays()
    plant = plan.plant
    n, m = plant.n_states, plant.n_inputs
    link = _link_index(plan)
    fig = plt.figure(figsize=(14, 2.0 * (n + m) ** 0.8 + 2.5), constrained_layout=True)
    grid = fig.add_gridspec(n + m, 2, width_ratios=[2.2, 1])
    axes = [fig.add_subplot(grid[i, 0]) for i in range(n + m)]
    for a in axes[1:]:
        a.sharex(axes[0])
    segments = history.segments()
    modes = list(dict.fromkeys(s[0] for s in segments))
    palette = plt.get_cmap("tab10")
    colour = {mode: palette(i % 10) for i, mode in enumerate(modes)}
    for ax in axes:
        for mode, t0, t1 in segments:
            ax.axvspan(t0, t1 if t1 > t0 else t0 + plan.dt, color=colour[mode], alpha=0.13, lw=0)
        for tr in history.transitions:
            ax.axvline(tr.get("t_located", tr["t"]), color="0.35", ls="--", lw=0.7)
        ax.grid(alpha=0.3)
    for i, name in enumerate(plant.state_names):
        axes[i].plot(t, x[:, i], color="C0", lw=1.2)
        axes[i].set_ylabel(name)
    for k in range(m):
        ax = axes[n + k]
        ax.step(t, u[:, k], where="post", color="C3", lw=1.0)
        ax.axhline(plan.u_max[k], color="C3", ls=":", lw=0.8)
        ax.axhline(-plan.u_max[k], color="C3", ls=":", lw=0.8)
        ax.set_ylabel(plant.input_names[k])
    axes[-1].set_xlabel("t (s)")
    handles = [plt.Rectangle((0, 0), 1, 1, color=colour[mo], alpha=0.35) for mo in modes]
    axes[0].legend(handles, modes, loc="upper right", fontsize=8, ncol=min(len(modes), 4), framealpha=0.8)
    title = f"{Path(plan.filename).name}: {plant.name}"
    if result is not None:
        title += f"  ({result.status}, {result.duration_s:.2f} s, max |u| = {result.max_abs_u:.3g})"
    axes[0].set_title(title, loc="left", fontsize=10)
    # phase portrait of the link, with each hold's region of attraction
    ph = fig.add_subplot(grid[:, 1])
    if link is not None:
        i, j = link
        ang = x[:, i]
        is_angle = plant.state_names[i] in plant.angles
        shown = np.unwrap(ang) if is_angle else ang
        wrapped = is_angle and float(np.ptp(shown)) > 3 * np.pi
        if wrapped:
            # a link that goes round (turns, circling): draw it on the circle, broken at each wrap
            shown = (ang + np.pi) % (2 * np.pi) - np.pi
        for mode, t0, t1 in segments:
            sel = (t >= t0) & (t <= t1)
            a_sel, v_sel = shown[sel].astype(float), x[sel, j].astype(float)
            if wrapped and a_sel.size > 1:
                breaks = np.flatnonzero(np.abs(np.diff(a_sel)) > np.pi) + 1
                a_sel = np.insert(a_sel, breaks, np.nan)
                v_sel = np.insert(v_sel, breaks, np.nan)
            ph.plot(a_sel, v_sel, color=colour[mode], lw=1.0)
        ph.plot(shown[0], x[0, j], "ko", ms=4, label="start")
        ph.plot(shown[-1], x[-1, j], "k*", ms=8, label="end")
        _draw_regions(ph, plan, i, j, shown, x[:, j])
        ph.set_xlabel(f"{plant.state_names[i]} (rad)" if is_angle else plant.state_names[i])
        ph.set_ylabel(plant.state_names[j])
        certified = any(isinstance(a.region, CertifiedRegion) for a in plan.atoms)
        ph.set_title("link phase portrait; grey: each hold's certified region (solid) inside L (dashed), slices"
                     if certified else "link phase portrait; grey: each hold's region L (slice)", fontsize=9)
        ph.legend(fontsize=8, loc="lower right")
        ph.grid(alpha=0.3)
    fmt = out.suffix[1:].lower()
    try:
        with open_output(out, "plot", force=force, binary=True) as fh:
            fig.savefig(fh, format=fmt, dpi=110, metadata=_metadata(fmt))
    except OutputError as exc:
        raise PlotPathError(str(exc)) from None
    except (OSError, RuntimeError, ValueError) as exc:
        raise PlotPathError(f"cannot write the plot to {out}: {getattr(exc, 'strerror', None) or exc}") from None
    finally:
        plt.close(fig)
    return out


def _draw_regions(ax: Any, plan: Plan, i: int, j: int, ang: np.ndarray, vel: np.ndarray) -> None:
    drawn = set()
    lo, hi = float(np.nanmin(ang)), float(np.nanmax(ang))
    vlo, vhi = float(np.nanmin(vel)), float(np.nanmax(vel))
    pad_a, pad_v = 0.15 * (hi - lo) + 0.2, 0.15 * (vhi - vlo) + 0.2
    A, V = np.meshgrid(np.linspace(lo - pad_a, hi + pad_a, 240), np.linspace(vlo - pad_v, vhi + pad_v, 200))
    for atom in plan.atoms:
        if atom.region is None or atom.point is None or atom.name in drawn:
            continue
        drawn.add(atom.name)
        pts = np.tile(atom.point, (A.size, 1))
        pts[:, i] = A.ravel()
        pts[:, j] = V.ravel()
        try:
            marg = np.asarray(atom.region.margin(pts), dtype=float).reshape(A.shape)
        except Exception:  # a region that cannot be sliced is simply not drawn
            continue
        # a certified region (dmdl.control.certify): draw it solid and the linear L it lies in dashed
        linear = atom.region.linear if isinstance(atom.region, CertifiedRegion) else None
        if linear is not None:
            try:
                lmarg = np.asarray(linear.margin(pts), dtype=float).reshape(A.shape)
            except Exception:  # noqa: BLE001 - as above: what cannot be sliced is not drawn
                lmarg = None
            if lmarg is not None and np.any(lmarg >= 0):
                ax.contour(A, V, lmarg, levels=[0], colors=["0.45"], linewidths=0.9, linestyles="--")
                # labelled at the slice's highest point, clear of the certified region's label
                k = np.unravel_index(np.argmax(np.where(lmarg >= 0, V, -np.inf)), lmarg.shape)
                ax.annotate(f"L (linearisation) of {atom.name}", (A[k], V[k]), fontsize=7, color="0.35",
                            xytext=(0, 3), textcoords="offset points", ha="center")
        if np.any(marg >= 0):
            # grey, so that the regions never share a colour with a mode's trajectory
            ax.contourf(A, V, marg, levels=[0, np.inf], colors=["0.6"], alpha=0.25)
            ax.contour(A, V, marg, levels=[0], colors=["0.35"], linewidths=1.0,
                       linestyles="-" if linear is not None else "--")
            k = np.unravel_index(np.argmax(marg), marg.shape)
            label = f"certified({atom.name})" if linear is not None else f"L({atom.name})"
            ax.annotate(label, (A[k], V[k]), fontsize=8, color="0.25")
