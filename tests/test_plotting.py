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
                     for t, h in zip(legend.get_texts(), legend.legend_handles)])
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
    assert [t for t, _ in captured[2]][0] == "learned set: all of this slice"
