"""Figures: the legends name the certified sets in V units and follow the colour convention."""

import matplotlib.colors as mcolors
import numpy as np
import pytest

from reachjax import plotting


@pytest.fixture
def captured(monkeypatch):
    """Legend (text, colour) pairs of every figure saved, captured before it is closed."""
    seen = []
    real_save = plotting._save

    def save(fig, path):
        legend = fig.axes[0].get_legend()
        seen.append([(t.get_text(), mcolors.to_hex(h.get_edgecolor() if hasattr(h, "get_edgecolor")
                                                   else h.get_color()))
                     for t, h in zip(legend.get_texts(), legend.legend_handles, strict=True)])
        return real_save(fig, path)

    monkeypatch.setattr(plotting, "_save", save)
    return seen


@pytest.mark.parametrize("sign,expected", [(1.0, ("V >= 0.05", "V >= 0.2")),
                                           (-1.0, ("V <= -0.05", "V <= -0.2"))])
def test_brt_slice_legend_in_value_units(tmp_path, captured, sign, expected):
    xs = ys = np.linspace(-1.0, 1.0, 41)
    gx, gy = np.meshgrid(xs, ys)
    oriented = 1.0 - np.hypot(gx, gy)          # sign * V, largest at the centre
    path = plotting.plot_brt_slice(xs, ys, oriented, oriented - 0.1, tmp_path / "s.png",
                                   levels=(0.05, 0.2), target_values=np.hypot(gx, gy) - 0.3,
                                   sign=sign)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (base_text, base_color), (adj_text, adj_color), (target_text, _) = captured[0]
    assert base_text == f"baseline ({expected[0]})" and adj_text == f"outlier-adjusted ({expected[1]})"
    assert base_color == mcolors.to_hex(plotting.BASELINE_COLOR)
    assert adj_color == mcolors.to_hex(plotting.ADJUSTED_COLOR)
    assert target_text == "target boundary l = 0"


def test_brt_slice_says_when_nothing_is_certified(tmp_path, captured):
    xs = ys = np.linspace(-1.0, 1.0, 11)
    values = np.zeros((11, 11))
    plotting.plot_brt_slice(xs, ys, values, values, tmp_path / "s.png", levels=(np.inf, np.inf))
    texts = [t for t, _ in captured[0]]
    assert texts == ["baseline: nothing certified", "outlier-adjusted: nothing certified"]


def test_brt_slice_hatches_the_no_go_zone(tmp_path, captured):
    xs = ys = np.linspace(-1.0, 1.0, 21)
    gx, gy = np.meshgrid(xs, ys)
    wall = np.maximum(np.abs(gx) - 0.1, -gy)        # g < 0 on a thin wall x in (-0.1, 0.1), y > 0
    plotting.plot_brt_slice(xs, ys, -gx, None, tmp_path / "s.png", levels=(0.5, np.inf),
                            avoid_values=wall, sign=-1.0)
    assert [t for t, _ in captured[0]] == ["baseline (V <= -0.5)", "no-go zone g < 0"]
    plotting.plot_brt_slice(xs, ys, -gx, None, tmp_path / "t.png", levels=(0.5, np.inf),
                            avoid_values=np.abs(wall) + 1.0, sign=-1.0)  # no zone here: no entry
    assert [t for t, _ in captured[1]] == ["baseline (V <= -0.5)"]


def test_figures_for_notebooks_draw_into_given_axes_and_return_the_figure():
    import matplotlib
    from matplotlib.figure import Figure

    backend = matplotlib.get_backend()
    sweep = {"volume": [0.2, 0.5, 0.8], "k": [0, 1, 3], "epsilon": [0.01, 0.02, 0.05]}
    fig = plotting.plot_sweep(sweep, epsilon_target=0.03)          # no path: the Figure, not saved
    assert isinstance(fig, Figure) and fig.axes[0].get_xlabel().startswith("safe volume")
    other = Figure()
    ax = other.subplots()
    assert plotting.plot_volume_bars({"baseline": 0.1, "outlier-adjusted": 0.4}, ax=ax) is other
    assert [round(b.get_height(), 3) for b in ax.patches] == [0.1, 0.4]
    assert isinstance(plotting.plot_beta_density(1000, 3, 1e-3), Figure)
    assert matplotlib.get_backend() == backend                      # the library never switches it


def test_counterexample_slice_names_the_sets_the_point_and_the_proven_region(tmp_path, captured):
    xs = ys = np.linspace(-1.0, 1.0, 41)
    gx, gy = np.meshgrid(xs, ys)
    oriented = 1.0 - np.hypot(gx, gy)
    proven = np.hypot(gx - 0.8, gy) < 0.2
    plotting.plot_counterexample_slice(xs, ys, oriented, tmp_path / "c.png",
                                       levels={"learned set": 0.0, "certified set": 0.3}, point=(0.5, 0.1),
                                       others=np.array([[0.2, 0.2], [-0.3, 0.1]]), proven=proven)
    texts = [t for t, _ in captured[0]]
    assert texts == ["learned set (V >= 0)", "certified set (V >= 0.3)", "grid-certified unsafe",
                     "other counterexamples (projected)", "counterexample (on this slice)"]
    plotting.plot_counterexample_slice(xs, ys, oriented, tmp_path / "d.png",
                                       levels={"learned set": 0.0, "certified set": np.inf}, point=(0.5, 0.1))
    assert [t for t, _ in captured[1]] == ["learned set (V >= 0)", "certified set: none of this slice",
                                           "counterexample (on this slice)"]
    plotting.plot_counterexample_slice(xs, ys, oriented, tmp_path / "e.png", levels={"learned set": -5.0},
                                       point=(0.5, 0.1))
    assert next(t for t, _ in captured[2]) == "learned set: all of this slice"


def test_brt_slice_legend_labels_are_free(tmp_path, captured):
    xs = ys = np.linspace(-1.0, 1.0, 21)
    gx, gy = np.meshgrid(xs, ys)
    oriented = 1.0 - np.hypot(gx, gy)
    plotting.plot_brt_slice(xs, ys, oriented, oriented, tmp_path / "s.png", levels=(0.2, np.inf),
                            legend_labels=("analytic V", "trained network"))
    assert [t for t, _ in captured[0]] == ["analytic V (V >= 0.2)", "trained network: nothing certified"]


def _cone(system):
    """``V(t, x) = |x_0 - 0.2| - 0.1 t``: a value function of any system, in one line."""
    import reachjax as rj

    return rj.ValueFunction(system, lambda t, x: abs(x[0] - 0.2) - 0.1 * t, takes_params=False, name="cone")


def test_value_slice_draws_any_value_with_free_labels(tmp_path, captured):
    import reachjax as rj

    system = rj.make_system("dubins3d", "avoid")
    value = _cone(system)
    xs, ys, values = plotting.value_slice(value, (0, 1), [0.5], resolution=11)
    assert values.shape == (11, 11) and xs[0] == -1.0 and ys[-1] == 1.0
    np.testing.assert_allclose(values[3], np.abs(xs - 0.2) - 0.1 * system.t_max, atol=1e-6)  # V at t = t_max
    path = plotting.plot_value_slice(value, (0, 1), {"theta": 0.5}, levels=[0.1, 0.3, 5.0], resolution=11,
                                     labels=["learned set", "certified set", "far away"], path=tmp_path / "v.png",
                                     target=True)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    texts = [t for t, _ in captured[0]]
    assert texts == ["learned set", "certified set", "far away (not in this slice)", "target boundary l = 0"]
    fig = plotting.plot_value_slice(value, (1, 0), None, levels=0.4, resolution=5)  # default labels, no path
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == ["V = 0.4"]
    assert (fig.axes[0].get_xlabel(), fig.axes[0].get_ylabel()) == ("y", "x")


@pytest.mark.parametrize("kwargs,fragment", [
    (dict(dims=(0, 0), fixed=None, levels=0.0), "dims must be two different coordinates"),
    (dict(dims=(0, 1), fixed=[1.0, 2.0], levels=0.0), "fixed must give the 1 coordinates off the slice"),
    (dict(dims=(0, 1), fixed={"phi": 1.0}, levels=0.0), "fixed names a coordinate 'phi'"),
    (dict(dims=(0, 1), fixed=None, levels=[0.0, 1.0], labels=["one"]), "labels must be a sequence of 2"),
])
def test_value_slice_refuses_bad_slices(kwargs, fragment):
    import reachjax as rj

    with pytest.raises(ValueError, match=fragment):
        plotting.plot_value_slice(_cone(rj.make_system("dubins3d", "avoid")), resolution=5, **kwargs)


def test_study_fig4_names_the_sets_by_the_studys_labels(tmp_path, monkeypatch):
    from types import SimpleNamespace

    import reachjax as rj
    from reachjax.study.pipeline import SliceSpec
    from reachjax.study.steps import SET_NAMES, study_figures

    system = rj.make_system("dubins3d", "avoid")
    study = SimpleNamespace(system=system, name="toy", slice=SliceSpec((0, 1), (0.0, 0.0, 0.0), resolution=11),
                            verify=SimpleNamespace(epsilon=0.01, beta=1e-3))

    def result(certified, level, volume):
        cert = SimpleNamespace(certified=certified, level=level, volume=SimpleNamespace(estimate=volume))
        return SimpleNamespace(certificate=cert)

    legends = {}
    real_save = plotting._save

    def save(fig, path):  # Fig. 5 (bars) has no legend
        legend = fig.axes[0].get_legend()
        legends[path.name] = [t.get_text() for t in legend.get_texts()] if legend else None
        return real_save(fig, path)

    monkeypatch.setattr(plotting, "_save", save)
    figures = study_figures(study, _cone(system), _cone(system), result(True, 0.3, 0.4), result(False, None, 0.0),
                            tmp_path, None)
    assert figures["brt_slice"] == "fig4_brt_slice.png" and (tmp_path / "fig4_brt_slice.png").is_file()
    assert legends["fig4_brt_slice.png"][:2] == [f"{SET_NAMES[0]} (V >= 0.3)", f"{SET_NAMES[1]}: nothing certified"]


def test_disturbed_certificates_outline_each_model_over_the_grid_brt(tmp_path, captured):
    xs = ys = np.linspace(-1.0, 1.0, 41)
    gx, gy = np.meshgrid(xs, ys)
    learned = np.hypot(gx, gy) - 0.3
    tube = [{"time": t, "certified_volume": 0.8 - t / 10, "learned_volume": 0.85, "grid_safe_fraction": 0.9}
            for t in (0.5, 1.0)]
    path = plotting.plot_disturbed_certificates(xs, ys, learned, learned + 0.05, {"learned": 0.02,
                                                "adversarial": 0.1, "sampled": None},
                                                tmp_path / "d.png", tube=tube)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    texts = [text for text, _ in captured[0]]
    assert texts == ["grid game BRT (V_grid <= 0)", "certified, learned d (V >= 0.02)",
                     "certified, adversarial d (V >= 0.1)", "sampled d: nothing certified"]
    assert captured[0][2][1] == mcolors.to_hex(plotting.DISTURBANCE_COLORS["adversarial"])
