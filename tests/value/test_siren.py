"""SIREN: initialisation, fast sine/cosine, shared value-and-gradient pass."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.systems import SYSTEMS, make_system
from reachjax.value.base import ValueModel
from reachjax.value.siren import Siren, fast_sin, init_siren, sincos, siren_shape


def test_sincos_accuracy_over_activation_range():
    x = jnp.concatenate([jnp.linspace(-6000, 6000, 200_001, dtype=jnp.float32),
                         jnp.asarray([0.0, np.pi / 2, -np.pi, 1e-30], jnp.float32)])
    s, c = sincos(x)
    xd = np.asarray(x, np.float64)
    assert np.max(np.abs(np.asarray(s) - np.sin(xd))) < 3e-7
    assert np.max(np.abs(np.asarray(c) - np.cos(xd))) < 3e-7
    np.testing.assert_allclose(jax.vmap(jax.grad(fast_sin))(x[:1000]), np.cos(xd[:1000]), atol=3e-7)


def test_deepreach_initialisation_bounds():
    params = init_siren(jax.random.PRNGKey(0), in_features=4, hidden_features=256)
    layers = params["params"]
    assert siren_shape(params) == (4, 256, 3)
    k0 = np.asarray(layers["dense_0"]["kernel"])
    assert k0.shape == (4, 256) and np.abs(k0).max() <= 1 / 4
    assert np.abs(k0).max() > 0.9 / 4  # uses the full first-layer range
    for i in range(1, 5):
        k = np.asarray(layers[f"dense_{i}"]["kernel"])
        limit = np.sqrt(6 / k.shape[0]) / 30
        assert np.abs(k).max() <= limit and np.abs(k).max() > 0.9 * limit
        b = np.asarray(layers[f"dense_{i}"]["bias"])
        assert np.abs(b).max() <= 1 / np.sqrt(k.shape[0])
    assert layers["dense_4"]["kernel"].shape == (256, 1)


def test_siren_matches_plain_numpy_forward():
    params = init_siren(jax.random.PRNGKey(1), in_features=3, hidden_features=32, num_hidden_layers=2)
    x = np.random.default_rng(0).uniform(-1, 1, (5, 3)).astype(np.float32)
    a = x.astype(np.float64)
    layers = params["params"]
    for i in range(4):
        a = a @ np.asarray(layers[f"dense_{i}"]["kernel"], np.float64) + np.asarray(layers[f"dense_{i}"]["bias"])
        if i < 3:
            a = np.sin(30 * a)
    out = Siren(32, 2).apply(params, jnp.asarray(x))
    np.testing.assert_allclose(out, a, atol=2e-5)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SYSTEMS))
@pytest.mark.parametrize("boundary", ["soft", "exact"])
def test_shared_pass_gradient_equals_autodiff(name, boundary):
    system = make_system(name)
    model = ValueModel(system, hidden_features=32, num_hidden_layers=2, boundary=boundary)
    params = model.init(jax.random.PRNGKey(2))
    xs = system.sample_test_box(jax.random.PRNGKey(3), 16)
    t = jnp.float32(0.6)
    v, g = jax.jit(jax.vmap(lambda value, x: value.value_and_grad(t, x), in_axes=(None, 0)))(model.bind(params), xs)
    v_ref, g_ref = jax.vmap(jax.value_and_grad(model.raw_value, argnums=2), in_axes=(None, None, 0))(params, t, xs)
    np.testing.assert_allclose(v, v_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(g, g_ref, rtol=1e-4, atol=1e-4 * float(np.abs(g_ref).max()))


def test_value_conventions():
    """docs/method.md §1: input (t, (x - mean) / var), V = o * var / normto + mean (+ b(x) for diff models)."""
    system = make_system("rocket_landing")
    model = ValueModel(system, hidden_features=8, num_hidden_layers=1)
    x = jnp.array([15.0, 45.0, 0.5, 20.0, -40.0, 2.0])
    inp = model.network_input(0.3, x)
    np.testing.assert_allclose(inp, [0.3, 0.1, -0.5, 0.5 / (1.2 * np.pi), 0.1, -0.2, 0.2, 0.0], rtol=1e-6)
    np.testing.assert_allclose(model.value_from_output(0.3, x, 0.01), 0.01 / 0.02 + system.target(x), rtol=1e-6)
    exact = ValueModel(system, hidden_features=8, num_hidden_layers=1, boundary="exact")
    params = exact.init(jax.random.PRNGKey(0))
    np.testing.assert_allclose(exact.bind(params).value(0.0, x), system.target(x), rtol=1e-6)
    dub = ValueModel(make_system("dubins3d"), hidden_features=8, num_hidden_layers=1)
    np.testing.assert_allclose(dub.value_from_output(1.0, jnp.zeros(3), 0.01), 0.01 * 0.5 / 0.02 + 0.25)
    with pytest.raises(ValueError, match="boundary must be one of"):
        ValueModel(system, boundary="hard")


