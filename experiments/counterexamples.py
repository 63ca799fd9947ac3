"""Study steps beside the certificate: the falsifier, pairwise proofs (multivehicle), their figure.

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
    """The pair tube (saved as ``pairwise_brt.npz``), the provably unsafe volume of the learned
    and certified sets with intervals, a rollout check of the proofs, and how many of the
    falsifier's counterexamples are provably unsafe."""
    import jax

    from reachjax.pairwise import check_proofs, proven_unsafe_volumes, save_pairwise_brt, solve_pairwise_brt

    brt = solve_pairwise_brt(study.system, tuple(resolution), dt=study.rollout.dt)
    save_pairwise_brt(brt, out / "pairwise_brt.npz")
    model, params = policy
    sets = {"learned_set": ((model, params), 0.0),
            "baseline_certified": ((model, params), certified_level(baseline)),
            "adjusted_certified": ((model, adjusted_params), certified_level(adjusted))}
    measured = proven_unsafe_volumes(brt, {name: s for name, s in sets.items() if s[1] is not None},
                                     num=study.verify.volume_samples, seed=study.verify.seed)
    volumes = {name: measured.get(name) for name in sets}
    box = np.asarray(study.system.sample_test_box(jax.random.PRNGKey(study.verify.seed + 17), 8192))
    proven = box[brt.proven_unsafe(box)]
    counterexamples = _counterexamples(out / "baseline")
    return {"margin": brt.margin, "margin_detail": brt.margin_detail, "solve_seconds": brt.solve_seconds,
            "volumes": volumes, "check": check_proofs(brt, policy, proven[:64], study.rollout),
            "box_fraction_proven": float(len(proven) / len(box)),
            "counterexamples_proven": int(brt.proven_unsafe(counterexamples).sum()) if len(counterexamples) else 0,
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
        from reachjax.pairwise import load_pairwise_brt

        grid = np.tile(np.asarray(spec.state, np.float32), (len(xs) * len(ys), 1))
        gx, gy = np.meshgrid(xs, ys)
        grid[:, spec.dims[0]], grid[:, spec.dims[1]] = gx.ravel(), gy.ravel()
        proven = load_pairwise_brt(brt_path).proven_unsafe(grid).reshape(len(ys), len(xs))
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
