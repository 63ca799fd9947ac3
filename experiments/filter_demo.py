"""A certified safety filter around a colliding nominal controller (multivehicle; docs/deploy.md).

``python -m experiments.filter_demo --out docs/runs/filter_demo.json --figure docs/filter_demo.png``

1. Certify the shipped network's pure safety policy (``verify``).
2. Build the switching filter from that certificate and certify the filtered loop itself
   (``verify(filter_policy(f, nominal), set_value=value)``, the same samples: same seed).
3. From fresh states of the certified set: collision rates of the nominal loop and of the
   filtered loop (Clopper-Pearson intervals), the intervention rate, a figure.
4. Export the filter, load it with ``reachjax/deploy/loader.py``, compare it with the library on
   10,000 states, time it, and run the same closed loop from the artifact.

``python -m experiments.filter_demo --onnx-probe`` (needs jax2onnx and onnxruntime) reports
whether jax2onnx converts the SIREN value and its input gradient.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib.util
import json
import shlex
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import reachjax as rj
from reachjax.deploy import (
    SafetyFilter,
    certified_states,
    export_filter,
    filter_policy,
    simulate_exported,
    simulate_filter,
)
from reachjax.simulate.rollouts import RolloutSettings
from reachjax.util.provenance import machine

#: Goals of the nominal controller, one per car: a triangle closer than the collision radius
#: (0.25), so that the cars collide whenever two of them arrive.
GOALS = ((0.08, 0.0), (-0.04, 0.07), (-0.04, -0.07))
GAIN = 2.0  # 1/s, heading error to turn rate
LOADER = Path(__file__).resolve().parents[1] / "reachjax" / "deploy" / "loader.py"


def go_to_goal(t, x):
    """Each car turns toward its goal at ``GAIN`` times the heading error (clipped to the box)."""
    pos, th = x[:6].reshape(3, 2), x[6:9]
    goals = jnp.asarray(GOALS, x.dtype)
    heading = jnp.arctan2(goals[:, 1] - pos[:, 1], goals[:, 0] - pos[:, 0])
    return jnp.clip(GAIN * rj.systems.wrap_angle(heading - th), -1.1, 1.1)


def stream(name: str) -> int:
    """A random stream's number derived from its name."""
    return int.from_bytes(hashlib.sha256(f"filter_demo.{name}".encode()).digest()[:4], "little")


def _cert(c) -> dict:
    return {k: getattr(c, k) for k in ("method", "certified", "level", "k", "n", "epsilon", "beta")} | {
        "volume": c.volume.estimate}


def _rate(r) -> dict:
    return dataclasses.asdict(r)


def _load_loader():
    spec = importlib.util.spec_from_file_location("filter_loader", LOADER)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _compare_artifact(f, loaded, num, key) -> dict:
    """Max abs differences of the artifact against the library on ``num`` test-box states, and times."""
    s = f.system
    kx, ku, kt = jax.random.split(key, 3)
    x = np.asarray(s.sample_test_box(kx, num))
    u_nom = np.asarray(jax.random.uniform(ku, (num, s.control_dim), minval=-1.5, maxval=1.5))
    t = np.asarray(jax.random.uniform(kt, (num,), maxval=s.t_max))
    with jax.default_matmul_precision("highest"):
        lib = jax.jit(f.batch())(t, x, u_nom)
        lib_m = jax.jit(jax.vmap(f.monitor))(t, x)
    u, active = loaded.filter(t, x, u_nom)
    margin = loaded.monitor(t, x)
    started = time.perf_counter()
    for _ in range(5):
        loaded.filter(t[:1000], x[:1000], u_nom[:1000])
    per_1000 = (time.perf_counter() - started) / 5
    return {"states": num, "max_abs_diff_u": float(np.max(np.abs(u - np.asarray(lib.u)))),
            "active_disagreements": int(np.sum(active != np.asarray(lib.active))),
            "max_abs_diff_monitor": float(np.max(np.abs(margin - np.asarray(lib_m)))),
            "filter_seconds_per_1000_states": per_1000}


def onnx_probe() -> dict:
    """Whether jax2onnx converts the SIREN value and its input gradient (checked with onnxruntime)."""
    import jax2onnx
    import onnxruntime as ort

    from reachjax.value.base import ValueModel
    from reachjax.value.siren import _batched_pass

    model = ValueModel(rj.make_system("multivehicle"), 16, 1)
    value = model.bind(model.init(jax.random.PRNGKey(0)))
    norm = model.normalisation
    scale = norm.value_var / norm.value_normto

    def inputs(t, x):
        mean, var = jnp.asarray(norm.state_mean, x.dtype), jnp.asarray(norm.state_var, x.dtype)
        return jnp.concatenate([t[:, None], (x - mean) / var], axis=1)

    def batched_value(t, x):  # written for a batch: jax2onnx has no batching rule for flax's Dense
        return model.network.apply(value.params, inputs(t, x))[:, 0] * scale + norm.value_mean

    def autodiff_gradient(t, x):
        return jax.grad(lambda y: jnp.sum(batched_value(t, y)))(x)

    def fused_gradient(t, x):  # the library's hand-written backward pass
        return _batched_pass(value.params, inputs(t, x))[1][:, 1:] / jnp.asarray(norm.state_var, x.dtype) * scale

    x = np.asarray(model.system.sample_test_box(jax.random.PRNGKey(1), 256))
    t = np.asarray(jax.random.uniform(jax.random.PRNGKey(2), (256,)))
    reference = {"value": np.asarray(jax.vmap(value.value)(t, x)),
                 "gradient": np.asarray(jax.vmap(lambda a, b: value.value_and_grad(a, b)[1])(t, x))}
    from importlib import metadata

    out = {"jax2onnx": metadata.version("jax2onnx"), "onnxruntime": ort.__version__, "states": 256}
    for name, fn, ref in (("vmapped_value", jax.vmap(value.value), "value"), ("value", batched_value, "value"),
                          ("autodiff_gradient", autodiff_gradient, "gradient"),
                          ("fused_gradient", fused_gradient, "gradient")):
        try:
            onnx_model = jax2onnx.to_onnx(fn, [("B",), ("B", 9)])
            session = ort.InferenceSession(onnx_model.SerializeToString())
            got = session.run(None, {i.name: a for i, a in zip(session.get_inputs(), (t, x), strict=True)})[0]
            out[name] = {"converted": True, "max_abs_diff": float(np.max(np.abs(got - reference[ref])))}
        except Exception as err:  # the converter's error is the finding
            out[name] = {"converted": False, "error": f"{type(err).__name__}: {str(err).splitlines()[0]}"}
    return out


def main(argv=None) -> int:
    if argv is None and sys.argv[1:] == ["--onnx-probe"]:
        print(json.dumps(onnx_probe(), indent=1))
        return 0
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=20_000)
    p.add_argument("--epsilon", type=float, default=1e-2)
    p.add_argument("--beta", type=float, default=1e-6)
    p.add_argument("--dt", type=float, default=0.01)
    p.add_argument("--volume-samples", type=int, default=100_000)
    p.add_argument("--fresh", type=int, default=2000, help="fresh states of the certified set for the rates")
    p.add_argument("--margins", type=lambda text: [float(m) for m in text.split(",")], default=[0.0, 0.1],
                   help="comma-separated switching margins (V units); the last one is exported")
    p.add_argument("--filter-mode", default="switch", choices=("switch", "qp"))
    p.add_argument("--alpha", type=float, default=1.0, help="qp: decay rate of the margin, 1/s")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="docs/runs/filter_demo.json")
    p.add_argument("--figure", default="docs/filter_demo.png")
    p.add_argument("--artifact", default="/tmp/filter_demo_artifact")
    args = p.parse_args(argv)
    started = time.time()
    timings = {}
    value = rj.pretrained("multivehicle_avoid")
    settings = rj.VerifySettings(n=args.n, epsilon=args.epsilon, beta=args.beta, iterative_rounds=0,
                                 volume_samples=args.volume_samples, seed=args.seed)
    rs = RolloutSettings(dt=args.dt)
    t0 = time.time()
    pure = rj.verify(value, settings, rollout_settings=rs, progress=False)
    timings["verify_pure_s"] = time.time() - t0
    if not pure.certificate.certified:
        raise SystemExit(f"the pure policy certified nothing: {pure.certificate.note}")
    key = jax.random.PRNGKey(args.seed)
    base = SafetyFilter(value, pure.certificate, mode="switch")
    fresh = certified_states(base, args.fresh, jax.random.fold_in(key, stream("fresh")))
    nominal_loop = simulate_filter(filter_policy(base, go_to_goal, enabled=False), fresh, rs, keep=24)
    loops = []
    for margin in args.margins:  # each filtered loop certified by itself, on the same samples (same seed)
        f = SafetyFilter(value, pure.certificate, mode=args.filter_mode, margin=margin, alpha=args.alpha)
        t0 = time.time()
        filtered = rj.verify(filter_policy(f, go_to_goal, "go_to_goal"), settings, set_value=value,
                             rollout_settings=rs, progress=False)
        timings[f"verify_filtered_margin_{margin:g}_s"] = time.time() - t0
        filtered_loop = simulate_filter(filter_policy(f, go_to_goal), fresh, rs, keep=24)
        loops.append({"margin": margin, "filtered_loop_certificate": _cert(filtered.certificate),
                      "filtered_learned_set": dataclasses.asdict(filtered.learned_set),
                      "filtered_collision_rate": _rate(filtered_loop.collision_rate()),
                      "intervention_rate": filtered_loop.intervention_rate()})
    artifact = export_filter(f, args.artifact, extra={"checkpoint": "pretrained:multivehicle_avoid"})
    t0 = time.time()
    loaded = _load_loader().load_filter(args.artifact)
    load_s = time.time() - t0
    agreement = _compare_artifact(f, loaded, 10_000, jax.random.fold_in(key, stream("compare")))
    t0 = time.time()
    exported_loop = simulate_exported(loaded.filter, f.system, go_to_goal, fresh, rs)
    timings["exported_loop_s"] = time.time() - t0
    shown = (list(np.flatnonzero(nominal_loop.unsafe[:24])) + list(range(24)))[:3]  # collisions of the nominal
    rj.plotting.plot_filter_trajectories(nominal_loop.trajectories[shown], filtered_loop.trajectories[shown],
                                         args.figure, radius=f.system.radius, goals=GOALS,
                                         title=f"{f.mode}, margin {f.margin:g}")
    report = {
        "command": "PYTHONPATH=. python -m experiments.filter_demo " + shlex.join(sys.argv[1:] if argv is None
                                                                                  else argv),
        "machine": machine(), "system": "multivehicle", "checkpoint": "pretrained:multivehicle_avoid",
        "rollout": {"dt": args.dt, "horizon": f.system.t_max},
        "verify_settings": {"n": args.n, "epsilon": args.epsilon, "beta": args.beta, "seed": args.seed,
                            "volume_samples": args.volume_samples, "selection": settings.selection},
        "nominal": {"controller": "go to goal", "goals": GOALS, "gain": GAIN},
        "filter": {"mode": f.mode, "alpha": f.alpha, "level": f.level},
        "pure_policy_certificate": _cert(pure.certificate),
        "pure_learned_set": dataclasses.asdict(pure.learned_set),
        "fresh_states": args.fresh,
        "nominal_collision_rate": _rate(nominal_loop.collision_rate()),
        "filtered": loops,
        "exported": {"margin": f.margin, "load_s": load_s, **agreement,
                     "collision_rate": _rate(exported_loop.collision_rate()),
                     "intervention_rate": exported_loop.intervention_rate(),
                     "flags_equal_library": int(np.sum(exported_loop.unsafe == filtered_loop.unsafe)),
                     "certificate_sha256": artifact.certificate["artifact_sha256"]},
        "timings": {**timings, "total_s": time.time() - started},
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(rj.util.to_json(report), indent=2) + "\n")
    print(json.dumps(rj.util.to_json({k: report[k] for k in ("pure_policy_certificate", "nominal_collision_rate",
                                                             "filtered")}), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
