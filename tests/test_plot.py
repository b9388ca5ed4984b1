"""The figure of ``dmdl run --plot`` and ``dmdl plot LOG``, and ``dmdl roa`` (dmdl.automaton.plot).

What a new user found in the figure is checked on the figure itself: every axis has a unit,
the mode legend is clear of the traces, holds with one region share one legend entry, a link
that goes round is drawn wrapped to one turn (not as a ramp to hundreds of radians), and the
phase panel's limits hold both the trajectory and every region's slice.  Region slices are
compared with an independent reference: the region's own margin (zero on the boundary) and,
for a certified set, the ellipse computed from its matrix and level.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from conftest import SCRIPTS, dmdl, run_quiet  # noqa: E402
from dmdl.automaton import plot as P  # noqa: E402
from dmdl.io.logread import read_log  # noqa: E402
from dmdl.io.outputs import is_previous_output  # noqa: E402

ALL = sorted(SCRIPTS.glob("*.chor"))


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("plotlogs")
    out = {}
    for s in ALL:
        out[s.stem] = d / f"{s.stem}.jsonl"
        run_quiet(s, out[s.stem])
    out["swingup.csv"] = d / "swingup.csv"
    run_quiet(SCRIPTS / "swingup.chor", out["swingup.csv"])
    return out


def _plan(name: str):
    from dmdl.checker import check_file

    res = check_file(SCRIPTS / name, simulate=False)
    assert res.plan is not None
    return res.plan


# -- angles ----------------------------------------------------------------------------------------


def test_a_link_that_goes_round_is_wrapped_with_a_break_at_each_wrap():
    t = np.linspace(0, 10, 2001)
    a = -36.0 * t  # a ramp to -360 rad: 57 turns
    shown, wraps, centre = P.display_angle(a)
    assert wraps and centre in (0.0, math.pi)
    assert np.all(shown > centre - math.pi - 1e-12) and np.all(shown <= centre + math.pi + 1e-12)
    # the same angle: equal sines and cosines
    assert np.allclose(np.cos(shown), np.cos(a), atol=1e-9) and np.allclose(np.sin(shown), np.sin(a), atol=1e-9)
    y, tt = P._breaks(shown, t)
    # one break per wrap: the turns it made
    assert int(np.isnan(y).sum()) == int(np.sum(np.abs(np.diff(shown)) > math.pi))
    assert abs(int(np.isnan(y).sum()) - 360.0 / (2 * math.pi)) <= 1.0
    # between breaks the line is continuous
    d = np.diff(y)
    assert np.all(np.abs(d[np.isfinite(d)]) < math.pi)


def test_a_link_resting_at_pi_is_wrapped_about_pi_and_one_within_a_turn_is_left_alone():
    # hangs at pi for a while, then goes round: wrapped about pi it does not jump while hanging
    a = np.concatenate([math.pi + 0.05 * np.sin(np.linspace(0, 20, 500)), math.pi + np.linspace(0, 30, 500)])
    shown, wraps, centre = P.display_angle(a)
    assert wraps and centre == pytest.approx(math.pi)
    assert not np.any(np.abs(np.diff(shown[:500])) > math.pi)
    small = np.array([3.0, 3.1, 3.2, 3.3])
    s2, w2, _ = P.display_angle(small)
    assert not w2 and np.array_equal(s2, small)
    # a rig's encoder that wraps at +-pi, within one turn: made continuous, not wrapped
    enc = (np.array([3.0, 3.1, 3.2, 3.3]) + math.pi) % (2 * math.pi) - math.pi
    s3, w3, _ = P.display_angle(enc)
    assert not w3 and np.allclose(np.diff(s3), 0.1)


# -- regions on a slice ----------------------------------------------------------------------------


@pytest.mark.parametrize("script, atom, pair", [
    ("swingup.chor", "balance", ("theta2", "theta2_dot")),
    ("double_dd.chor", "hold_dd", ("theta3", "theta3_dot")),
    ("double_ud.chor", "hold_ud", ("theta2", "theta3")),
    ("cart_swingup.chor", "balance", ("theta2", "theta2_dot")),
])
def test_a_certified_slice_is_the_ellipse_of_its_matrix_and_level(script, atom, pair):
    plan = _plan(script)
    hold = next(a for a in plan.atoms if a.name == atom)
    region = hold.region
    names = plan.plant.state_names
    i, j = names.index(pair[0]), names.index(pair[1])
    ell = P.ellipse_of_slice(region.M, region.c, i, j)
    assert ell is not None
    pts = np.tile(hold.point, (len(ell), 1))
    pts[:, i] += ell[:, 0]
    pts[:, j] += ell[:, 1]
    # on the boundary of the region, by the region's own margin (sqrt(c) - sqrt(dx'M dx))
    assert np.max(np.abs(region.margin(pts))) < 1e-9 * math.sqrt(region.c)
    # the rays find the same boundary: the radius along each ray equals the ellipse's
    bnd, bounded = P.region_slice(region, hold.point, i, j, periodic=(pair[0] in plan.plant.angles, False))
    assert bounded.all()
    d = bnd - np.array([hold.point[i], hold.point[j]])
    S = region.M[np.ix_([i, j], [i, j])]
    level = np.einsum("ki,ij,kj->k", d, S, d)
    assert level == pytest.approx(np.full(len(d), region.c), rel=1e-6)


def test_a_cylinder_has_no_ellipse_and_its_slice_is_unbounded_along_it():
    plan = _plan("swingup.chor")
    hold = next(a for a in plan.atoms if a.name == "balance")
    names = plan.plant.state_names
    i, j = names.index("theta1"), names.index("theta2")
    assert hold.region.quotient  # Ker A is the arm angle (Remark 4.1.2)
    assert P.ellipse_of_slice(hold.region.M, hold.region.c, i, j) is None
    _, bounded = P.region_slice(hold.region, hold.point, i, j, periodic=(True, True))
    th = np.linspace(0, 2 * np.pi, bounded.size, endpoint=False)
    # unbounded exactly along the arm's direction (rays with no theta2 component)
    assert not bounded[np.abs(np.sin(th)) < 1e-12].any() and bounded[np.abs(np.sin(th)) > 0.2].all()


def test_holds_with_one_region_share_one_entry():
    regs = P._distinct_regions(_plan("turns.chor"))
    assert [r.names for r in regs] == [["rest", "settle"]]
    regs = P._distinct_regions(_plan("swingup.chor"))
    assert sorted(n for r in regs for n in r.names) == ["balance", "settle"] and len(regs) == 2


def test_units():
    from dmdl import plants

    u = P.units(plants.load("rotary_pendulum"))
    assert (u["theta1"], u["theta2_dot"], u["u"]) == ("rad", "rad/s", "rad/s^2")
    assert P.units(plants.load("pendulum"))["u"] == "normalised"
    assert P.units(plants.load("torus"))["u1"] == "rad/s"


# -- the figure ------------------------------------------------------------------------------------


def _check_figure(fig, tr):
    axes = fig.axes
    plant = tr.plant
    n, m = plant.n_states, plant.n_inputs
    time_axes, ph = axes[:n + m], axes[n + m]
    for ax in time_axes:
        assert ax.get_ylabel().strip()
    for k, name in enumerate(plant.state_names):
        label = time_axes[k].get_ylabel()
        assert label.startswith(name) and ("(" in label) == bool(P.units(plant)[name])
        ys = np.concatenate([ln.get_ydata() for ln in time_axes[k].get_lines() if len(ln.get_ydata()) > 2])
        ys = ys[np.isfinite(ys)]
        if name in plant.angles:
            # never a ramp: within one turn (plus the axis's margin) when it goes round
            shown, wraps, c = P.display_angle(tr.x[:, k])
            if wraps:
                assert ys.min() > c - math.pi - 1e-9 and ys.max() <= c + math.pi + 1e-9
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    assert fig.legends, "no mode legend"
    for leg in fig.legends:  # the modes', the regions': below the axes, clear of every trace
        lb = leg.get_window_extent(r)
        for ax in axes:
            assert not lb.overlaps(ax.get_window_extent(r)), "a legend is over a trace"
    modes = [t.get_text() for t in fig.legends[0].get_texts()]
    assert modes == list(dict.fromkeys(tr.mode))
    # the phase panel holds the whole trajectory and every bounded region slice
    link = P._link_index(plant)
    if link is not None:
        i, j = link
        a = tr.x[:, i]
        if plant.state_names[i] in plant.angles:
            a, _, centre = P.display_angle(a)
        v = tr.x[:, j]
        (x0, x1), (y0, y1) = ph.get_xlim(), ph.get_ylim()
        fin = np.isfinite(a) & np.isfinite(v)
        assert x0 <= a[fin].min() and a[fin].max() <= x1 and y0 <= v[fin].min() and v[fin].max() <= y1
        core = [a[fin].min(), a[fin].max(), v[fin].min(), v[fin].max()]
        outer = list(core)
        per = (plant.state_names[i] in plant.angles, False)
        wrapped = plant.state_names[i] in plant.angles and P.display_angle(tr.x[:, i])[1]
        for reg in P._distinct_regions(tr.plan):
            if wrapped:
                continue  # the region's point is moved into the drawn turn
            scale = (max(np.ptp(a[fin]), 0.05), max(np.ptp(v[fin]), 0.05))
            own, bounded = P.region_slice(reg.region, reg.point, i, j, scale=scale, periodic=per)
            lin, lb_ = P.region_slice(reg.region.linear if reg.certified else reg.region, reg.point, i, j,
                                      scale=scale, periodic=per)
            for pts, ok, box in ((own, bounded, core), (lin, lb_, outer)):
                if ok.any():
                    b = pts[ok]
                    box[:] = [min(box[0], b[:, 0].min()), max(box[1], b[:, 0].max()),
                              min(box[2], b[:, 1].min()), max(box[3], b[:, 1].max())]
        outer = [min(outer[0], core[0]), max(outer[1], core[1]), min(outer[2], core[2]), max(outer[3], core[3])]
        # each hold's own region is in the panel; its L too, unless L is more than CLIP widths of
        # that larger: then the panel reaches CLIP widths out
        assert x0 <= core[0] + 1e-9 and core[1] - 1e-9 <= x1 and y0 <= core[2] + 1e-9 and core[3] - 1e-9 <= y1
        for (lo, hi), (l0, l1) in (((0, 1), (x0, x1)), ((2, 3), (y0, y1))):
            span = max(core[hi] - core[lo], 1e-3)
            assert l0 <= max(outer[lo], core[lo] - P.CLIP * span) + 1e-9
            assert min(outer[hi], core[hi] + P.CLIP * span) - 1e-9 <= l1
        texts = [t.get_text() for t in fig.legends[1].get_texts()] if len(fig.legends) > 1 else []
        assert len(texts) == len(set(texts))  # one entry per distinct region


@pytest.mark.parametrize("script", ALL, ids=[s.stem for s in ALL])
def test_the_figure_of_every_scripts_log(logs, script, tmp_path):
    import matplotlib.pyplot as plt

    log = read_log(logs[script.stem])
    ctx = P.log_context(log)
    assert ctx.plan is not None and ctx.u_max is not None and not ctx.warnings
    tr = P.trace_of_log(log, ctx)
    fig = P._figure(tr)
    try:
        _check_figure(fig, tr)
    finally:
        plt.close(fig)


def test_the_phase_panel_of_a_small_trajectory_in_a_large_region_shows_both(logs):
    import matplotlib.pyplot as plt

    log = read_log(logs["double_dd"])
    tr = P.trace_of_log(log, P.log_context(log))
    fig = P._figure(tr)
    try:
        ph = fig.axes[tr.plant.n_states + tr.plant.n_inputs]
        insets = [c for c in ph.child_axes]
        assert len(insets) == 1  # the trajectory, enlarged
        i, j = P._link_index(tr.plant)
        (x0, x1), (y0, y1) = insets[0].get_xlim(), insets[0].get_ylim()
        a, v = tr.x[:, i], tr.x[:, j]
        assert x0 <= a.min() and a.max() <= x1 and y0 <= v.min() and v.max() <= y1
        assert (x1 - x0) < 0.5 * np.ptp(ph.get_xlim())
    finally:
        plt.close(fig)


# -- dmdl plot -------------------------------------------------------------------------------------


def test_dmdl_plot_draws_a_csv_and_a_jsonl_log(logs, tmp_path):
    out = tmp_path / "a.png"
    p = dmdl("plot", str(logs["swingup"]), "-o", str(out))
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == f"plot: {out}" and is_previous_output(out, "plot")
    p = dmdl("plot", str(logs["swingup"]), "-o", str(out))  # its own picture: replaced
    assert p.returncode == 0, p.stderr
    # a CSV log says nothing of its run: found from its columns and dynamics, with a warning
    out2 = tmp_path / "b.svg"
    p = dmdl("plot", str(logs["swingup.csv"]), "-o", str(out2))
    assert p.returncode == 0 and "rotary_pendulum" in p.stderr and "--script" in p.stderr
    assert is_previous_output(out2, "plot")
    p = dmdl("plot", str(logs["swingup.csv"]), "--script", str(SCRIPTS / "swingup.chor"), "-o", str(out2))
    assert p.returncode == 0 and "warning" not in p.stderr


@pytest.mark.parametrize("case", ["foreign", "other-plant", "same-columns-other-plant", "no-dir", "not-ours",
                                  "format", "missing"])
def test_dmdl_plot_refuses_bad_input_with_exit_2(logs, tmp_path, case):
    out = tmp_path / "x.png"
    args = [str(logs["swingup"]), "-o", str(out)]
    if case == "foreign":
        f = tmp_path / "notes.csv"
        f.write_text("my,precious,data\n")
        args[0], msg = str(f), "not a dmdl log"
    elif case == "other-plant":
        args += ["--script", str(SCRIPTS / "turns.chor")]
        msg = "is a log of rotary_pendulum"
    elif case == "same-columns-other-plant":
        args = [str(logs["swingup.csv"]), "-o", str(out), "--script", str(SCRIPTS / "cart_swingup.chor")]
        msg = "not a log of cart_pendulum"
    elif case == "no-dir":
        out = tmp_path / "none" / "x.png"
        args[2], msg = str(out), "does not exist"
    elif case == "not-ours":
        out.write_bytes(b"\x89PNG\r\n\x1a\nmine")
        msg = "refusing to overwrite"
    elif case == "format":
        out = tmp_path / "x.xyz"
        args[2], msg = str(out), "unsupported picture format"
    else:
        args[0], msg = str(tmp_path / "gone.jsonl"), "cannot read"
    p = dmdl("plot", *args)
    assert p.returncode == 2 and msg in p.stderr and "Traceback" not in p.stderr, p.stderr
    if case != "not-ours":
        assert not out.exists()
    else:
        assert out.read_bytes() == b"\x89PNG\r\n\x1a\nmine"


# -- dmdl roa --------------------------------------------------------------------------------------


def test_dmdl_roa_draws_a_hold_and_refuses_what_is_not_one(tmp_path):
    out = tmp_path / "r.png"
    p = dmdl("roa", str(SCRIPTS / "swingup.chor"), "balance", "-o", str(out))
    assert p.returncode == 0 and is_previous_output(out, "plot"), p.stderr
    p = dmdl("roa", str(SCRIPTS / "double_ud.chor"), "hold_ud", "--slice", "theta2,theta3", "-o", str(out))
    assert p.returncode == 0, p.stderr
    for args, msg in ((["pump"], "is a move, not a hold"), (["balanc"], "did you mean 'balance'"),
                      (["balance", "--slice", "theta1,nope"], "unknown state"),
                      (["balance", "--slice", "theta1,theta1"], "two different states"),
                      (["balance", "--slice", "theta1"], "two state names")):
        p = dmdl("roa", str(SCRIPTS / "swingup.chor"), *args, "-o", str(tmp_path / "y.png"))
        assert p.returncode == 2 and msg in p.stderr and "Traceback" not in p.stderr, p.stderr
        assert not (tmp_path / "y.png").exists()
    bad = tmp_path / "bad.chor"
    bad.write_text("plant nope\n")
    p = dmdl("roa", str(bad), "x", "-o", str(tmp_path / "y.png"))
    assert p.returncode == 1 and not (tmp_path / "y.png").exists()
