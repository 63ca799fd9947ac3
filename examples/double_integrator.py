"""A new system end to end: a double integrator with its value function in closed form.

    python examples/double_integrator.py [--quick]

``docs/new_system.md`` walks through it; ``tests/test_new_system.py`` runs it at small sizes.
The state is ``(x, v)``, ``x' = v``, ``v' = u`` with ``|u| <= u_max``; the region to avoid is
the wall ``{x >= wall}``. Braking at full force is optimal, so (``t`` the time to go)

    V(t, x, v) = wall - x - b(v, t),   b = 0 (v <= 0),  v^2 / (2 u_max) (0 < v <= u_max t),
                                       v t - u_max t^2 / 2 (v > u_max t),

where ``b`` is how far the braking cart still travels within ``t``: the safe set at the horizon
``T`` is ``{V(T, .) > 0}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import tempfile
from pathlib import Path
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

import reachjax as rj
from reachjax.value.base import chunked_values


@dataclasses.dataclass(frozen=True)
class DoubleIntegrator(rj.ControlAffineSystem):
    """``x' = v, v' = u``, ``|u| <= u_max``: avoid the wall ``x >= wall``."""

    mode: str = "avoid"
    u_max: float = 1.0
    wall: float = 0.5
    t_max: float = 1.0
    name: ClassVar[str] = "double_integrator"
    state_dim: ClassVar[int] = 2
    control_dim: ClassVar[int] = 1
    state_test_range: ClassVar[tuple] = ((-1.0, 1.0), (-1.0, 1.0))

    @property
    def control_bounds(self):
        return (-self.u_max,), (self.u_max,)

    def drift(self, x):
        return jnp.stack([x[1], jnp.zeros_like(x[1])])

    def control_matrix(self, x):
        return jnp.array([[0.0], [1.0]], x.dtype)

    def target(self, x):
        return self.wall - x[0]


# ---------------------------------------------------------------------------- the analytic truth

SYSTEM = DoubleIntegrator()


def exact_value(t, x, system: DoubleIntegrator = SYSTEM):
    """``V(t, x)``: the wall's distance minus the braking distance within the time to go ``t``."""
    u, v = system.u_max, x[1]
    coast = jnp.where(v <= u * t, v ** 2 / (2 * u), v * t - u * t ** 2 / 2)
    return system.wall - x[0] - jnp.where(v <= 0, 0.0, coast)


def braking(t, x, system: DoubleIntegrator = SYSTEM):
    """The optimal policy: full braking, ``u = -u_max`` (no disturbance)."""
    return jnp.full((1,), -system.u_max, x.dtype), jnp.zeros((0,), x.dtype)


def exact(system: DoubleIntegrator = SYSTEM) -> rj.ValueFunction:
    """The closed-form ``V`` with its optimal policy, as an ``rj.Value``."""
    if system == SYSTEM:
        return rj.ValueFunction(system, exact_value, takes_params=False, policy_fn=braking, name="exact")
    return rj.ValueFunction(system, functools.partial(exact_value, system=system), takes_params=False,
                            policy_fn=functools.partial(braking, system=system), name="exact")


def truly_unsafe_fraction(value: rj.Value, level: float, num: int = 200_000, seed: int = 1) -> tuple[float, int]:
    """Of ``num`` uniform test-box states inside the set ``{V >= level}`` of ``value``, the
    fraction the analytic truth calls unsafe (``exact_value(T, x) <= 0``), and how many were inside."""
    system = value.system
    states = system.sample_test_box(jax.random.PRNGKey(seed), num)
    learned = chunked_values(value, system.t_max, states)
    truth = np.asarray(jax.vmap(lambda x: exact_value(system.t_max, x, system))(states))
    inside = np.asarray(system.mode.in_safe_set(learned, level))
    return (float(np.mean(truth[inside] <= 0)) if inside.any() else 0.0), int(inside.sum())


def euler_violations(dts=(0.01, 0.002), num: int = 10_000, seed: int = 0) -> dict[float, int]:
    """Violations of the exact ``V``'s braking policy among ``num`` states of its safe set
    ``{V(T) >= 0}``, at each Euler step: none in continuous time, a few from Euler's overshoot."""
    system, value = SYSTEM, exact()
    states = np.asarray(system.sample_test_box(jax.random.PRNGKey(seed), 2 * num))
    states = states[np.asarray(jax.vmap(lambda x: exact_value(system.t_max, x))(states)) >= 0][:num]
    return {dt: int(rj.rollout(value, states, rj.RolloutSettings(dt=dt)).unsafe.sum()) for dt in dts}


def certify(value: rj.Value, n: int, epsilon: float, beta: float, dt: float = 0.01,
            volume_samples: int = 100_000) -> rj.Verification:
    """``rj.verify`` of ``value`` at ``n`` rollouts from its learned set."""
    settings = rj.VerifySettings(n=n, epsilon=epsilon, beta=beta, volume_samples=volume_samples, iterative_rounds=0)
    return rj.verify(value, settings, rollout_settings=rj.RolloutSettings(dt=dt), progress=False)


def tiny_training(num_steps: int = 1500) -> rj.TrainSettings:
    """A small network and sampler that train on two CPU cores in about a minute."""
    return rj.TrainSettings(numpoints=2000, pretrain_iters=200, counter_end=num_steps - 400, num_steps=num_steps,
                            num_src_samples=200, hidden_features=32, num_hidden_layers=2, lr=1e-3,
                            boundary="exact", checkpoint_every=num_steps, log_every=100)


def report(name: str, result: rj.Verification, value: rj.Value) -> dict:
    """The certificate and the certified set's truly unsafe fraction against the analytic truth."""
    cert = result.certificate
    row = {"value": name, "certified": cert.certified, "level": cert.level, "k": cert.k, "n": cert.n,
           "epsilon": cert.epsilon, "volume": cert.volume.estimate}
    if cert.certified:
        row["truly_unsafe_fraction"], row["inside"] = truly_unsafe_fraction(value, cert.level)
    return row


def grid_truth(resolution: int = 101):
    """The grid solution (hj-reachability, the ``groundtruth`` extra) of the same problem."""
    return rj.solve_ground_truth(SYSTEM, resolution)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small sizes (as the test runs them)")
    parser.add_argument("--out", type=Path, default=None, help="training run directory (default: a temporary one)")
    args = parser.parse_args(argv)
    n, steps, epsilon, beta = (2000, 1500, 0.02, 1e-3) if args.quick else (10_000, 3000, 0.01, 1e-6)
    print("check_system:", rj.check_system(SYSTEM))
    out = {"euler_violations": euler_violations(num=n)}
    print("violations of the exact V's policy from its safe set, by Euler step:", out["euler_violations"])
    value = exact()
    out["exact"] = report("exact", certify(value, n, epsilon, beta), value)
    print(out["exact"])
    run_dir = args.out or Path(tempfile.mkdtemp()) / "double_integrator"
    trained = rj.train(SYSTEM, tiny_training(steps), run_dir, progress=False).value
    out["trained"] = report("trained", certify(trained, n, epsilon, beta), trained)
    print(out["trained"])
    gt = grid_truth()
    out["grid"] = {"safe_fraction": 1.0 - gt.brt_fraction, "exact_iou": rj.compare(value, gt).iou,
                   "trained_iou": rj.compare(trained, gt).iou}
    print("grid truth:", out["grid"])
    found = rj.falsify(trained, rj.FalsifySettings(budget=512, batch=64), rollout_settings=rj.RolloutSettings(dt=0.01))
    out["falsifier"] = {"counterexamples": len(found.states), "unconfirmed": found.unconfirmed,
                        "truly_unsafe": int(np.sum(np.asarray(jax.vmap(lambda x: exact_value(SYSTEM.t_max, x))(
                            found.states)) <= 0)) if len(found.states) else 0}
    print("falsifier:", out["falsifier"])
    return out


if __name__ == "__main__":
    main()
