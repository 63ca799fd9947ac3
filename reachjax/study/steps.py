"""The steps of ``reachjax.study.pipeline`` beside the certificates: label reuse, the falsifier, the
multivehicle pairwise proofs, the slice fields and figures, the paired difference and the
summary table. Each only wires library functions."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from reachjax.certificates.results import Verification
from reachjax.search.falsifier import falsify
from reachjax.simulate.engine import Engine
from reachjax.systems import System
from reachjax.training import refit as outlier_adjusted
from reachjax.training.refit import Labels
from reachjax.util.streams import Stream, stream_key
from reachjax.value.base import Value, batched_values
from reachjax.verification import falsification_section, volume_sample_values

__all__ = ["box_rollouts", "certified_members", "falsification", "half_beta", "pairwise_proofs", "proof_summary",
           "refit_labels", "slice_fields", "slice_states", "study_figures", "summary_lines", "two_tube_choice"]


def half_beta(settings):
    """``settings`` at ``beta / 2``: the confidence each tube gets under the two-tube rule."""
    return dataclasses.replace(settings, beta=settings.beta / 2)


def two_tube_choice(baseline: Verification, adjusted: Verification, beta: float) -> dict:
    """The two-tube rule (docs/method.md §7): the starting and the refit tube are each
    certified at ``beta / 2`` on samples independent of everything that chose them, so both
    certificates hold together with confidence at least ``1 - beta`` (union bound) and the larger
    certified volume may be reported at ``beta``. Ties go to the starting tube."""
    base, adj = baseline.certificate, adjusted.certificate
    pick = "adjusted" if adj.volume.estimate > base.volume.estimate else "baseline"
    cert = adj if pick == "adjusted" else base
    return {"tube": pick, "volume": cert.volume.estimate, "volume_interval": [cert.volume.low, cert.volume.high],
            "level": cert.level, "k": cert.k, "n": cert.n, "beta": beta, "beta_per_tube": beta / 2,
            "rule": "two_tube_union_bound"}


def box_rollouts(study, labels: Labels) -> tuple[np.ndarray, np.ndarray]:
    """The cost labels as ``verify``'s ``box_rollouts``: i.i.d. uniform test-box rollouts under the
    original policy, so for the original tube they double as sweep samples (those inside
    ``S_0``) and as the iterative baseline's first round. Never for the refit tube."""
    return labels.states, np.asarray(study.system.violation(labels.costs))


def refit_labels(study, labels: Labels, out: Path, baseline_found) -> Labels:
    """The labels of the refit: the cost labels, or with ``falsifier_labels`` the falsifier's
    counterexamples in place of as many uniform labels (the same total rollouts)."""
    if not study.falsifier_labels or baseline_found is None:
        return labels
    with np.load(out / "baseline" / "counterexamples.npz") as found:
        return outlier_adjusted.with_extra_labels(labels, found["states"], found["costs"],
                                                  replace_last=study.falsify.budget)


def falsification(study, policy: Value, set_value: Value, result: Verification, out: Path,
                  engine: Engine | None = None) -> dict:
    """Search the tube's learned set (confirmations on ``engine``); saves ``counterexamples.npz``
    in ``out``; the section."""
    found = falsify(policy, study.falsify, set_value=set_value, rollout_settings=study.rollout, engine=engine)
    found.save(out)
    cert, learned = result.certificate, result.learned_set
    assert learned is not None  # every verification records its learned set
    return falsification_section(found, cert.level if cert.certified else None, learned.k, learned.n)


def _counterexamples(directory: Path) -> np.ndarray:
    path = directory / "counterexamples.npz"
    if not path.is_file():
        return np.zeros((0, 0), np.float32)
    with np.load(path) as data:
        return data["states"]


def pairwise_proofs(study, policy: Value, adjusted: Value, baseline_result: Verification,
                    adjusted_result: Verification, out: Path) -> dict:
    """The pair tube (saved as ``pairwise_brt.npz``), the grid-certified unsafe volume of the
    learned and certified sets with intervals, a rollout check of the proofs on the dynamic
    states nearest the margin, and how many of the falsifier's counterexamples are
    grid-certified unsafe; every count split into trivial (colliding at ``t = 0``) and dynamic."""
    from reachjax.search.pairwise import (
        check_horizon,
        check_proofs,
        nearest_the_margin,
        proven_unsafe_volumes,
        save_pairwise_brt,
        solve_pairwise_brt,
    )

    brt = solve_pairwise_brt(study.system, tuple(study.pairwise_resolution), dt=study.rollout.dt)
    check_horizon(brt, study.rollout.resolve_horizon(study.system.t_max), study.rollout.dt)
    save_pairwise_brt(brt, out / "pairwise_brt.npz")
    sets = {"learned_set": (policy, 0.0), "baseline_certified": (policy, baseline_result.certificate.level),
            "adjusted_certified": (adjusted, adjusted_result.certificate.level)}
    measured = proven_unsafe_volumes(brt, {name: (v, level) for name, (v, level) in sets.items() if level is not None},
                                     num=study.verify.volume_samples, seed=study.verify.seed)
    box = np.asarray(study.system.sample_test_box(stream_key(study.verify.seed, Stream.PROOF_CHECK_BOX), 8192))
    proven, trivial = brt.proven_unsafe(box), brt.trivial(box)
    counterexamples = _counterexamples(out / "baseline")
    found = brt.proven_unsafe(counterexamples) if len(counterexamples) else np.zeros((0,), bool)
    found_trivial = brt.trivial(counterexamples) if len(counterexamples) else np.zeros((0,), bool)
    return {"margin": brt.margin, "margin_detail": brt.margin_detail, "solve_seconds": brt.solve_seconds,
            "volumes": {name: measured.get(name) for name in sets},
            "check": check_proofs(brt, policy, nearest_the_margin(brt, box, 64), study.rollout),
            "box_fraction_proven": float(proven.mean()),
            "box_fraction_proven_trivial": float((proven & trivial).mean()),
            "box_fraction_proven_dynamic": float((proven & ~trivial).mean()),
            "counterexamples_proven": int(found.sum()),
            "counterexamples_proven_trivial": int((found & found_trivial).sum()),
            "counterexamples_proven_dynamic": int((found & ~found_trivial).sum()),
            "counterexamples_checked": len(counterexamples)}


def proof_summary(proofs):
    if not proofs or "skipped" in proofs:
        return proofs
    keys = ("box", "box_trivial", "box_dynamic", "of_set", "of_set_trivial", "of_set_dynamic", "level")
    volumes = {name: (None if v is None else {k: v.get(k) for k in keys}) for name, v in proofs["volumes"].items()}
    return {"margin": proofs["margin"], "volumes": volumes, "check": proofs["check"],
            **{k: proofs.get(k) for k in ("counterexamples_proven", "counterexamples_proven_trivial",
                                          "counterexamples_proven_dynamic", "counterexamples_checked")}}


# ---- slices and figures ----------------------------------------------------------------------

def slice_states(system: System, spec):
    """``(x_axis, y_axis, states (res * res, state_dim))`` of the slice over the test box."""
    (i, j), res = spec.dims, spec.resolution
    lo, hi = np.array(system.state_test_range).T
    xs, ys = np.linspace(lo[i], hi[i], res), np.linspace(lo[j], hi[j], res)
    grid = np.tile(np.asarray(spec.state, np.float32), (res * res, 1))
    gx, gy = np.meshgrid(xs, ys)
    grid[:, i], grid[:, j] = gx.ravel(), gy.ravel()
    return xs, ys, jnp.asarray(grid)


def slice_fields(values: list[Value], spec):
    """Fields on the slice at ``t = T``, each ``(res, res)``: ``(x_axis, y_axis, fields, target,
    avoid)`` with ``fields`` holding ``V`` of each value function, ``target`` = ``l`` and ``avoid``
    = ``g`` (None unless reach-avoid). The slice states are built and values compiled once."""
    system = values[0].system
    xs, ys, states = slice_states(system, spec)
    shape = (spec.resolution, spec.resolution)
    value_fn = jax.jit(lambda v, x: batched_values(v, system.t_max, x))
    fields = [np.asarray(value_fn(v, states)).reshape(shape) for v in values]
    target = np.asarray(jax.vmap(system.target)(states)).reshape(shape)
    avoid = (np.asarray(jax.vmap(system.avoid_set)(states)).reshape(shape) if system.mode.has_avoid_set else None)
    return xs, ys, fields, target, avoid


def _oriented_level(result: Verification, sign: float) -> float:
    cert = result.certificate
    if not cert.certified:
        return np.inf
    assert cert.level is not None  # a certified set has its level
    return sign * cert.level


#: The names of the two certified sets in Figs. 4-5 (legend labels and bars).
SET_NAMES = ("baseline", "outlier-adjusted")


def study_figures(study, policy: Value, adjusted: Value, baseline: Verification, adjusted_result: Verification,
                  out: Path, baseline_found) -> dict:
    """Figs. 4-5 (the certified sets on the slice, the volumes) and Fig. 7 (a counterexample)."""
    from reachjax.plotting import draw_figures

    xs, ys, (v_base, v_adj), target, avoid = slice_fields([policy, adjusted], study.slice)
    names, sign = study.system.state_names, study.system.mode.sign
    np.savez(out / "figure_data.npz", x=xs, y=ys, baseline_values=v_base, adjusted_values=v_adj,
             target=target, **({} if avoid is None else {"avoid": avoid}))
    levels = (_oriented_level(baseline, sign), _oriented_level(adjusted_result, sign))
    labels = (names[study.slice.dims[0]], names[study.slice.dims[1]])

    def draw(plotting):  # oriented units: the certified set is always {s >= level}
        fig4 = plotting.plot_brt_slice(
            xs, ys, sign * v_base, sign * v_adj, out / "fig4_brt_slice.png", levels=levels, labels=labels,
            target_values=target, avoid_values=avoid, sign=sign, legend_labels=SET_NAMES,
            title=f"{study.name}: certified safe sets (slice)")
        bars = plotting.plot_volume_bars(
            {SET_NAMES[0]: baseline.certificate.volume.estimate,
             SET_NAMES[1]: adjusted_result.certificate.volume.estimate},
            out / "fig5_volumes.png", title=f"eps = {study.verify.epsilon:g}, beta = {study.verify.beta:g}")
        return {"brt_slice": fig4.name, "volume_bars": bars.name, "data": "figure_data.npz"}

    figures = draw_figures(draw) or {}
    (out / "fig7_counterexample.png").unlink(missing_ok=True)  # drawn again from this run's search, if any
    if baseline_found is not None:
        figures.update(counterexample_figure(study, policy, baseline, out) or {})
    return figures


def counterexample_figure(study, policy: Value, baseline: Verification, out: Path) -> dict | None:
    """Fig. 7: a slice through the baseline tube's worst counterexample (``fig7_counterexample.png``)."""
    from reachjax.plotting import draw_figures

    path = out / "baseline" / "counterexamples.npz"
    if not path.is_file():
        return None
    with np.load(path) as data:
        states, costs, values = data["states"], data["costs"], data["values"]
    if not len(states):
        return None
    sign = study.system.mode.sign
    worst = int(np.argmin(sign * costs))
    spec = dataclasses.replace(study.slice, state=tuple(float(v) for v in states[worst]))
    xs, ys, (v_base,), _, _ = slice_fields([policy], spec)
    proven = None
    if (out / "pairwise_brt.npz").is_file():
        from reachjax.search.pairwise import check_horizon, load_pairwise_brt

        _, _, grid = slice_states(study.system, spec)
        brt = load_pairwise_brt(out / "pairwise_brt.npz")
        check_horizon(brt, study.rollout.resolve_horizon(study.system.t_max), study.rollout.dt)
        proven = brt.proven_unsafe(np.asarray(grid)).reshape(len(ys), len(xs))
    level = baseline.certificate.level if baseline.certificate.certified else None
    i, j = spec.dims
    names = study.system.state_names

    def draw(plotting):
        fig = plotting.plot_counterexample_slice(
            xs, ys, sign * v_base, out / "fig7_counterexample.png",
            levels={"learned set": 0.0, "certified set": sign * level if level is not None else np.inf},
            point=states[worst, [i, j]], others=np.delete(states, worst, axis=0)[:, [i, j]], proven=proven,
            labels=(names[i], names[j]), sign=sign,
            title=f"{study.name}: counterexample, cost {costs[worst]:.3g}, V {values[worst]:.3g}")
        return {"counterexample_slice": fig.name}

    return draw_figures(draw)


def certified_members(study, policy: Value, adjusted: Value, baseline: Verification,
                      adjusted_result: Verification) -> tuple[np.ndarray, np.ndarray]:
    """Membership of each tube's certified set at the verification's uniform points (the same
    points for both tubes at one seed): the input of the paired volume difference."""
    horizon = study.rollout.resolve_horizon(study.system.t_max)

    def members(value: Value, result: Verification):
        values = volume_sample_values(value, study.verify, horizon)
        cert = result.certificate
        if not cert.certified:
            return np.zeros(values.shape, bool)
        return study.system.mode.in_safe_set(values, cert.level)

    return members(policy, baseline), members(adjusted, adjusted_result)


def refit_spread(rows: list[dict]) -> dict:
    """Mean and range of the adjusted certified volume over refits of the same labels.

    Each row's interval covers only the sampling of uniform points for its fixed network;
    the range is the refit's own variation, which that interval leaves out."""
    if not rows:
        raise ValueError("rows must hold at least one refit seed's row")
    volumes = np.array([row["volume"] for row in rows], np.float64)
    return {"refit_seeds": [row["refit_seed"] for row in rows], "volumes": volumes.tolist(),
            "mean": float(volumes.mean()), "min": float(volumes.min()), "max": float(volumes.max()),
            "note": "each volume's interval covers the sampling of uniform points for its fixed network "
                    "only; the range over refit seeds is the training's variation",
            "rows": rows}


def summary_lines(s: dict) -> list[str]:
    """The lines of the summary table (``reachjax.study.pipeline.summary_table``)."""
    lines = [f"study {s['study']}: epsilon {s['epsilon']:g}, beta {s['beta']:g}, n {s['n']:,} "
             f"({s['selection']}); learned set volume {s['learned_volume']:.4f}",
             f"{'':12s}{'volume':>10s}{'95% interval':>20s}{'level':>12s}{'k':>8s}{'n':>10s}{'margin':>11s}"
             f"{'per-level vol':>15s}"]
    for name in ("baseline", "adjusted"):
        r = s[name]
        level = "-" if r["level"] is None else f"{r['level']:.4g}"
        k = "-" if r["k"] is None else str(r["k"])
        nn = "-" if r["n"] is None else f"{r['n']:,}"
        lo, hi = r["volume_interval"]
        margin = "-" if r.get("margin") is None else f"{r['margin']:.2e}"
        lines.append(f"{name:12s}{r['volume']:10.4f}{f'[{lo:.4f}, {hi:.4f}]':>20s}{level:>12s}{k:>8s}{nn:>10s}"
                     f"{margin:>11s}{r['per_level_volume']:15.4f}")
    for name in ("baseline", "adjusted"):
        procs = ", ".join(f"{k} {v:.4f}" for k, v in s[name].get("diagnostics", {}).items())
        if procs:
            lines.append(f"{name} diagnostics (other procedures on the same samples, not certificates): {procs}")
    d = s.get("adjusted_minus_baseline")
    if d:
        lines.append(f"adjusted - baseline volume: {d['estimate']:.4f} (95% paired interval "
                     f"[{d['low']:.4f}, {d['high']:.4f}])")
    spread = s.get("adjusted_spread")
    if spread:
        lines.append(f"adjusted certified volume over {len(spread['volumes'])} refit seeds of the same labels: "
                     f"mean {spread['mean']:.4f}, range [{spread['min']:.4f}, {spread['max']:.4f}] "
                     f"(the 95% intervals above cover sampling only)")
    rep = s.get("reported")
    if rep:
        lines.append(f"reported (two-tube rule, each tube at beta/2 = {rep['beta_per_tube']:g}): the {rep['tube']} "
                     f"tube, volume {rep['volume']:.4f}, valid at beta {rep['beta']:g} by the union bound")
    refit = s.get("refit")
    if refit:
        lines.append(f"refit: checkpoint of step {refit['selected_step']} kept, {refit['steps_run']} steps run, "
                     f"stopped by {refit['stopped']}")
    it = s.get("iterative_baseline")
    if it and it.get("rounds"):
        lines.append(f"iterative baseline: volume {it['volume']:.4f} after {it['rounds']} rounds, "
                     f"final round clean: {it['final_round_clean']}")
    for name, f in (s.get("falsification") or {}).items():
        if f:
            lines.append(f"{name} falsifier ({f['method']}): {f['counterexamples']} counterexamples in "
                         f"{f['rollouts']:,} rollouts ({f['per_1000_rollouts']:.2f} per 1000; uniform sampling "
                         f"{f['uniform_per_1000_rollouts']:.2f}), {f['in_certified_set']} inside the certified set")
    proofs = s.get("pairwise_proofs")
    if proofs and "skipped" not in proofs:
        for name, v in proofs["volumes"].items():
            if v is not None:
                b, dyn = v["box"], v.get("box_dynamic") or {}
                lines.append(f"grid-certified unsafe part of {name}: {b['estimate']:.2e} of the box "
                             f"[{b['low']:.2e}, {b['high']:.2e}], of it colliding only later (dynamic) "
                             f"{dyn.get('estimate', float('nan')):.2e} (margin {proofs['margin']:.3f})")
    steps = ", ".join(f"{k} {v:.0f}" for k, v in s.get("step_seconds", {}).items())
    lines.append(f"wall time {s['wall_time_s']:.0f} s" + (f" ({steps}; cached steps ~0)" if steps else ""))
    return lines
