"""Pictures of statistical verdicts: the empirical basin of ``dmdl verify --plot`` and the
heatmap of ``dmdl sweep --plot`` (matplotlib, the ``plot`` extra)."""

from __future__ import annotations

__all__ = ["plot_basin", "plot_sweep", "basin_region"]

from pathlib import Path
from typing import Any

import numpy as np

from dmdl.errors import DmdlError


class VerifyPlotError(DmdlError, ValueError):
    """A verdict picture that cannot be drawn (nothing perturbed, no matplotlib)."""


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise VerifyPlotError("--plot needs matplotlib: pip install 'dmdl[plot]'") from None
    return plt


def basin_region(plan: Any) -> Any:
    """The hold whose region the starts are drawn over: the first atom if it is a hold with a
    region (the starts lie around its point), else the first hold with one; None if none."""
    holds = [a for a in plan.atoms if a.kind == "hold" and a.region is not None]
    if plan.atoms and plan.atoms[0] in holds:
        return plan.atoms[0]
    return holds[0] if holds else None


def _slice_margin(region: Any, center: np.ndarray, i: int, j: int, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    from dmdl.automaton.vguards import region_margin

    X = np.tile(center, (A.size, 1))
    X[:, i], X[:, j] = A.ravel(), B.ravel()
    return region_margin(region)(X).reshape(A.shape)


def plot_basin(plan: Any, pert: Any, verdict: Any, path: Path, *, force: bool = False) -> Path:
    """Success and failure of every sample at its start, on the two most perturbed coordinates
    (the widest ``--perturb``), over the certified region of the hold the starts lie in and its
    linear region L (the set where the hold's input is unsaturated), sliced through the start."""
    from dmdl.automaton.ensemble import sample_setups
    from dmdl.automaton.plot import save_figure

    if not pert.starts:
        raise VerifyPlotError("--plot draws the starts: give at least one --perturb NAME=W")
    plt = _pyplot()
    order = sorted(pert.starts, key=lambda s: -s[2])[:2]
    names = [s[0] for s in order]
    idx = [s[1] for s in order]
    # every sample run (a partial verdict's need not be 0..n-1), not the failures kept for the JSON
    ks = [k for k, _ in verdict.ran]
    n = len(ks)
    starts = np.array([s[0] for s in sample_setups(plan, pert, verdict.seed, ks)]).reshape(n, -1)
    ok = np.array([good for _, good in verdict.ran], dtype=bool)
    fig, ax = plt.subplots(figsize=(6.4, 5.2), dpi=110)
    xs = starts[:, idx[0]]
    ys = starts[:, idx[1]] if len(idx) > 1 else np.arange(n)
    ax.scatter(xs[ok], ys[ok], s=8, c="#2a9d55", label=f"completed ({int(ok.sum())})", linewidths=0)
    ax.scatter(xs[~ok], ys[~ok], s=12, c="#d1495b", marker="x", label=f"failed ({int((~ok).sum())})")
    hold = basin_region(plan)
    if hold is not None and len(idx) > 1:
        from dmdl.control.certify import CertifiedRegion

        c = np.array(plan.x0, dtype=float)
        pad = [max(s[2] * 1.6, 1e-6) for s in order]
        a = np.linspace(c[idx[0]] - pad[0], c[idx[0]] + pad[0], 241)
        b = np.linspace(c[idx[1]] - pad[1], c[idx[1]] + pad[1], 241)
        A, B = np.meshgrid(a, b)
        regions = [(hold.region, "-", f"certified region of {hold.name}")]
        if isinstance(hold.region, CertifiedRegion) and getattr(hold.region, "linear", None) is not None:
            regions.append((hold.region.linear, "--", f"L({hold.name}), linear"))
        for reg, style, label in regions:
            try:
                M = _slice_margin(reg, c, idx[0], idx[1], A, B)
            except Exception:  # noqa: BLE001 - a region with no closed form on a slice: leave it out
                continue
            if np.nanmin(M) < 0 < np.nanmax(M):
                ax.contour(A, B, M, levels=[0.0], colors="#264653", linestyles=style, linewidths=1.2)
                ax.plot([], [], color="#264653", linestyle=style, label=label)
    units = ["rad/s" if nm.endswith("_dot") else "rad" for nm in names]
    ax.set_xlabel(f"{names[0]} at the start [{units[0]}]")
    ax.set_ylabel(f"{names[1]} at the start [{units[1]}]" if len(names) > 1 else "sample")
    lo, hi = verdict.interval
    ax.set_title(f"{Path(verdict.script).name}: {verdict.successes}/{verdict.samples} completed, "
                 f"p in [{lo:.3f}, {hi:.3f}] (95 %)", fontsize=10)
    ax.legend(loc="upper right", fontsize=8, framealpha=0.85)
    fig.tight_layout()
    return save_figure(fig, path, force=force)  # with dmdl's mark: the next --plot may replace it


def plot_sweep(axes: list[tuple[str, list[float]]], cells: list[dict[str, Any]], path: Path, *,
               force: bool = False) -> Path:
    """The success probability of every cell: a heatmap on two axes (others fixed to their
    first value is not done: two axes at most are drawn), or a line with intervals on one."""
    from dmdl.automaton.plot import save_figure

    plt = _pyplot()
    if len(axes) > 2:
        raise VerifyPlotError("--plot draws one or two grid axes")
    p = {tuple(c["values"][a] for a, _ in axes): (c["verdict"]["probability"] if c["status"] != "rejected" else np.nan)
         for c in cells}
    fig, ax = plt.subplots(figsize=(6.4, 4.6), dpi=110)
    if len(axes) == 1:
        name, vals = axes[0]
        ci = {c["values"][name]: c["verdict"]["interval"] for c in cells if c["status"] != "rejected"}
        xs = [v for v in vals if v in ci]
        ps = [p[(v,)] for v in xs]
        err = np.array([[p[(v,)] - ci[v][0], ci[v][1] - p[(v,)]] for v in xs]).T
        ax.errorbar(xs, ps, yerr=err, fmt="o-", color="#264653", capsize=3)
        ax.set_xlabel(name)
        ax.set_ylabel("success probability (95 % interval)")
        ax.set_ylim(-0.02, 1.02)
    else:
        (na, va), (nb, vb) = axes
        Z = np.array([[p.get((a, b), np.nan) for a in va] for b in vb])
        im = ax.imshow(Z, origin="lower", vmin=0, vmax=1, cmap="RdYlGn", aspect="auto")
        ax.set_xticks(range(len(va)), [f"{v:g}" for v in va])
        ax.set_yticks(range(len(vb)), [f"{v:g}" for v in vb])
        ax.set_xlabel(na)
        ax.set_ylabel(nb)
        for yi in range(len(vb)):
            for xi in range(len(va)):
                z = Z[yi, xi]
                ax.text(xi, yi, "rejected" if np.isnan(z) else f"{z:.2f}", ha="center", va="center", fontsize=8)
        fig.colorbar(im, ax=ax, label="success probability")
    fig.tight_layout()
    return save_figure(fig, path, force=force)  # with dmdl's mark: the next --plot may replace it
