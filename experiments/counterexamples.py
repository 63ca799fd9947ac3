"""Study steps beside the certificate: the falsifier, grid-certified pairwise proofs (multivehicle), their figure.

Each step only wires library functions (``reachjax.falsify``, ``reachjax.pairwise``,
``reachjax.plotting``); ``experiments.common`` caches them like the other steps.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from reachjax.falsify import falsify
from reachjax.verification import falsification_section


def certified_level(results: dict) -> float | None:
    cert = results["certified"]
    return cert["level"] if cert.get("certified") else None


def falsification(study, policy, set_value, results: dict, out: Path) -> dict:
    """Search the tube's learned set; saves ``counterexamples.npz`` in ``out``; the section."""
    found = falsify(policy, study.falsify, set_value=set_value, rollout_settings=study.rollout)
    found.save(out)
    learned = results["learned_set"]
    return falsification_section(found, certified_level(results), learned["k"], learned["n"])


def pairwise_proofs(study, policy, adjusted_params, baseline: dict, adjusted: dict, out: Path,
                    resolution) -> dict:
    """The pair tube (saved as ``pairwise_brt.npz``), the grid-certified unsafe volume of the
    learned and certified sets with intervals, a rollout check of the proofs on the dynamic
    states nearest the margin, and how many of the falsifier's counterexamples are
    grid-certified unsafe; every count split into trivial (colliding at ``t = 0``) and dynamic."""
    import jax

    from reachjax.pairwise import (
        check_horizon,
        check_proofs,
        nearest_the_margin,
        proven_unsafe_volumes,
        save_pairwise_brt,
        solve_pairwise_brt,
    )

    brt = solve_pairwise_brt(study.system, tuple(resolution), dt=study.rollout.dt)
    check_horizon(brt, study.rollout.resolve_horizon(study.system.t_max), study.rollout.dt)
    save_pairwise_brt(brt, out / "pairwise_brt.npz")
    model, params = policy
    sets = {"learned_set": ((model, params), 0.0),
            "baseline_certified": ((model, params), certified_level(baseline)),
            "adjusted_certified": ((model, adjusted_params), certified_level(adjusted))}
    measured = proven_unsafe_volumes(brt, {name: s for name, s in sets.items() if s[1] is not None},
                                     num=study.verify.volume_samples, seed=study.verify.seed)
    volumes = {name: measured.get(name) for name in sets}
    box = np.asarray(study.system.sample_test_box(jax.random.PRNGKey(study.verify.seed + 17), 8192))
    proven, trivial = brt.proven_unsafe(box), brt.trivial(box)
    counterexamples = _counterexamples(out / "baseline")
    found = (brt.proven_unsafe(counterexamples) if len(counterexamples) else np.zeros((0,), bool))
    found_trivial = brt.trivial(counterexamples) if len(counterexamples) else np.zeros((0,), bool)
    return {"margin": brt.margin, "margin_detail": brt.margin_detail, "solve_seconds": brt.solve_seconds,
            "volumes": volumes,
            "check": check_proofs(brt, policy, nearest_the_margin(brt, box, 64), study.rollout),
            "box_fraction_proven": float(proven.mean()),
            "box_fraction_proven_trivial": float((proven & trivial).mean()),
            "box_fraction_proven_dynamic": float((proven & ~trivial).mean()),
            "counterexamples_proven": int(found.sum()),
            "counterexamples_proven_trivial": int((found & found_trivial).sum()),
            "counterexamples_proven_dynamic": int((found & ~found_trivial).sum()),
            "counterexamples_checked": int(len(counterexamples))}


def _counterexamples(directory: Path) -> np.ndarray:
    path = directory / "counterexamples.npz"
    if not path.is_file():
        return np.zeros((0, 0), np.float32)
    with np.load(path) as data:
        return data["states"]


def counterexample_figure(study, policy, baseline: dict, out: Path, slice_fields, slice_spec) -> dict | None:
    """Fig. 7: a slice through the baseline tube's worst counterexample (``fig7_counterexample.png``)."""
    path = out / "baseline" / "counterexamples.npz"
    if not path.is_file():
        return None
    with np.load(path) as data:
        states, costs, values = data["states"], data["costs"], data["values"]
    if not len(states):
        return None
    system = policy[0].system
    sign = system.mode.sign
    worst = int(np.argmin(sign * costs))
    spec = dataclasses.replace(slice_spec, state=tuple(float(v) for v in states[worst]))
    xs, ys, (v_base,), _, _ = slice_fields(policy[0], (policy[1],), spec)
    proven = None
    brt_path = out / "pairwise_brt.npz"
    if brt_path.is_file():
        from reachjax.pairwise import check_horizon, load_pairwise_brt

        grid = np.tile(np.asarray(spec.state, np.float32), (len(xs) * len(ys), 1))
        gx, gy = np.meshgrid(xs, ys)
        grid[:, spec.dims[0]], grid[:, spec.dims[1]] = gx.ravel(), gy.ravel()
        brt = load_pairwise_brt(brt_path)
        check_horizon(brt, study.rollout.resolve_horizon(study.system.t_max), study.rollout.dt)
        proven = brt.proven_unsafe(grid).reshape(len(ys), len(xs))
    level = certified_level(baseline)
    i, j = spec.dims
    names = system.state_names

    def draw(plotting):
        fig = plotting.plot_counterexample_slice(
            xs, ys, sign * v_base, out / "fig7_counterexample.png",
            levels={"learned set": 0.0, "certified set": sign * level if level is not None else np.inf},
            point=states[worst, [i, j]], others=np.delete(states, worst, axis=0)[:, [i, j]], proven=proven,
            labels=(names[i], names[j]), sign=sign,
            title=f"{study.name}: counterexample, cost {costs[worst]:.3g}, V {values[worst]:.3g}")
        return {"counterexample_slice": fig.name}

    from reachjax.cli import draw_figures

    return draw_figures(draw)
