"""Figures of the paper (docs/method.md §8) from computed data; matplotlib is imported only here.

Each function takes plain arrays/dicts (what ``results.json`` holds) and an optional
``ax`` to draw into. With a ``path`` it writes one PNG atomically and returns the path;
with ``path=None`` it returns the matplotlib ``Figure`` (for a notebook: it shows inline).
``verification_figures`` draws Figs. 1-3 of a ``verify`` result; ``plot_value_slice`` draws
level sets of any value function (an ``rj.Value``) on a 2D slice. The library never
changes the matplotlib backend. Colours follow the paper: baseline grey, outlier-adjusted blue. Needs the
``plots`` extra (``pip install 'reachjax[plots]'``).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from reachjax.certificates.results import Verification
from reachjax.util.files import atomic_write_bytes

BASELINE_COLOR = "0.45"
ADJUSTED_COLOR = "tab:blue"


def _pyplot():
    try:  # the backend is the user's (headless machines fall back to Agg by themselves)
        import matplotlib.pyplot as plt
    except ImportError as err:
        raise ImportError("figures need matplotlib: pip install 'reachjax[plots]'") from err

    return plt


def _figure(ax, **kwargs):
    """``(figure, axes)``: the given axes and their figure, or new ones."""
    if ax is not None:
        return ax.get_figure(), ax
    return _pyplot().subplots(**kwargs)


def _finish(fig, path):
    """Save and close ``fig`` when there is a ``path`` (returns the path), else return ``fig``."""
    return fig if path is None else _save(fig, path)


def _save(fig, path) -> Path:
    buffer = io.BytesIO()
    try:
        fig.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    finally:
        fig.get_figure().clf()
        _pyplot().close(fig)
    return atomic_write_bytes(path, buffer.getvalue())


def draw_figures(draw):
    """``draw(reachjax.plotting)``; without matplotlib (the ``plots`` extra) a warning naming the
    extra on stderr and None: results are never lost to a missing plotting extra."""
    import logging
    import sys

    try:
        _pyplot()
        return draw(sys.modules[__name__])
    except ImportError as err:
        logging.getLogger(__name__).warning("no figures drawn (%s); results are saved", err)
        return None


def verification_figures(result: Verification, out_dir, *, prefix: str = "") -> dict[str, Path]:
    """Figs. 1-3 (docs/method.md §8) of a ``Verification`` into ``out_dir``; returns their paths (none for an
    empty learned set, which has no samples to plot)."""
    if result.learned_set is None:
        return {}
    out = Path(out_dir)
    eps = result.settings["epsilon"]
    sweep = {"volume": [r.volume for r in result.sweep], "k": [r.k for r in result.sweep],
             "epsilon": [r.epsilon for r in result.sweep]}
    curves = result.sample_size_curves
    baseline = result.baseline
    marker = (None if baseline is None or baseline.epsilon is None or baseline.volume is None
              else {"volume": baseline.volume.estimate, "epsilon": baseline.epsilon})
    learned = result.learned_set
    return {
        "figure_1": plot_sweep(
            sweep, out / f"{prefix}fig1_sweep.png", epsilon_target=eps, baseline=marker,
            title=f"{result.system} ({result.mode}): N = {learned.n:,}"),
        "figure_2": plot_sample_sizes(
            curves, {"n": [int(n) for n in curves], "volume": [c["best_volume"] or 0.0 for c in curves.values()]},
            out / f"{prefix}fig2_sample_sizes.png", epsilon_target=eps),
        "figure_3": plot_beta_density(learned.n, learned.k, result.settings["beta"],
                                      out / f"{prefix}fig3_beta_density.png"),
    }


def plot_sweep(sweep, path=None, *, epsilon_target=None, baseline=None, title="", ax=None):
    """Fig. 1: ``k`` and ``epsilon`` against safe volume for one ``N``.

    Args:
        sweep: dict of equal-length lists ``volume``, ``k``, ``epsilon``.
        baseline: optional dict with ``volume`` and ``epsilon`` of the iterative method.
    """
    _pyplot()  # the plots extra, or an error naming it
    fig, ax_k = _figure(ax, figsize=(6, 4))
    vol, k, eps = (np.asarray(sweep[key], float) for key in ("volume", "k", "epsilon"))
    ax_k.plot(vol, k, ".-", color=BASELINE_COLOR, label="violations k")
    ax_k.set_xlabel("safe volume (fraction of the test box)")
    ax_k.set_ylabel("violations k")
    ax_e = ax_k.twinx()
    ax_e.semilogy(vol, eps, ".-", color=ADJUSTED_COLOR, label="epsilon (per level)")
    ax_e.set_ylabel("epsilon (bound on unsafe fraction)")
    handles = ax_k.get_lines() + ax_e.get_lines()
    if epsilon_target is not None:
        handles.append(ax_e.axhline(epsilon_target, color="k", ls=":", label="target epsilon"))
    if baseline is not None and baseline.get("epsilon") is not None:
        handles.append(ax_e.scatter([baseline["volume"]], [baseline["epsilon"]], marker="*", s=140,
                                    color="tab:red", zorder=5, label="iterative baseline"))
    ax_k.legend(handles, [h.get_label() for h in handles], loc="upper left", fontsize=8)
    ax_k.set_title(title or "Level sweep: violations and epsilon against volume")
    return _finish(fig, path)


def plot_sample_sizes(curves, best, path=None, *, epsilon_target, axes=None):
    """Fig. 2: epsilon against volume for several ``N``; best volume at the target against ``N``.

    Args:
        curves: ``{N: {"volume": [...], "epsilon": [...]}}``.
        best: dict of lists ``n`` and ``volume`` (largest volume with epsilon <= target).
    """
    plt = _pyplot()
    fig, (ax1, ax2) = (axes[0].get_figure(), axes) if axes is not None else plt.subplots(1, 2, figsize=(10, 4))
    cmap = plt.get_cmap("viridis")
    for i, (n, c) in enumerate(sorted(curves.items(), key=lambda kv: int(kv[0]))):
        ax1.semilogy(c["volume"], c["epsilon"], ".-", color=cmap(i / max(1, len(curves) - 1)),
                     label=f"N = {int(n):,}")
    ax1.axhline(epsilon_target, color="k", ls=":", label="target epsilon")
    ax1.set_xlabel("safe volume (fraction of the test box)")
    ax1.set_ylabel("epsilon")
    ax1.legend(fontsize=8)
    ax2.semilogx(best["n"], best["volume"], "o-", color=ADJUSTED_COLOR,
                 label=f"largest volume with per-level epsilon <= {epsilon_target:g}\n"
                       "(per-level pick: not a valid certificate after selection)")
    ax2.set_xlabel("number of rollouts N")
    ax2.set_ylabel("safe volume")
    ax2.legend(fontsize=8)
    fig.suptitle("Effect of the sample size (per-level epsilons, each valid for its level alone)")
    return _finish(fig, path)


def plot_beta_density(n, k, beta, path=None, *, ax=None):
    """Fig. 3: the law ``Beta(n - k, k + 1)`` whose beta-quantile is ``1 - epsilon``, shaded below it.

    For a fixed set the safe fraction is a number, not a random variable; the guarantee is the
    quantile statement: with probability at least ``1 - beta`` over the samples, the safe
    fraction is at least ``1 - epsilon``."""
    from scipy import stats

    from reachjax.certificates.scenario import scenario_epsilon

    _pyplot()  # the plots extra, or an error naming it
    a, b = n - k, k + 1
    dist = stats.beta(a, b)
    lo_q, hi_q = dist.ppf(1e-6), dist.isf(1e-9)
    quantile = 1.0 - float(scenario_epsilon(k, n, beta))
    lo = min(lo_q, quantile - 0.2 * (hi_q - lo_q))
    x = np.linspace(lo, hi_q, 800)
    fig, ax = _figure(ax, figsize=(6, 4))
    ax.plot(x, dist.pdf(x), color=ADJUSTED_COLOR, label=f"Beta({a:,}, {b:,})")
    mask = x <= quantile
    ax.fill_between(x[mask], dist.pdf(x[mask]), color=BASELINE_COLOR, alpha=0.5,
                    label=f"mass beta = {beta:g} below {quantile:.6f}")
    ax.axvline(quantile, color="k", ls=":")
    ax.set_xlabel("1 - epsilon")
    ax.set_ylabel("density")
    ax.legend(fontsize=8)
    ax.set_title(f"Beta(N - k, k + 1), N = {n:,}, k = {k:,}: its beta-quantile is 1 - epsilon\n"
                 "(with probability >= 1 - beta the set's safe fraction is at least that quantile)",
                 fontsize=9)
    return _finish(fig, path)


def plot_brt_slice(x_grid, y_grid, baseline_values, adjusted_values, path=None, *, levels,
                   labels=("x", "y"), title="", target_values=None, avoid_values=None, sign=1.0, ax=None,
                   legend_labels=("baseline", "outlier-adjusted")):
    """Figs. 4-6: the certified safe set boundary in one 2D slice, baseline against adjusted.

    Args:
        x_grid, y_grid: 1D axes of the slice.
        baseline_values, adjusted_values: ``(len(y), len(x))`` values on the slice
            (``adjusted_values`` may be ``None``).
        levels: ``(baseline_level, adjusted_level)`` of the certified sets ``{values >= level}``
            (``inf`` when nothing was certified).
        target_values: optional ``l`` on the slice; its zero contour is drawn dashed.
        avoid_values: optional ``g`` on the slice (reach-avoid); ``{g < 0}`` is hatched red.
        sign: ``values = sign * V`` (+1 avoid, -1 reach); the legend names each set in V
            units (``V >= level`` or ``V <= level``).
        labels: the axis labels.
        legend_labels: ``(first, second)`` names of the two value functions' sets in the legend
            (default ``("baseline", "outlier-adjusted")``), each followed by its set or
            ``: nothing certified``.
    """
    first, second = legend_labels
    _pyplot()  # the plots extra, or an error naming it
    from matplotlib.lines import Line2D

    def set_name(level):
        return f"V >= {level:.3g}" if sign > 0 else f"V <= {-level:.3g}"

    fig, ax = _figure(ax, figsize=(5, 5))
    handles = []
    base_level, adj_level = levels
    if np.isfinite(base_level) and np.nanmax(baseline_values) > base_level:
        ax.contourf(x_grid, y_grid, baseline_values, levels=[base_level, np.nanmax(baseline_values)],
                    colors=[BASELINE_COLOR], alpha=0.25)
        ax.contour(x_grid, y_grid, baseline_values, levels=[base_level], colors=[BASELINE_COLOR])
        handles.append(Line2D([], [], color=BASELINE_COLOR, label=f"{first} ({set_name(base_level)})"))
    else:
        handles.append(Line2D([], [], color=BASELINE_COLOR, label=f"{first}: nothing certified"))
    if adjusted_values is not None:
        if np.isfinite(adj_level) and np.nanmin(adjusted_values) < adj_level < np.nanmax(adjusted_values):
            ax.contour(x_grid, y_grid, adjusted_values, levels=[adj_level], colors=[ADJUSTED_COLOR])
            label = f"{second} ({set_name(adj_level)})"
        else:
            label = f"{second}: " + ("nothing certified" if not np.isfinite(adj_level)
                                            else "no boundary in this slice")
        handles.append(Line2D([], [], color=ADJUSTED_COLOR, label=label))
    if target_values is not None:
        ax.contour(x_grid, y_grid, target_values, levels=[0.0], colors="k", linestyles="--")
        handles.append(Line2D([], [], color="k", ls="--", label="target boundary l = 0"))
    if avoid_values is not None and np.nanmin(avoid_values) < 0:
        from matplotlib.patches import Patch
        ax.contourf(x_grid, y_grid, avoid_values, levels=[np.nanmin(avoid_values), 0.0],
                    colors="none", hatches=["////"])
        ax.contour(x_grid, y_grid, avoid_values, levels=[0.0], colors="tab:red", linewidths=1)
        handles.append(Patch(facecolor="none", edgecolor="tab:red", hatch="////",
                             label="no-go zone g < 0"))
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    ax.set_aspect("auto")
    ax.legend(handles=handles, fontsize=8, loc="best")
    ax.set_title(title)
    return _finish(fig, path)


#: Line colours of ``plot_value_slice``, one per level, cycled.
LEVEL_COLORS = (ADJUSTED_COLOR, BASELINE_COLOR, "tab:orange", "tab:green", "tab:purple", "tab:brown")


def _slice_state(system, dims, fixed) -> np.ndarray:
    """The full state of the slice: ``fixed`` for the coordinates not in ``dims``."""
    n = system.state_dim
    lo, hi = np.asarray(system.state_test_range, np.float64).T
    state = (lo + hi) / 2
    others = [d for d in range(n) if d not in dims]
    if fixed is None:
        return state
    if isinstance(fixed, dict):
        names = list(system.state_names)
        for key, v in fixed.items():
            index = names.index(key) if isinstance(key, str) and key in names else key
            if not isinstance(index, (int, np.integer)) or not 0 <= index < n:
                raise ValueError(f"fixed names a coordinate {key!r} that {system.name} does not have "
                                 f"(indices 0..{n - 1}{', or ' + ', '.join(names) if names else ''})")
            state[index] = float(v)
        return state
    values = np.asarray(fixed, np.float64).reshape(-1)
    if values.shape == (n,):
        state[others] = values[others]
    elif values.shape == (len(others),):
        state[others] = values
    else:
        raise ValueError(f"fixed must give the {len(others)} coordinates off the slice (or a whole state of "
                         f"{n}); got {values.shape[0]} values")
    return state


def value_slice(value, dims, fixed=None, *, resolution: int = 121, t=None):
    """``(x_axis, y_axis, values)``: ``V(t, x)`` (``t`` defaults to ``system.t_max``) on a
    ``resolution``-square grid over the test box in the coordinates ``dims``, the other
    coordinates fixed (``fixed``: see ``plot_value_slice``); ``values`` is ``(len(y), len(x))``."""
    from reachjax.value.base import as_value, chunked_values

    value = as_value(value)
    system = value.system
    dims = tuple(int(d) for d in dims)
    if len(dims) != 2 or dims[0] == dims[1] or not all(0 <= d < system.state_dim for d in dims):
        raise ValueError(f"dims must be two different coordinates of the {system.state_dim} of {system.name}; "
                         f"got {dims}")
    if not (isinstance(resolution, (int, np.integer)) and resolution >= 2):
        raise ValueError(f"resolution must be an integer of at least 2; got {resolution!r}")
    (i, j), state = dims, _slice_state(system, dims, fixed)
    lo, hi = np.asarray(system.state_test_range, np.float64).T
    xs, ys = np.linspace(lo[i], hi[i], resolution), np.linspace(lo[j], hi[j], resolution)
    grid = np.tile(state, (resolution * resolution, 1))
    gx, gy = np.meshgrid(xs, ys)
    grid[:, i], grid[:, j] = gx.ravel(), gy.ravel()
    values = chunked_values(value, system.t_max if t is None else float(t), grid)
    return xs, ys, np.asarray(values, np.float64).reshape(resolution, resolution)


def plot_value_slice(value, dims, fixed=None, *, levels, labels=None, path=None, resolution=121, ax=None,
                     t=None, title="", axis_labels=None, target=False):
    """Level sets of any value function on a 2D slice of the test box.

    ``V(t, x)`` at ``t = system.t_max`` (or ``t``) over the coordinates ``dims`` of the test box,
    the others fixed, with one contour line per level and a legend entry per line.

    Args:
        value: an ``rj.Value`` (a trained network, ``rj.pretrained(...)``, a ``ValueFunction``).
        dims: ``(i, j)``: the coordinates along the x and y axes.
        fixed: the other coordinates: a sequence of them (in order), a whole state (its ``dims``
            entries ignored) or a dict ``{index or state name: value}``; unspecified ones (and
            all with ``None``) sit at the centre of the test box.
        levels: a level or a sequence of levels of V to draw.
        labels: legend labels, one per level (default ``"V = level"``); a level the slice does
            not cross gets ``" (not in this slice)"`` after its label.
        path: write a PNG there (returns the path); without one, returns the Figure.
        resolution: grid points per axis.
        axis_labels: the axis labels (default: the system's ``state_names``).
        target: also draw the target boundary ``l = 0`` (dashed).
    """
    _pyplot()  # the plots extra, or an error naming it
    from matplotlib.lines import Line2D

    levels = [float(v) for v in np.atleast_1d(np.asarray(levels, np.float64))]
    if not levels:
        raise ValueError("levels must hold at least one level of V")
    if labels is None:
        labels = [f"V = {v:g}" for v in levels]
    elif isinstance(labels, str) or len(labels) != len(levels):
        raise ValueError(f"labels must be a sequence of {len(levels)} legend labels, one per level; got {labels!r}")
    from reachjax.value.base import as_value

    value = as_value(value)
    xs, ys, values = value_slice(value, dims, fixed, resolution=resolution, t=t)
    system = value.system
    i, j = (int(d) for d in dims)
    names = system.state_names
    if axis_labels is None:
        axis_labels = (names[i] if len(names) > i else f"x{i}", names[j] if len(names) > j else f"x{j}")
    fig, ax = _figure(ax, figsize=(5, 5))
    low, high = np.nanmin(values), np.nanmax(values)
    handles = []
    for k, (level, label) in enumerate(zip(levels, labels, strict=True)):
        color = LEVEL_COLORS[k % len(LEVEL_COLORS)]
        if np.isfinite(level) and low < level < high:
            ax.contour(xs, ys, values, levels=[level], colors=[color])
        else:
            label = f"{label} (not in this slice)"
        handles.append(Line2D([], [], color=color, label=str(label)))
    if target:
        import jax

        gx, gy = np.meshgrid(xs, ys)
        states = np.tile(_slice_state(system, (i, j), fixed), (gx.size, 1))
        states[:, i], states[:, j] = gx.ravel(), gy.ravel()
        l_values = np.asarray(jax.vmap(system.target)(np.asarray(states, np.float32))).reshape(values.shape)
        if np.nanmin(l_values) < 0 < np.nanmax(l_values):
            ax.contour(xs, ys, l_values, levels=[0.0], colors="k", linestyles="--")
        handles.append(Line2D([], [], color="k", ls="--", label="target boundary l = 0"))
    ax.set_xlabel(axis_labels[0])
    ax.set_ylabel(axis_labels[1])
    ax.legend(handles=handles, fontsize=8, loc="best")
    ax.set_title(title or f"{system.name} ({system.mode}): V at t = {system.t_max if t is None else t:g}")
    return _finish(fig, path)


def plot_counterexample_slice(x_grid, y_grid, values, path=None, *, levels, point, others=None,
                              proven=None, labels=("x", "y"), title="", sign=1.0, ax=None):
    """A 2D slice through a counterexample: the learned and certified sets, the counterexample,
    and (optionally) other counterexamples projected onto the slice and a grid-certified unsafe region.

    Args:
        x_grid, y_grid: 1D axes of the slice (the other coordinates are the counterexample's).
        values: ``(len(y), len(x))`` oriented values ``sign * V`` on the slice.
        levels: ``{name: level}`` of sets ``{values >= level}`` to outline (e.g. the learned
            set at 0 and the certified set; ``inf`` draws nothing for that name).
        point: ``(2,)`` the counterexample's slice coordinates; ``others``: ``(m, 2)``
            projections of further counterexamples (not on the slice).
        proven: optional ``(len(y), len(x))`` bool: grid-certified unsafe slice states (hatched).
    """
    _pyplot()  # the plots extra, or an error naming it
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    fig, ax = _figure(ax, figsize=(5, 5))
    handles = []
    colors = (BASELINE_COLOR, ADJUSTED_COLOR, "tab:purple", "tab:olive")
    low, high = np.nanmin(values), np.nanmax(values)
    for (name, level), color in zip(levels.items(), colors, strict=False):  # a palette: up to four levels
        if np.isfinite(level) and low < level < high:
            ax.contourf(x_grid, y_grid, values, levels=[level, high], colors=[color], alpha=0.12)
            ax.contour(x_grid, y_grid, values, levels=[level], colors=[color])
            handles.append(Line2D([], [], color=color, label=f"{name} ({'V >=' if sign > 0 else 'V <='} "
                                                              f"{sign * level:.3g})"))
        else:
            where = "all of this slice" if np.isfinite(level) and level <= low else "none of this slice"
            handles.append(Line2D([], [], color=color, label=f"{name}: {where}"))
    if proven is not None and np.any(proven):
        ax.contourf(x_grid, y_grid, np.asarray(proven, float), levels=[0.5, 1.5], colors="none", hatches=["xx"])
        handles.append(Patch(facecolor="none", edgecolor="k", hatch="xx", label="grid-certified unsafe"))
    if others is not None and len(others):
        others = np.asarray(others)
        ax.scatter(others[:, 0], others[:, 1], s=8, c="tab:red", alpha=0.35, linewidths=0)
        handles.append(Line2D([], [], ls="", marker="o", ms=3, color="tab:red", alpha=0.5,
                              label="other counterexamples (projected)"))
    ax.scatter([point[0]], [point[1]], s=90, marker="*", c="tab:red", edgecolors="k", zorder=5)
    handles.append(Line2D([], [], ls="", marker="*", ms=10, color="tab:red", markeredgecolor="k",
                          label="counterexample (on this slice)"))
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    ax.legend(handles=handles, fontsize=7, loc="best")
    ax.set_title(title)
    return _finish(fig, path)


def plot_volume_bars(volumes, path=None, *, title="", ax=None):
    """Certified safe volumes as bars: ``{"baseline": v0, "outlier-adjusted": v1, ...}``."""
    _pyplot()  # the plots extra, or an error naming it
    fig, ax = _figure(ax, figsize=(4, 4))
    names = list(volumes)
    colors = [ADJUSTED_COLOR if "adjust" in n else BASELINE_COLOR for n in names]
    bars = ax.bar(names, [volumes[n] for n in names], color=colors)
    for bar, name in zip(bars, names, strict=True):
        ax.annotate(f"{volumes[name]:.3f}", (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                    ha="center", va="bottom", fontsize=9)
    ax.set_ylabel("certified safe volume")
    ax.set_title(title or "Certified safe volume")
    return _finish(fig, path)


def plot_filter_trajectories(nominal, filtered, path=None, *, radius, goals=None, title="", axes=None):
    """Car paths of a multi-vehicle loop without (left) and with (right) the safety filter.

    Args:
        nominal, filtered: ``(m, K + 1, 9)`` trajectories (positions in columns 0-5), one colour each.
        radius: collision radius; a circle of it marks each car's first colliding position.
        goals: optional ``(cars, 2)`` goals of the nominal controller (crosses).
        axes: two axes to draw into.
    """
    if axes is None:
        fig, axes = _pyplot().subplots(1, 2, figsize=(9, 4.4), sharex=True, sharey=True)
    else:
        fig = axes[0].get_figure()
    colors = ("tab:blue", "tab:orange", "tab:green")
    for ax, paths, name in zip(axes, (nominal, filtered), ("nominal controller", "filtered"), strict=True):
        for path_i, traj in enumerate(np.asarray(paths)):
            pos = traj[:, :6].reshape(len(traj), 3, 2)
            gaps = np.linalg.norm(pos[:, [0, 0, 1]] - pos[:, [1, 2, 2]], axis=2).min(axis=1)
            hit = int(np.argmax(gaps < radius)) if np.any(gaps < radius) else None
            for car in range(3):
                ax.plot(pos[:, car, 0], pos[:, car, 1], color=colors[car], lw=1.0, alpha=0.8,
                        label=f"car {car + 1}" if path_i == 0 else None)
                ax.plot(*pos[0, car], "o", color=colors[car], ms=3)
                if hit is not None:
                    ax.add_patch(_pyplot().Circle(pos[hit, car], radius / 2, fill=False, color="red", lw=0.8))
        if goals is not None:
            g = np.asarray(goals)
            ax.plot(g[:, 0], g[:, 1], "kx", ms=6, label="goals")
        ax.set_title(f"{name}{': ' + title if title else ''}", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlabel("x")
    axes[0].set_ylabel("y")
    axes[0].legend(fontsize=7, loc="best")
    return _finish(fig, path)


#: Colours of the disturbance models' certified sets (``plot_disturbed_certificates``).
DISTURBANCE_COLORS = {"learned": ADJUSTED_COLOR, "adversarial": "tab:red", "sampled": "tab:orange"}


def plot_disturbed_certificates(x_grid, y_grid, learned_values, grid_values, levels, path=None, *, tube=(),
                                labels=("x", "y"), title="", axes=None):
    """Certified sets of one value under several disturbance models over the grid game's BRT on a
    2D slice, and (with ``tube``) the certified tube's volume against time-to-go.

    Args:
        x_grid, y_grid: 1D axes of the slice.
        learned_values: ``(len(y), len(x))`` learned ``V(T, x)`` on the slice.
        grid_values: the grid game's ``V(x, T)`` on the same points; ``{<= 0}`` is shaded (its BRT).
        levels: ``{disturbance model: certified level or None}``; each set ``{V >= level}`` is outlined.
        tube: rows with ``time``, ``certified_volume``, ``learned_volume``, ``grid_safe_fraction``
            (a second panel when given).
        axes: one axes (no tube) or two.
    """
    _pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    tube = list(tube)
    fig, axs = _figure(axes, ncols=2 if tube else 1, figsize=(10.5 if tube else 5.5, 5))
    ax = np.atleast_1d(axs)[0]
    grid_values = np.asarray(grid_values, np.float64)
    ax.contourf(x_grid, y_grid, grid_values, levels=[np.nanmin(grid_values) - 1.0, 0.0], colors=["0.6"], alpha=0.5)
    handles = [Patch(facecolor="0.6", alpha=0.5, label="grid game BRT (V_grid <= 0)")]
    for name, level in levels.items():
        color = DISTURBANCE_COLORS.get(name, "k")
        if level is not None and np.nanmin(learned_values) < level < np.nanmax(learned_values):
            ax.contour(x_grid, y_grid, learned_values, levels=[level], colors=[color])
            handles.append(Line2D([], [], color=color, label=f"certified, {name} d (V >= {level:.3g})"))
        else:
            what = "nothing certified" if level is None else "no boundary in this slice"
            handles.append(Line2D([], [], color=color, ls=":", label=f"{name} d: {what}"))
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    ax.legend(handles=handles, fontsize=7, loc="upper right")
    ax.set_title(title, fontsize=9)
    if tube:
        bx = np.atleast_1d(axs)[1]
        t = [r["time"] for r in tube]
        bx.plot(t, [r["grid_safe_fraction"] for r in tube], "k--o", label="grid game safe set")
        bx.plot(t, [r["learned_volume"] for r in tube], "o-", color=BASELINE_COLOR, label="learned set V >= 0")
        bx.plot(t, [r["certified_volume"] for r in tube], "o-", color=ADJUSTED_COLOR,
                label="certified slice (learned d, per slice)")
        bx.set_xlabel("time-to-go t (s)")
        bx.set_ylabel("volume fraction of the test box")
        bx.legend(fontsize=7)
        bx.set_title("tube volume against time-to-go", fontsize=9)
    return _finish(fig, path)
