"""Systems from dynamics alone, their public check, and certifying an analytic value function."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reachjax as rj
from reachjax.systems import Air3D, Dubins3D, SystemCheckError
from reachjax.systems.base import register_static_pytree


@register_static_pytree
@dataclasses.dataclass(frozen=True)
class AffineDubins(rj.ControlAffineSystem, Dubins3D):
    """Dubins3D written as f + G u: the derived H and u* must equal the hand-written ones."""

    name = "affine_dubins"
    control_bounds: ClassVar[tuple] = ((-1.1,), (1.1,))

    def drift(self, x):
        return jnp.stack([self.velocity * jnp.cos(x[2]), self.velocity * jnp.sin(x[2]), 0.0 * x[2]])

    def control_matrix(self, x):
        return jnp.array([[0.0], [0.0], [1.0]], x.dtype)

    dynamics = rj.ControlAffineSystem.dynamics
    hamiltonian = rj.ControlAffineSystem.hamiltonian
    optimal_control = rj.ControlAffineSystem.optimal_control
    control_samples = rj.ControlAffineSystem.control_samples


@register_static_pytree
@dataclasses.dataclass(frozen=True)
class AffineAir3D(rj.ControlAffineSystem, Air3D):
    name = "affine_air3d"
    control_bounds: ClassVar[tuple] = ((-3.0,), (3.0,))
    disturbance_bounds: ClassVar[tuple] = ((-3.0,), (3.0,))

    def drift(self, x):
        v = self.velocity
        return jnp.stack([-v + v * jnp.cos(x[2]), v * jnp.sin(x[2]), 0.0 * x[2]])

    def control_matrix(self, x):
        return jnp.stack([x[1], -x[0], -1.0])[:, None]

    def disturbance_matrix(self, x):
        return jnp.array([[0.0], [0.0], [1.0]], x.dtype)

    dynamics = rj.ControlAffineSystem.dynamics
    hamiltonian = rj.ControlAffineSystem.hamiltonian
    optimal_control = rj.ControlAffineSystem.optimal_control
    optimal_disturbance = rj.ControlAffineSystem.optimal_disturbance
    control_samples = rj.ControlAffineSystem.control_samples
    disturbance_samples = rj.ControlAffineSystem.disturbance_samples


@pytest.mark.parametrize("derived,shipped", [(AffineDubins(mode="avoid"), Dubins3D(mode="avoid")),
                                             (AffineDubins(mode="reach"), Dubins3D(mode="reach")),
                                             (AffineAir3D(), Air3D())])
@pytest.mark.slow
def test_shipped_systems_agree_with_their_derived_control_affine_form(derived, shipped):
    x = shipped.sample_test_box(jax.random.PRNGKey(0), 512)
    p = jax.random.normal(jax.random.PRNGKey(1), (512, 3))
    for method in ("hamiltonian", "optimal_control", "optimal_disturbance"):
        ours = jax.vmap(getattr(derived, method))(x, p)
        theirs = jax.vmap(getattr(shipped, method))(x, p)
        np.testing.assert_allclose(np.asarray(ours), np.asarray(theirs), rtol=1e-5, atol=1e-5, err_msg=method)
    rj.check_system(derived)


def test_check_system_names_the_mismatch():
    @register_static_pytree
    @dataclasses.dataclass(frozen=True)
    class WrongSign(Dubins3D):
        name = "wrong_sign"

        def hamiltonian(self, x, p):
            return -super().hamiltonian(x, p)

    with pytest.raises(SystemCheckError, match="wrong_sign: hamiltonian vs optimal inputs by"):
        rj.check_system(WrongSign())

    @register_static_pytree
    @dataclasses.dataclass(frozen=True)
    class LazyControl(Dubins3D):
        name = "lazy_control"

        def optimal_control(self, x, p):
            return jnp.zeros((1,), x.dtype)

        def hamiltonian(self, x, p):
            return p @ self.dynamics(x, self.optimal_control(x, p), jnp.zeros((0,)))

    with pytest.raises(SystemCheckError, match="control beaten by sample"):
        rj.check_system(LazyControl())


@register_static_pytree
@dataclasses.dataclass(frozen=True)
class Corridor(rj.ControlAffineSystem):
    """``x' = u + d``, ``|u| <= 1``, ``|d| <= 2``: the disturbance wins at net speed 1.

    Avoid the target ``|x| <= R``. Closed form: ``V(t, x) = max(|x| - t, 0) - R``, so the safe
    set at ``T = 1`` is ``|x| >= 1 + R``: with ``R = 0.25`` on the box ``[-3, 3]`` it holds
    ``(3 - 1.25) / 3 = 0.58333`` of the box, and every rollout from it is safe.
    """

    mode: str = "avoid"
    radius: float = 0.25
    t_max: float = 1.0
    name: ClassVar[str] = "corridor"
    state_dim: ClassVar[int] = 1
    control_dim: ClassVar[int] = 1
    disturbance_dim: ClassVar[int] = 1
    control_bounds: ClassVar[tuple] = ((-1.0,), (1.0,))
    disturbance_bounds: ClassVar[tuple] = ((-2.0,), (2.0,))
    state_test_range = ((-3.0, 3.0),)
    state_mean = (0.0,)
    state_var = (3.0,)

    def drift(self, x):
        return jnp.zeros((1,), x.dtype)

    def control_matrix(self, x):
        return jnp.ones((1, 1), x.dtype)

    def disturbance_matrix(self, x):
        return jnp.ones((1, 1), x.dtype)

    def target(self, x):
        return jnp.abs(x[0]) - self.radius


def _corridor_value(t, x):
    return jnp.maximum(jnp.abs(x[0]) - t, 0.0) - 0.25


@pytest.mark.slow
def test_verify_an_analytic_value_function_on_a_user_system_certifies_the_closed_form_volume(monkeypatch):
    from reachjax.systems import SYSTEMS

    system = Corridor()
    rj.check_system(system)
    monkeypatch.setattr("reachjax.systems.SYSTEMS", dict(SYSTEMS))  # registered for this test only
    rj.register_system(Corridor)
    assert rj.make_system("corridor") == system
    value = rj.ValueFunction(system, _corridor_value, takes_params=False, name="closed form")
    settings = rj.VerifySettings(n=2000, epsilon=0.01, beta=1e-6, volume_samples=40_000, iterative_rounds=0)
    results = rj.verify(value, settings, rollout_settings=rj.RolloutSettings(dt=0.01), progress=False)
    assert results.learned_set.k == 0                           # the closed form is exact: no violation
    cert = results.certificate
    interval = cert.volume
    assert cert.certified and interval.low <= 1.75 / 3 <= interval.high
    assert abs(cert.volume.estimate - 1.75 / 3) < 0.01
    # the same value function as an explicit policy gives the same flags
    flags = rj.rollout(value, np.array([[1.0], [1.3], [-2.0], [-1.2]], np.float32),
                       rj.RolloutSettings(dt=0.01))["unsafe"]
    assert flags.tolist() == [True, False, False, True]


@pytest.mark.slow
def test_a_flax_mlp_that_is_not_a_siren_rolls_out_refits_and_verifies(tmp_path):
    import flax.linen as nn

    from reachjax.outlier_adjusted import RetrainSettings

    class MLP(nn.Module):
        @nn.compact
        def __call__(self, z):
            return nn.Dense(1)(nn.tanh(nn.Dense(32)(z)))[0]

    system = rj.make_system("dubins3d", t_max=0.2)
    mlp = MLP()
    params = mlp.init(jax.random.PRNGKey(0), jnp.zeros(4))

    def value(params, t, x):  # a learned V of another architecture: l(x) plus a small network term
        return system.target(x) + 0.1 * mlp.apply(params, jnp.concatenate([jnp.reshape(t, (1,)), x]))

    fn = rj.ValueFunction(system, value, params, name="mlp")
    states = np.asarray(system.sample_test_box(jax.random.PRNGKey(1), 32))
    out = rj.rollout(fn, states, rj.RolloutSettings(dt=0.02))
    assert out["costs"].shape == (32,) and np.isfinite(out["costs"]).all()
    early = rj.early_exit_rollout(fn, states, rj.RolloutSettings(dt=0.02))
    np.testing.assert_array_equal(early["unsafe"], out["unsafe"])
    settings = RetrainSettings(num_labels=64, num_steps=4, batch_size=16, eval_every=2, lr=1e-3)
    labels = rj.cost_labels(fn, settings, tmp_path / "labels.npz", rj.RolloutSettings(dt=0.02))
    refit = rj.retrain(fn, labels, settings, tmp_path / "refit")
    assert [h["step"] for h in refit.history] == [2, 4]
    assert jax.tree.structure(refit.value) == jax.tree.structure(fn)
    assert jax.tree.structure(refit.value.params) == jax.tree.structure(params)
    results = rj.verify(fn, rj.VerifySettings(n=50, epsilon=0.3, beta=0.05, volume_samples=2000,
                                              iterative_rounds=0), set_value=refit.value,
                        rollout_settings=rj.RolloutSettings(dt=0.02), progress=False)
    assert results.learned_set.n == 50
