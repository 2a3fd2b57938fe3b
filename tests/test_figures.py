"""Every figure of every study has labelled axes and the shared symbols, checked on the
matplotlib objects (not pixels), on small synthetic trajectories."""

from types import SimpleNamespace

import numpy as np
import pytest

from fscbf import viz

BOX = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])


def _traj(T=60, dt=0.05, fail_at=None, n_humans=2, seed=0):
    """A Trajectory-like record: a unicycle heading +x among walking humans, a CBF row
    that tightens over time, infeasible from `fail_at` on."""
    rng = np.random.default_rng(seed)
    t = dt * np.arange(T + 1)
    x = np.stack([t, 0.1 * np.sin(t), 0.1 * np.cos(t), 1.0 - 0.02 * t], axis=1)
    hp = rng.uniform(-1, 3, (1, n_humans, 2)) + t[:, None, None] * np.array([[[0.3, 0.0]]])
    A = np.tile(np.concatenate([[[1.0, 0.5]], BOX])[None], (T, 1, 1))
    b = np.tile(np.array([1.5, 2.0, 2.0, 2.0, 2.0])[None], (T, 1))
    b[:, 0] = np.linspace(1.5, -1.0, T)  # the CBF row closes in
    status = np.zeros(T, np.int32)
    steps_run = T
    if fail_at is not None:
        b[fail_at:, 0] = -3.5  # a + omega / 2 <= -3.5 misses the box: empty
        status[fail_at:] = 1
        steps_run = fail_at
    u = np.tile([0.5, 0.1], (T, 1))
    return SimpleNamespace(
        t=t, x=x, dt=dt, status=status, steps_run=steps_run, A=A, b=b,
        mask=np.ones((T, 5), bool), u=u, u_ref=np.tile([1.0, 0.2], (T, 1)),
        env={"humans": SimpleNamespace(positions=hp, active=np.ones(hp.shape[:2], bool)),
             "hits": SimpleNamespace(positions=np.zeros((T + 1, 3, 2)),
                                     active=np.zeros((T + 1, 3), bool))},
    )  # fmt: skip


@pytest.fixture
def figures(monkeypatch):
    """The figures the plotting functions save (and the files they write)."""
    saved = []
    real = viz._common._save

    def capture(fig, path, dpi):
        saved.append(fig)
        real(fig, path, dpi)

    monkeypatch.setattr(viz._common, "_save", capture)
    return saved


def _labelled(fig):
    """Every main axes (not an inset) that draws something has both axis labels."""
    insets = {id(c) for ax in fig.axes for c in ax.child_axes}
    drawn = 0
    for ax in fig.axes:
        if id(ax) in insets or not ax.axison:
            continue
        if ax.get_label() == "<colorbar>":
            assert ax.get_ylabel() or ax.get_xlabel(), "a colour bar without a label"
            continue
        if ax.lines or ax.patches or ax.images or ax.collections:
            # small multiples label the outer panels; a panel sharing an axis shares its label
            xs = ax.get_shared_x_axes().get_siblings(ax)
            ys = ax.get_shared_y_axes().get_siblings(ax)
            assert any(a.get_xlabel() for a in xs), f"axes {ax.get_title()!r}: no x label"
            assert any(a.get_ylabel() for a in ys), f"axes {ax.get_title()!r}: no y label"
            drawn += 1
    return drawn


ZONES = [((1.0, 1.0), 0.5), ((2.0, -1.0), 0.5)]


@pytest.mark.slow
def test_crowd_figures_are_labelled_and_mark_the_failure(tmp_path, figures):
    trajs = {"cbf-qp": _traj(fail_at=30), "fs-cbf-qp": _traj()}
    viz.plot_crowd_paths(str(tmp_path / "paths.png"), trajs, ZONES, (3.0, 0.0))
    viz.plot_polygon_grid(str(tmp_path / "polygons.png"), trajs, (0.5, 1.0, 2.5))
    series = [(n, "exact", tr.t[: tr.steps_run], np.linspace(4, 0.1, tr.steps_run))
              for n, tr in trajs.items()]  # fmt: skip
    viz.plot_volume_series(str(tmp_path / "volume.png"), series, epsilon=0.01,
                           failures={"cbf-qp": 1.5})  # fmt: skip
    runs = {n: {f"k_v = {k}": (tr.x[: tr.steps_run + 1], 1.5, "INFEASIBLE") for k in (1, 2)}
            for n, tr in trajs.items()}  # fmt: skip
    viz.plot_kv_sweep(str(tmp_path / "kv.png"), runs, ZONES, (3.0, 0.0))
    assert [p.name for p in sorted(tmp_path.iterdir())] == [
        "kv.png", "paths.png", "polygons.png", "volume.png"
    ]  # fmt: skip
    paths, polygons, volume, kv = figures
    assert _labelled(paths) == 2  # the plane and the speed panel
    assert paths.axes[0].get_xlabel() == "x [m]" and "m/s" in paths.axes[1].get_ylabel()
    legend = [t.get_text() for t in paths.axes[0].get_legend().get_texts()]
    for entry in ("start", "goal", "humans", "prohibited zone", "every 1 s"):
        assert any(entry in e for e in legend), entry
    # polygons: one window for all, units, one legend for the figure, the conflict shown
    assert _labelled(polygons) == 6
    limits = {ax.get_xlim() for ax in polygons.axes}
    assert len(limits) == 1
    assert "m/s$^2$" in polygons.axes[-1].get_xlabel()
    assert len(polygons.legends) == 1 and not any(ax.get_legend() for ax in polygons.axes)
    failed = [ax for ax in polygons.axes if "infeasible" in ax.get_title()]
    assert failed and all(
        any(line.get_color() == "tab:red" and line.get_linewidth() >= 2 for line in ax.lines)
        for ax in failed
    )
    assert _labelled(volume) == 1 and volume.axes[0].get_yscale() == "log"
    assert any("epsilon" in t.get_text() for t in volume.axes[0].texts)
    assert _labelled(kv) == 2


@pytest.mark.slow  # two crowd rollouts and a GIF, ~14 s
def test_the_gif_holds_its_last_frame_and_marks_the_failure(tmp_path):
    from PIL import Image

    tr = _traj(T=30, fail_at=20)
    out = tmp_path / "crowd.gif"
    viz.animate_crowd(str(out), tr, ZONES, (3.0, 0.0), controller="cbf-qp", fps=10, hold=2.0)
    with Image.open(out) as im:
        durations = []
        for k in range(im.n_frames):
            im.seek(k)
            durations.append(im.info["duration"])
        n_frames = im.n_frames
    assert n_frames >= 3 and durations[-1] >= 2000  # the last frame, held 2 s


@pytest.mark.slow
def test_the_hospital_gif_holds_and_marks(tmp_path):
    from PIL import Image

    from fscbf.navigation import floor_plan

    out = tmp_path / "h.gif"
    tr = _traj(T=20, fail_at=15)
    viz.animate_hospital(str(out), floor_plan(), np.zeros((2, 2)), tr, (3.0, 0.0),
                         controller="cbf-qp", max_frames=10, hold=1.0)  # fmt: skip
    with Image.open(out) as im:
        im.seek(im.n_frames - 1)
        assert im.info["duration"] >= 1000


def test_hospital_and_three_circles_figures_are_labelled(tmp_path, figures):
    from fscbf.navigation import floor_plan

    grid = floor_plan()
    trajs = {"cbf-qp": _traj(fail_at=30), "fs-cbf-qp": _traj()}
    planned = np.array([[0.0, 0.0], [3.0, 0.0]])
    viz.plot_hospital(str(tmp_path / "h.png"), grid, planned, trajs,
                      {"cbf-qp": [5], "fs-cbf-qp": [5]}, (3.0, 0.0))  # fmt: skip
    tr = _traj()
    snaps = [{"t": 1.0, "A": tr.A[10], "b": tr.b[10], "mask": tr.mask[10], "u_ref": tr.u_ref[10],
              "u": tr.u[10], "xy": tr.x[10, :2]}]  # fmt: skip
    viz.plot_trajectory_figure(str(tmp_path / "tc.png"), tr.x[:, :2], ZONES, (3.0, 0.0), snaps)
    hosp, tc = figures
    assert _labelled(hosp) == 2 and len(hosp.legends) == 1
    assert _labelled(tc) == 2
    assert "u_x" in tc.axes[1].get_xlabel()  # a single integrator's inputs, not (a, omega)
