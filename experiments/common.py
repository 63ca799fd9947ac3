"""The study pipeline shared by every experiment: train or load, verify, adjust, re-verify.

Each step writes its outputs under ``runs/<study>/`` and is skipped on a rerun when
its outputs exist with the same settings, so an interrupted study resumes (training
and retraining from their orbax checkpoints, labels from their cache).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments import counterexamples
from reachjax import outlier_adjusted, recovery
from reachjax.cli import draw_figures
from reachjax.falsify import FalsifySettings
from reachjax.io import atomic_write_json, directory_lock, to_json
from reachjax.loading import load_value_model
from reachjax.rollout import RolloutSettings
from reachjax.systems import System, system_to_dict
from reachjax.training import preset_settings, train
from reachjax.value import batched_values
from reachjax.verification import EmptySetError, VerifySettings, save_results, verify, volume_sample_values

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_CHECKPOINTS = REPO_ROOT.parent / "shared" / "deepreach_checkpoints"


@dataclasses.dataclass(frozen=True)
class SliceSpec:
    """A 2D slice of the state space for Figs. 4-6: axes ``dims`` over the test box, the
    other coordinates fixed at ``state``."""

    dims: tuple[int, int]
    state: tuple[float, ...]
    resolution: int = 121


@dataclasses.dataclass(frozen=True)
class Study:
    """Everything one study needs; presets build these."""

    name: str
    system: System
    verify: VerifySettings
    retrain: outlier_adjusted.RetrainSettings
    slice: SliceSpec
    train_preset: str = "quick"
    train_overrides: tuple = ()
    checkpoint: str | None = None
    rollout: RolloutSettings = RolloutSettings()
    falsify: FalsifySettings | None = None
    pairwise_resolution: tuple[int, int, int] | None = None
    falsifier_labels: bool = False


def _cached(path: Path, settings: dict, compute):
    """``compute()`` unless ``path`` holds results made with the same ``settings``."""
    if path.exists():
        old = json.loads(path.read_text())
        if old.get("study_settings") == to_json(settings):
            return old
    result = compute()
    result["study_settings"] = to_json(settings)
    atomic_write_json(path, result)
    return result


def policy_for(study: Study, out: Path, progress: bool):
    """The value function whose policy is verified: a given checkpoint, or a training run."""
    if study.checkpoint is not None:
        return load_value_model(study.checkpoint, system=study.system)
    settings = preset_settings(study.system.name, study.system.mode, study.train_preset)
    settings = dataclasses.replace(settings, **dict(study.train_overrides))
    result = train(study.system, settings, out / "train", resume=True, progress=progress)
    return result.model, result.params


def slice_states(system: System, spec: SliceSpec):
    """``(x_axis, y_axis, states (res * res, state_dim))`` of the slice over the test box."""
    (i, j), res = spec.dims, spec.resolution
    lo, hi = np.array(system.state_test_range).T
    xs, ys = np.linspace(lo[i], hi[i], res), np.linspace(lo[j], hi[j], res)
    grid = np.tile(np.asarray(spec.state, np.float32), (res * res, 1))
    gx, gy = np.meshgrid(xs, ys)
    grid[:, i], grid[:, j] = gx.ravel(), gy.ravel()
    return xs, ys, jnp.asarray(grid)


def slice_fields(model, param_sets, spec: SliceSpec):
    """Fields on the slice at ``t = T``, each ``(res, res)``: ``(x_axis, y_axis, values, target,
    avoid)`` with ``values`` a list holding ``V`` for each parameter set in ``param_sets``,
    ``target`` = ``l`` and ``avoid`` = ``g`` (the no-go zone is ``g < 0``; None unless
    reach-avoid). The slice states are built and the value function compiled once."""
    system = model.system
    xs, ys, states = slice_states(system, spec)
    shape = (spec.resolution, spec.resolution)
    value_fn = jax.jit(lambda p, x: batched_values(model, p, system.t_max, x))
    values = [np.asarray(value_fn(params, states)).reshape(shape) for params in param_sets]
    target = np.asarray(jax.vmap(system.target)(states)).reshape(shape)
    avoid = (np.asarray(jax.vmap(system.avoid_set)(states)).reshape(shape)
             if system.mode.has_avoid_set else None)
    return xs, ys, values, target, avoid


#: What a study derives from its policy: recomputed when the policy changes.
POLICY_ARTEFACTS = ("labels.npz", "labels.partial.npz", "retrain", "baseline", "adjusted", "results.json",
                    "figure_data.npz", "fig4_brt_slice.png", "fig5_volumes.png", "pairwise_proofs.json",
                    "pairwise_brt.npz", "fig7_counterexample.png")


def forget_other_policy(out: Path, policy_id: str, checkpoint) -> None:
    """Remove what ``out`` holds from another policy (saying so) and record this one in
    ``out/policy.json``: a study never mixes the artefacts of two policies."""
    record = out / "policy.json"
    old = json.loads(record.read_text()) if record.is_file() else None
    present = [name for name in POLICY_ARTEFACTS if (out / name).exists()]
    if present and (old is None or old.get("fingerprint") != policy_id):
        print(f"{out}: the policy differs from the one its results came from "
              f"({'unknown' if old is None else old.get('checkpoint') or 'trained'} -> {checkpoint or 'trained'}); "
              f"recomputing {', '.join(present)}")
        for name in present:
            path = out / name
            shutil.rmtree(path) if path.is_dir() else path.unlink()
    atomic_write_json(record, {"fingerprint": policy_id, "checkpoint": checkpoint})


def run_study(study: Study, out_dir, *, progress: bool = True) -> dict:
    """Run (or resume) the whole study; writes ``results.json`` and Figs. 1-6 into ``out_dir``.

    A second concurrent run into the same ``out_dir`` is refused (``io.directory_lock``)."""
    with directory_lock(out_dir):
        return _run_study(study, Path(out_dir), progress)


def _run_study(study: Study, out: Path, progress: bool) -> dict:
    started = time.time()
    laps = _Laps()
    out.mkdir(parents=True, exist_ok=True)
    policy = policy_for(study, out, progress)
    laps("train")
    policy_id = policy[0].fingerprint(policy[1])
    forget_other_policy(out, policy_id, study.checkpoint)
    common = {"system": system_to_dict(study.system), "verify": dataclasses.asdict(study.verify),
              "rollout": dataclasses.asdict(study.rollout), "checkpoint": study.checkpoint,
              "policy": policy_id, "procedures_revision": recovery.PROCEDURES_REVISION,
              "train_preset": study.train_preset,
              "train_overrides": dict(study.train_overrides)}

    def verified(name, set_value, settings, box_rollouts=None, extra=None):
        def compute():
            try:
                results = verify(policy, settings, set_value=set_value, rollout_settings=study.rollout,
                                 progress=progress, box_rollouts=box_rollouts)
            except EmptySetError as err:  # a legitimate outcome (paper: no-go baseline = 0)
                print(f"{study.name} {name}: {err}")
                return empty_result(study, str(err))
            save_results(results, out / name)
            draw_figures(lambda plotting: plotting.verification_figures(results, out / name))
            return results
        key = {**common, "verify": dataclasses.asdict(settings), "set": name,
               "samples_and_first_round_from_labels": box_rollouts is not None, **(extra or {})}
        return _cached(out / name / "summary.json", key, compute)

    def falsified(name, set_value, results):
        if study.falsify is None or results.get("empty_set"):
            return None
        key = {**common, "falsify": dataclasses.asdict(study.falsify), "set": name,
               "certified_level": counterexamples.certified_level(results)}
        return _cached(out / name / "falsification.json", key, lambda: counterexamples.falsification(
            study, policy, set_value, results, out / name))

    # The cost labels are i.i.d. uniform test-box rollouts under the original policy: for the
    # original tube they double as sweep samples (those inside S_0) and as the iterative
    # baseline's first (whole-box) round. Not for the adjusted tube, which is fitted to them.
    labels = outlier_adjusted.cost_labels(policy[0], policy[1], study.retrain, out / "labels.npz",
                                          study.rollout, progress=progress)
    box_states = np.concatenate([labels["val_states"], labels["train_states"]])
    box_unsafe = np.asarray(study.system.violation(np.concatenate([labels["val_costs"], labels["train_costs"]])))
    laps("labels")
    baseline = verified("baseline", None, study.verify, (box_states, box_unsafe))
    laps("verify_baseline")
    baseline_found = falsified("baseline", None, baseline)
    laps("falsify_baseline")
    refit_labels = labels
    if study.falsifier_labels and baseline_found is not None:
        found = np.load(out / "baseline" / "counterexamples.npz")
        # the same total rollouts: the falsifier's budget replaces as many uniform labels
        refit_labels = outlier_adjusted.with_extra_labels(labels, found["states"], found["costs"],
                                                          replace_last=study.falsify.budget)
    adjusted_params, history = outlier_adjusted.retrain(policy[0], policy[1], refit_labels, study.retrain,
                                                        out / "retrain", progress=progress)
    laps("retrain")
    # the iterative method is the baseline's alternative, run on the original tube only
    adjusted = verified("adjusted", (policy[0], adjusted_params),
                        dataclasses.replace(study.verify, iterative_rounds=0),
                        extra={"retrain": dataclasses.asdict(study.retrain),
                               **({"falsifier_labels": True} if study.falsifier_labels else {})})
    laps("verify_adjusted")
    adjusted_found = falsified("adjusted", (policy[0], adjusted_params), adjusted)
    laps("falsify_adjusted")
    proofs = _pairwise(study, policy, adjusted_params, baseline, adjusted, out, common)
    laps("pairwise_proofs")
    figures = _study_figures(study, policy, adjusted_params, baseline, adjusted, out) or {}
    figures.update(counterexamples.counterexample_figure(study, policy, baseline, out, slice_fields, study.slice)
                   or {})
    laps("figures")
    difference = _paired_difference(study, policy, adjusted_params, baseline, adjusted)
    summary = _summary(study, baseline, adjusted, time.time() - started, difference)
    summary["falsification"] = {"baseline": _strip_key(baseline_found), "adjusted": _strip_key(adjusted_found)}
    summary["pairwise_proofs"] = _proof_summary(proofs)
    summary["step_seconds"] = laps.seconds
    results = {"study": study.name, "summary": summary, "baseline": _strip(baseline),
               "adjusted": _strip(adjusted), "retrain_history": history, "figures": figures,
               "falsification": {"baseline": baseline_found, "adjusted": adjusted_found}, "pairwise_proofs": proofs,
               "settings": {**common, "retrain": dataclasses.asdict(study.retrain)}}
    atomic_write_json(out / "results.json", results)
    print_summary(summary)
    return results


def _pairwise(study, policy, adjusted_params, baseline, adjusted, out, common):
    """Pairwise proofs of unsafety (multivehicle), cached; skipped with a message naming the
    ``groundtruth`` extra when hj-reachability is missing."""
    if study.pairwise_resolution is None:
        return None
    key = {**common, "resolution": list(study.pairwise_resolution), "falsify": dataclasses.asdict(study.falsify)
           if study.falsify else None, "levels": [counterexamples.certified_level(r) for r in (baseline, adjusted)]}
    try:
        return _cached(out / "pairwise_proofs.json", key, lambda: counterexamples.pairwise_proofs(
            study, policy, adjusted_params, baseline, adjusted, out, study.pairwise_resolution))
    except ImportError as err:
        print(f"warning: pairwise proofs skipped ({err}); the other results are saved", file=sys.stderr)
        return {"skipped": str(err)}


def _strip_key(section):
    return None if section is None else {k: v for k, v in section.items() if k not in ("study_settings", "settings")}


def _proof_summary(proofs):
    if not proofs or "skipped" in proofs:
        return proofs
    keys = ("box", "box_trivial", "box_dynamic", "of_set", "of_set_trivial", "of_set_dynamic", "level")
    volumes = {name: (None if v is None else {k: v.get(k) for k in keys}) for name, v in proofs["volumes"].items()}
    return {"margin": proofs["margin"], "volumes": volumes, "check": proofs["check"],
            **{k: proofs.get(k) for k in ("counterexamples_proven", "counterexamples_proven_trivial",
                                          "counterexamples_proven_dynamic", "counterexamples_checked")}}


class _Laps:
    """Seconds spent in each step of this invocation (a cached step takes ~0 s)."""

    def __init__(self):
        self.seconds, self._last = {}, time.time()

    def __call__(self, name):
        now = time.time()
        self.seconds[name], self._last = round(now - self._last, 1), now


def empty_result(study: Study, note: str) -> dict:
    """Results of a verification whose learned set is empty: nothing certified."""
    nothing = {"level": None, "k": None, "n": None, "epsilon": None, "beta": study.verify.beta,
               "volume": 0.0, "certified": False, "note": note}
    return {"system": study.system.name, "mode": study.system.mode,
            "learned_volume": {"estimate": 0.0, "note": note}, "certified": nothing,
            "per_level_selection": None, "iterative_baseline": None, "empty_set": True}


def _strip(results):
    return {k: v for k, v in results.items() if k not in ("sweep", "sample_size_curves")}


def _certified_volume(results):
    cert = results["certified"]
    return cert["volume"] if cert.get("certified") else 0.0


def _summary(study, baseline, adjusted, wall, difference=None):
    v = study.verify

    def row(r):
        cert = r["certified"]
        interval = cert.get("volume_interval") or {}
        return {"volume": _certified_volume(r), "volume_interval": [interval.get("low"), interval.get("high")],
                "level": cert["level"], "k": cert["k"], "n": cert["n"], "method": cert.get("method"),
                "epsilon_reached": cert.get("epsilon_level"), "margin": cert.get("margin"),
                "per_level_volume": (r["per_level_selection"] or {}).get("volume", 0.0),
                "procedures": {name: _certified_volume({"certified": c})
                               for name, c in (r.get("procedures") or {}).items()}}
    return {"study": study.name, "epsilon": v.epsilon, "beta": v.beta, "n": v.n, "seed": v.seed,
            "selection": v.selection, "learned_volume": baseline["learned_volume"]["estimate"],
            "baseline": row(baseline), "adjusted": row(adjusted), "adjusted_minus_baseline": difference,
            "iterative_baseline": {k: (baseline["iterative_baseline"] or {}).get(k)
                                   for k in ("volume", "epsilon", "rounds", "final_round_clean")},
            "wall_time_s": wall}


def _paired_difference(study, policy, adjusted_params, baseline, adjusted):
    """Adjusted minus baseline certified volume on the same uniform points, with a paired interval."""
    horizon = study.rollout.resolve_horizon(study.system.t_max)
    mode = study.system.mode

    def members(params, result):
        cert = result["certified"]
        values = volume_sample_values((policy[0], params), study.verify, horizon)
        if not cert.get("certified"):
            return np.zeros(values.shape, bool)
        return mode.in_safe_set(values, cert["level"])

    return recovery.paired_volume_difference(members(policy[1], baseline), members(adjusted_params, adjusted))


def _study_figures(study, policy, adjusted_params, baseline, adjusted, out):
    model, params = policy
    xs, ys, (v_base, v_adj), target, avoid = slice_fields(model, (params, adjusted_params),
                                                          study.slice)
    names = model.system.state_names
    sign = model.system.mode.sign
    level_b = baseline["certified"]["level"] if baseline["certified"].get("certified") else np.inf
    level_a = adjusted["certified"]["level"] if adjusted["certified"].get("certified") else np.inf
    np.savez(out / "figure_data.npz", x=xs, y=ys, baseline_values=v_base, adjusted_values=v_adj,
             target=target, **({} if avoid is None else {"avoid": avoid}))
    # plot in oriented units so the certified set is always {s >= level}
    return draw_figures(lambda plotting: _draw_study_figures(
        plotting, study, xs, ys, sign * v_base, sign * v_adj, target, avoid, sign,
        (sign * level_b if np.isfinite(level_b) else np.inf, sign * level_a if np.isfinite(level_a) else np.inf),
        (names[study.slice.dims[0]], names[study.slice.dims[1]]), baseline, adjusted, out))


def _draw_study_figures(plotting, study, xs, ys, s_base, s_adj, target, avoid, sign, levels, labels,
                        baseline, adjusted, out):
    fig4 = plotting.plot_brt_slice(
        xs, ys, s_base, s_adj, out / "fig4_brt_slice.png", levels=levels, labels=labels,
        target_values=target, avoid_values=avoid, sign=sign, title=f"{study.name}: certified safe sets (slice)")
    bars = plotting.plot_volume_bars(
        {"baseline": _certified_volume(baseline), "outlier-adjusted": _certified_volume(adjusted)},
        out / "fig5_volumes.png",
        title=f"eps = {study.verify.epsilon:g}, beta = {study.verify.beta:g}")
    return {"brt_slice": fig4.name, "volume_bars": bars.name, "data": "figure_data.npz"}


def print_summary(s: dict) -> None:
    lines = [
        f"study {s['study']}: epsilon {s['epsilon']:g}, beta {s['beta']:g}, n {s['n']:,} "
        f"({s['selection']}); learned set volume {s['learned_volume']:.4f}",
        f"{'':12s}{'volume':>10s}{'95% interval':>20s}{'level':>12s}{'k':>8s}{'n':>10s}{'margin':>11s}"
        f"{'per-level vol':>15s}",
    ]
    for name in ("baseline", "adjusted"):
        r = s[name]
        level = "-" if r["level"] is None else f"{r['level']:.4g}"
        k = "-" if r["k"] is None else str(r["k"])
        nn = "-" if r["n"] is None else f"{r['n']:,}"
        lo, hi = r.get("volume_interval") or (None, None)
        interval = "-" if lo is None else f"[{lo:.4f}, {hi:.4f}]"
        margin = "-" if r.get("margin") is None else f"{r['margin']:.2e}"
        lines.append(f"{name:12s}{r['volume']:10.4f}{interval:>20s}{level:>12s}{k:>8s}{nn:>10s}{margin:>11s}"
                     f"{r['per_level_volume']:15.4f}")
    for name in ("baseline", "adjusted"):
        procs = ", ".join(f"{k} {v:.4f}" for k, v in s[name].get("procedures", {}).items())
        if procs:
            lines.append(f"{name} by procedure: {procs}")
    d = s.get("adjusted_minus_baseline")
    if d:
        lines.append(f"adjusted - baseline volume: {d['estimate']:.4f} (95% paired interval "
                     f"[{d['low']:.4f}, {d['high']:.4f}])")
    it = s["iterative_baseline"]
    if it.get("rounds"):
        lines.append(f"iterative baseline: volume {it['volume']:.4f} after {it['rounds']} rounds, "
                     f"final round clean: {it['final_round_clean']}")
    for name, f in (s.get("falsification") or {}).items():
        if f:
            uniform = f["uniform_per_1000_rollouts"]
            lines.append(f"{name} falsifier ({f['method']}): {f['counterexamples']} counterexamples in "
                         f"{f['rollouts']:,} rollouts ({f['per_1000_rollouts']:.2f} per 1000; uniform sampling "
                         f"{uniform:.2f}), {f['in_certified_set']} inside the certified set")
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
    print("\n".join(lines))


def study_main(build, argv=None):
    """Command line of one study: ``--preset quick|paper``, ``--out``, ``--checkpoint``."""
    parser = argparse.ArgumentParser(description=build.__doc__)
    parser.add_argument("--preset", choices=["quick", "paper", "smoke"], default="quick")
    parser.add_argument("--out", default=None, help="output directory (default runs/<study>)")
    parser.add_argument("--checkpoint", default=None,
                        help="start from this DeepReach .pth or reachjax run instead of the default")
    parser.add_argument("--seed", type=int, default=None, help="seed of the verifications (default: the preset's)")
    parser.add_argument("--no-falsify", action="store_true", help="skip the counterexample search")
    parser.add_argument("--falsifier-labels", action="store_true",
                        help="refit on the falsifier's counterexamples too, in place of as many uniform labels")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    study = build(args.preset, checkpoint=args.checkpoint)
    if args.seed is not None:
        study = dataclasses.replace(study, verify=dataclasses.replace(study.verify, seed=args.seed))
    if study.falsify is not None:
        study = dataclasses.replace(study, falsify=None if args.no_falsify else dataclasses.replace(
            study.falsify, seed=study.verify.seed))
    if args.falsifier_labels:
        if study.falsify is None:
            parser.error("--falsifier-labels needs the falsifier (drop --no-falsify)")
        study = dataclasses.replace(study, falsifier_labels=True)
    out = args.out or str(REPO_ROOT / "runs" / (study.name if args.preset != "smoke"
                                                 else f"{study.name}_smoke"))
    try:
        run_study(study, out, progress=not args.no_progress)
    except KeyboardInterrupt:
        print(f"interrupted: every finished step is saved in {out}; rerun the same command to resume",
              file=sys.stderr)
        raise SystemExit(130) from None
    except ValueError as err:  # bad settings, a directory in use, another run's files
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
