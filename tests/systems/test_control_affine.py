"""Systems from dynamics alone (``reachjax.systems.control_affine``): the derived Hamiltonian and
inputs, ``check_system`` and the one-line errors a user's system meets, and certifying an
analytic value function."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reachjax as rj
from reachjax.systems import Dubins3D, SystemCheckError
from tests.toys import Cart, Corridor, PlainCart


# ---- the hand-written forms the shipped systems had before they derived H and u* (the reference)
def _old_dubins3d(s, x, p):
    h = s.velocity * (jnp.cos(x[2]) * p[0] + jnp.sin(x[2]) * p[1]) + s.mode.sign * s.omega_max * jnp.abs(p[2])
    f = lambda u: jnp.stack([s.velocity * jnp.cos(x[2]), s.velocity * jnp.sin(x[2]), u[0]])
    u = (s.mode.sign * s.omega_max * jnp.sign(p[2]))[None]
    return h, u, jnp.zeros((0,)), f(u), p[2:3]


def _old_air3d(s, x, p):
    v, w = s.velocity, s.omega_max
    switch = p[0] * x[1] - p[1] * x[0] - p[2]
    h = w * jnp.abs(switch) - w * jnp.abs(p[2]) + v * (jnp.cos(x[2]) - 1.0) * p[0] + v * jnp.sin(x[2]) * p[1]
    u, d = (w * jnp.sign(switch))[None], (-w * jnp.sign(p[2]))[None]
    f = jnp.stack([-v + v * jnp.cos(x[2]) + u[0] * x[1], v * jnp.sin(x[2]) - u[0] * x[0], d[0] - u[0]])
    return h, u, d, f, jnp.stack([switch, p[2]])


def _old_dubins_pair(s, x, p):
    v, w = s.velocity, s.omega_max
    switches = jnp.stack([p[0] * x[1] - p[1] * x[0] - p[2], p[2]])
    h = v * (jnp.cos(x[2]) - 1.0) * p[0] + v * jnp.sin(x[2]) * p[1] + w * jnp.sum(jnp.abs(switches))
    u = w * jnp.sign(switches)
    f = jnp.stack([-v + v * jnp.cos(x[2]) + u[0] * x[1], v * jnp.sin(x[2]) - u[0] * x[0], u[1] - u[0]])
    return h, u, jnp.zeros((0,)), f, switches


def _old_multivehicle(s, x, p):
    th = x[6:9]
    h = s.velocity * jnp.sum(jnp.cos(th) * p[0:6:2] + jnp.sin(th) * p[1:6:2]) + s.omega_max * jnp.sum(jnp.abs(p[6:9]))
    u = s.omega_max * jnp.sign(p[6:9])
    f = jnp.concatenate([s.velocity * jnp.stack([jnp.cos(th), jnp.sin(th)], axis=-1).reshape(-1), u])
    return h, u, jnp.zeros((0,)), f, p[6:9]


OLD_FORMS = [("dubins3d", "avoid", _old_dubins3d), ("dubins3d", "reach", _old_dubins3d), ("air3d", "avoid", _old_air3d),
             ("dubins_pair", "avoid", _old_dubins_pair), ("multivehicle", "avoid", _old_multivehicle)]


@pytest.mark.parametrize("name,mode,old", OLD_FORMS, ids=[f"{n}-{m}" for n, m, _ in OLD_FORMS])
def test_derived_hamiltonian_and_inputs_equal_the_old_hand_written_forms(name, mode, old):
    system = rj.make_system(name, mode)
    assert isinstance(system, rj.ControlAffineSystem)
    for method in ("hamiltonian", "optimal_control", "optimal_disturbance", "dynamics"):
        assert getattr(type(system), method) is getattr(rj.ControlAffineSystem, method), f"{method} is hand-written"
    # test-box states, states far outside it, and costates over six orders of magnitude
    n = 4096
    x = system.sample_test_box(jax.random.PRNGKey(0), n) * jnp.where(jnp.arange(n) % 4 == 0, 5.0, 1.0)[:, None]
    p = jax.random.normal(jax.random.PRNGKey(1), (n, system.state_dim)) * 10.0 ** jax.random.randint(
        jax.random.PRNGKey(2), (n, 1), -3, 3)
    p = p.at[::7, -1].set(0.0)  # a zero switching function: u* is the box centre either way

    def derived(x, p):
        u, d = system.optimal_control(x, p), system.optimal_disturbance(x, p)
        return system.hamiltonian(x, p), u, d, system.dynamics(x, u, d)

    h, u, d, f = jax.jit(jax.vmap(derived))(x, p)
    h0, u0, d0, f0, switch = jax.jit(jax.vmap(lambda x, p: old(system, x, p)))(x, p)
    scale = np.asarray(jnp.max(jnp.abs(p), axis=1) * (1 + jnp.max(jnp.abs(x), axis=1)))
    np.testing.assert_allclose(h, h0, rtol=0, atol=1e-6 * float(scale.max()))
    assert np.all(np.abs(np.asarray(h) - np.asarray(h0)) <= 1e-6 * scale)
    # the inputs agree exactly wherever the switching function is not within rounding of zero
    clear = np.all(np.abs(np.asarray(switch)) > 1e-5 * scale[:, None], axis=1)
    assert clear.mean() > 0.8
    np.testing.assert_array_equal(np.asarray(u)[clear], np.asarray(u0)[clear])
    np.testing.assert_array_equal(np.asarray(d)[clear], np.asarray(d0)[clear])
    np.testing.assert_allclose(np.asarray(f)[clear], np.asarray(f0)[clear], rtol=1e-6, atol=1e-6)
    if name in ("dubins3d", "multivehicle"):  # the reference-rollout systems: bitwise the same policy everywhere
        np.testing.assert_array_equal(np.asarray(u), np.asarray(u0))
        np.testing.assert_array_equal(np.asarray(f), np.asarray(f0))


def test_input_bounds_are_constructor_parameters():
    fast = rj.make_system("dubins3d", omega_max=2.0)
    assert fast.control_bounds == ((-2.0,), (2.0,))
    x, p = jnp.array([0.1, 0.2, 0.3]), jnp.array([0.0, 0.0, -1.0])
    np.testing.assert_array_equal(fast.optimal_control(x, p), [-2.0])
    air = rj.make_system("air3d", omega_max=1.5)
    assert air.control_bounds == air.disturbance_bounds == ((-1.5,), (1.5,))
    box = Corridor(control_bounds=[[-0.5], [1]])  # a field: stored as nested float tuples, hashable
    assert box.control_bounds == ((-0.5,), (1.0,)) and hash(box) == hash(Corridor(control_bounds=((-0.5,), (1.0,))))
    with pytest.raises(ValueError, match=r"control_bounds must be \(\(lo,\) \* 1, \(hi,\) \* 1\) with finite lo <= hi"):
        Corridor(control_bounds=((1.0,), (-1.0,)))


def test_check_system_names_the_mismatch():
    @dataclasses.dataclass(frozen=True)
    class WrongSign(Dubins3D):
        name = "wrong_sign"

        def hamiltonian(self, x, p):
            return -super().hamiltonian(x, p)

    with pytest.raises(SystemCheckError, match="wrong_sign: hamiltonian vs optimal inputs by"):
        rj.check_system(WrongSign())

    @dataclasses.dataclass(frozen=True)
    class LazyControl(Dubins3D):
        name = "lazy_control"

        def optimal_control(self, x, p):
            return jnp.zeros((1,), x.dtype)

        def hamiltonian(self, x, p):
            return p @ self.dynamics(x, self.optimal_control(x, p), jnp.zeros((0,)))

    with pytest.raises(SystemCheckError, match="control beaten by sample"):
        rj.check_system(LazyControl())


def _corridor_value(t, x):
    return jnp.maximum(jnp.abs(x[0]) - t, 0.0) - 0.25


@pytest.mark.slow
def test_verify_an_analytic_value_function_on_a_user_system_certifies_the_closed_form_volume(monkeypatch):
    from reachjax.systems import SYSTEMS

    system = Corridor()
    rj.check_system(system)
    monkeypatch.setattr("reachjax.systems.registry.SYSTEMS", dict(SYSTEMS))  # registered for this test only
    rj.register_system(Corridor)
    assert rj.make_system("corridor") == system
    value = rj.ValueFunction(system, _corridor_value, takes_params=False, name="closed form")
    settings = rj.VerifySettings(n=2000, epsilon=0.01, beta=1e-6, volume_samples=40_000, iterative_rounds=0)
    results = rj.verify(value, settings, rollout_settings=rj.RolloutSettings(dt=0.01), progress=False)
    assert results.learned_set.k == 0                           # the closed form is exact: no violation
    cert = results.certificate
    assert cert.certified and cert.volume.low <= 1.75 / 3 <= cert.volume.high
    assert abs(cert.volume.estimate - 1.75 / 3) < 0.01
    # the same value function as an explicit policy gives the same flags
    flags = rj.rollout(value, np.array([[1.0], [1.3], [-2.0], [-1.2]], np.float32),
                       rj.RolloutSettings(dt=0.01)).unsafe
    assert flags.tolist() == [True, False, False, True]


@pytest.mark.slow
def test_a_flax_mlp_that_is_not_a_siren_rolls_out_refits_and_verifies(tmp_path):
    import flax.linen as nn

    from reachjax.training.refit import RetrainSettings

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
    assert out.costs.shape == (32,) and np.isfinite(out.costs).all()
    early = rj.early_exit_rollout(fn, states, rj.RolloutSettings(dt=0.02))
    np.testing.assert_array_equal(early.unsafe, out.unsafe)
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


def _check(cls, **fields):
    return rj.check_system(cls(**fields), num_states=16, num_inputs=8)


def test_a_plain_frozen_dataclass_is_a_static_pytree_and_passes():
    system = Cart()
    assert jax.tree_util.tree_leaves(system) == [] and hash(system) == hash(Cart())
    errors = _check(Cart)
    assert set(errors.as_dict()) == {"hamiltonian_vs_optimal_inputs", "control_beaten_by_sample",
                                     "disturbance_beaten_by_sample"}
    # equal systems share compiled code: the system is static aux data of the pytree
    fn = jax.jit(lambda s, x: s.target(x))
    fn(Cart(), jnp.zeros(2))
    size = fn._cache_size()
    fn(Cart(), jnp.ones(2))
    assert fn._cache_size() == size


class TargetOfShapeOne(Cart):
    def target(self, x):
        return (0.5 - x[0])[None]


class DriftTooShort(Cart):
    def drift(self, x):
        return x[1:]


class ControlMatrixFlat(Cart):
    def control_matrix(self, x):
        return jnp.array([0.0, 1.0], x.dtype)


class ComplexTarget(Cart):
    def target(self, x):
        return (0.5 - x[0]) * (1 + 0j)


class LogTarget(Cart):
    def target(self, x):
        return jnp.log(0.5 - x[0])  # NaN beyond the wall


class PythonBranch(Cart):
    def target(self, x):
        return 0.5 - x[0] if x[0] < 0.5 else 0.0  # a Python branch on a traced value


class WideSamples(Cart):
    def control_samples(self, num, seed=0):
        return np.zeros((num, 2))


@pytest.mark.parametrize("cls,match", [
    (TargetOfShapeOne, r"^cart: TargetOfShapeOne\.target\(x\) must return a scalar \(shape \(\)\); got shape \(1,\)$"),
    (DriftTooShort, r"^cart: DriftTooShort\.drift\(x\) must return shape \(2,\); got shape \(1,\)$"),
    (ControlMatrixFlat, r"ControlMatrixFlat\.control_matrix\(x\) must return shape \(2, 1\); got shape \(2,\)$"),
    (ComplexTarget, r"ComplexTarget\.target\(x\) must return real floating-point values; got dtype complex"),
    (LogTarget, r"LogTarget\.target\(x\) is not finite at x = \["),
    (PythonBranch, r"PythonBranch\.target\(x\) fails under jax\.jit / vmap on one state: TracerBoolConversionError"),
    (WideSamples, r"WideSamples\.control_samples\(num, seed\) must return an \(n, 1\) array with n >= 1; got shape"),
])
def test_bad_methods_are_named_in_one_line(cls, match):
    with pytest.raises(SystemCheckError, match=match) as info:
        _check(cls)
    assert "\n" not in str(info.value)


@dataclasses.dataclass(frozen=True)
class Disturbed(Cart):
    disturbance_dim: ClassVar[int] = 1
    disturbance_bounds: tuple = ((-0.1,), (0.1,))

    def disturbance_matrix(self, x):
        return jnp.ones((2,), x.dtype)  # not (state_dim, disturbance_dim)


def test_a_disturbance_matrix_of_the_wrong_shape_is_named():
    with pytest.raises(SystemCheckError, match=r"Disturbed\.disturbance_matrix\(x\) must return shape \(2, 1\)"):
        _check(Disturbed)


class PlainDynamicsTooLong(PlainCart):
    def control_samples(self, num, seed=0):
        return np.linspace(-1, 1, num)[:, None]

    def dynamics(self, x, u, d):
        return jnp.stack([x[1], u[0], 0.0])


def test_a_plain_system_names_what_it_lacks():
    with pytest.raises(SystemCheckError, match=r"^plain_cart: PlainCart\.control_samples\(num, seed\) is not defined"):
        _check(PlainCart)
    with pytest.raises(SystemCheckError, match=r"PlainDynamicsTooLong\.dynamics\(x, u, d\) must return shape \(2,\)"):
        _check(PlainDynamicsTooLong)

    @dataclasses.dataclass(frozen=True)
    class NoPhysics(rj.System):
        mode: str = "avoid"
        t_max: float = 1.0
        state_test_range: ClassVar[tuple] = ((-1.0, 1.0),)

        def target(self, x):
            return x[0]

    with pytest.raises(TypeError, match=r"NoPhysics does not define dynamics, hamiltonian, optimal_control: .*"
                                        r"ControlAffineSystem"):
        NoPhysics()

    @dataclasses.dataclass(frozen=True)
    class NoDrift(rj.ControlAffineSystem):
        mode: str = "avoid"
        t_max: float = 1.0
        state_test_range: ClassVar[tuple] = ((-1.0, 1.0),)

        def target(self, x):
            return x[0]

    with pytest.raises(TypeError, match="NoDrift does not define control_matrix, drift"):
        NoDrift()


def test_missing_bounds_fields_and_bad_declarations_are_named():
    @dataclasses.dataclass(frozen=True)
    class Unbounded(Cart):
        control_bounds = None

    with pytest.raises(TypeError, match=r"Unbounded must define control_bounds = \(\(lo,\) \* 1, \(hi,\) \* 1\)"):
        Unbounded()

    @dataclasses.dataclass(frozen=True)
    class NoHorizon(rj.ControlAffineSystem):
        mode: str = "avoid"
        state_dim: ClassVar[int] = 1
        state_test_range: ClassVar[tuple] = ((-1.0, 1.0),)

        def drift(self, x):
            return x

        def control_matrix(self, x):
            return jnp.zeros((1, 0), x.dtype)

        def target(self, x):
            return x[0]

    with pytest.raises(TypeError, match=r"NoHorizon must declare the dataclass field t_max \(e\.g\. mode: str"):
        NoHorizon()

    class ShortBox(Cart):
        state_test_range = ((-1.0, 1.0),)

    with pytest.raises(SystemCheckError, match=r"ShortBox\.state_test_range must be \(\(lo, hi\),\) \* state_dim"):
        _check(ShortBox)


def test_the_mode_error_names_modes():
    with pytest.raises(ValueError, match=r"cart supports mode in Cart\.modes = \('avoid',\) \(the ClassVar listing"):
        Cart(mode="reach")
