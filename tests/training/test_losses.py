"""Tests for reachjax.training.losses: residuals, derivatives, boundary loss and weight, fast sine."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.systems import SYSTEMS, make_system
from reachjax.training import losses
from reachjax.value.base import ValueFunction, ValueModel
from tests.toys import Line1D


def as_value(system, fn):
    """A callable ``fn(t, x)`` as an ``rj.Value`` of ``system``."""
    return ValueFunction(system, fn, takes_params=False)


def exact_value(system: Line1D):
    c, r, w = system.speed, system.radius, system.wall

    def value(t, x):
        v = jnp.maximum(jnp.abs(x[0]) - c * t, 0.0) - r
        return jnp.maximum(v, x[0] - w) if system.mode == "reach_avoid" else v

    return as_value(system, value)


def away_from_kinks(system: Line1D, t, x, margin=0.05):
    c, r, w = system.speed, system.radius, system.wall
    x = x[:, 0]
    ok = (np.abs(np.abs(x) - c * t) > margin) & (np.abs(x) > margin)
    if system.mode == "reach_avoid":
        ok &= np.abs(np.maximum(np.abs(x) - c * t, 0.0) - r - (x - w)) > margin
    return ok


def random_batch(n=400, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.uniform(0.05, 1.0, n).astype(np.float32), rng.uniform(-3.0, 3.0, (n, 1)).astype(np.float32))


@pytest.mark.parametrize("mode", ["avoid", "reach", "reach_avoid"])
@pytest.mark.parametrize("deriv", ["reverse", "forward"])
def test_residual_vanishes_on_exact_value(mode, deriv):
    system = Line1D(mode=mode)
    t, x = random_batch()
    ok = away_from_kinks(system, t, x)
    assert ok.sum() > 300
    residuals = jax.jit(lambda t, x: losses.pde_residuals(system, exact_value(system), t, x, mode=deriv))
    r = np.asarray(residuals(t, x))
    np.testing.assert_allclose(r[ok], 0.0, atol=1e-5)
    assert np.sum(np.abs(r[ok])) < 1e-3  # what pde_loss sums
    np.testing.assert_allclose(float(losses.pde_loss(system, exact_value(system), t[:5], x[:5])),
                               np.sum(np.abs(r[:5])), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("mode", ["avoid", "reach", "reach_avoid"])
def test_residual_detects_wrong_values(mode):
    """The boundary function alone (V = l, no propagation) violates the VI for t > 0."""
    system = Line1D(mode=mode)
    t, x = random_batch()
    wrong = as_value(system, lambda ti, xi: system.boundary_value(xi))
    flipped = as_value(system, lambda ti, xi: exact_value(system).value(-ti, xi))  # V increasing with time-to-go
    for value in (wrong, flipped):
        r = np.abs(np.asarray(jax.jit(functools.partial(losses.pde_residuals, system, value))(t, x)))
        assert np.mean(r > 0.5) > 0.3


def test_pointwise_residual_formula():
    """One point by hand: reach-avoid residual = min(max(V_t - H, V - l), V + g)."""
    system = Line1D(mode="reach_avoid", speed=0.5)
    v = as_value(system, lambda t, x: 2.0 * t + 3.0 * x[0] - 1.0)  # V_t = 2, p = 3, H = -1.5
    t, x = 0.5, jnp.array([0.2])
    val = 2.0 * 0.5 + 0.6 - 1.0
    expected = min(max(2.0 + 1.5, val - (0.2 - 0.25)), val + (2.0 - 0.2))
    for mode in ("reverse", "forward"):
        got = losses.pointwise_residual(system, v, t, x, mode=mode)
        np.testing.assert_allclose(float(got), expected, rtol=1e-6)
    avoid = Line1D(mode="avoid", speed=0.5)
    np.testing.assert_allclose(float(losses.pointwise_residual(avoid, v, t, x)), max(3.5, val + 0.05), rtol=1e-6)


@pytest.mark.slow
def test_neural_value_and_function_give_the_same_losses():
    system = Line1D(mode="reach_avoid")
    model = ValueModel(system, 32, 2)
    params = model.init(jax.random.PRNGKey(3))
    t, x = (jnp.asarray(a) for a in random_batch(64, seed=1))
    t = t.at[:8].set(0.0)
    as_callable = as_value(system, lambda ti, xi: model.raw_value(params, ti, xi))

    @jax.jit
    def both(t, x):
        return [(losses.pde_residuals(system, v, t, x), losses.boundary_loss(system, v, t, x))
                for v in (model.bind(params), as_callable)]

    (r_pair, bc_pair), (r_fn, bc_fn) = both(t, x)
    np.testing.assert_allclose(r_pair, r_fn, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(bc_pair, bc_fn, rtol=1e-5)
    assert float(bc_fn) > 0
    with pytest.raises(ValueError, match=r"rj\.Value"):
        losses.pde_loss(system, params, t, x)
    with pytest.raises(ValueError, match="bind"):
        losses.pde_loss(system, (model, params), t, x)
    with pytest.raises(ValueError, match="NeuralValue"):
        losses.batch_derivatives(as_callable, t, x, mode="fused")


MODES = ("fused", "forward", "reverse")


def _batch_for(system, n=12, seed=0):
    kx, kt = jax.random.split(jax.random.PRNGKey(seed))
    return jax.random.uniform(kt, (n,), maxval=system.t_max), system.sample_test_box(kx, n)


@pytest.mark.parametrize("name,boundary", [(name, "soft") for name in sorted(SYSTEMS)]
                         + [("dubins3d", "exact"), ("rocket_landing_nogo", "exact")])
@pytest.mark.slow
def test_derivatives_match_jax_grad_of_model_value(name, boundary):
    """Fused, forward and reverse input derivatives equal ``jax.grad`` of ``model.raw_value``."""
    system = make_system(name)
    model = ValueModel(system, 32, 2, boundary)
    params = model.init(jax.random.PRNGKey(1))
    t, x = _batch_for(system)

    @jax.jit
    def compute(params, t, x):
        ref_v = jax.vmap(model.raw_value, (None, 0, 0))(params, t, x)
        ref_t, ref_x = jax.vmap(jax.grad(model.raw_value, argnums=(1, 2)), (None, 0, 0))(params, t, x)
        return (ref_v, ref_t, ref_x), {m: losses.batch_derivatives(model.bind(params), t, x, mode=m) for m in MODES}

    (ref_v, ref_t, ref_x), ours = compute(params, t, x)
    for mode, d in ours.items():
        assert d.dvdx.shape == x.shape and d.dvdt.shape == t.shape and d.value.shape == t.shape
        for got, ref in ((d.value, ref_v), (d.dvdt, ref_t), (d.dvdx, ref_x)):
            scale = float(jnp.max(jnp.abs(ref))) + 1e-6
            np.testing.assert_allclose(np.asarray(got) / scale, np.asarray(ref) / scale, atol=2e-6, err_msg=mode)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["dubins3d", "rocket_landing_nogo"])
def test_parameter_gradients_match_autodiff(name):
    """The hand-written backward pass of the fused path equals autodiff through ``model.raw_value``."""
    system = make_system(name)
    model = ValueModel(system, 16, 2)
    params = model.init(jax.random.PRNGKey(2))
    t, x = _batch_for(system, n=16, seed=4)

    @jax.jit
    def compute(params):
        ref = jax.grad(lambda p: losses.pde_loss(system, ValueFunction(system, model.raw_value, p), t, x))(params)
        loss = lambda p, mode: losses.pde_loss(system, model.bind(p), t, x, mode=mode)
        return ref, {m: jax.grad(functools.partial(loss, mode=m))(params) for m in ("fused", "forward")}

    ref, ours = compute(params)
    for mode, got in ours.items():
        for g, r in zip(jax.tree.leaves(got), jax.tree.leaves(ref), strict=True):
            scale = float(jnp.max(jnp.abs(r))) + 1e-12
            np.testing.assert_allclose(np.asarray(g) / scale, np.asarray(r) / scale, atol=1e-5, err_msg=mode)


@pytest.mark.slow
def test_fused_gradient_wrt_inputs():
    """``siren_and_input_grad`` differentiates correctly with respect to its inputs too."""
    model = ValueModel(make_system("dubins3d"), 16, 1)
    params = model.init(jax.random.PRNGKey(0))
    inputs = jax.random.uniform(jax.random.PRNGKey(1), (5, 4), minval=-1, maxval=1)
    w = jax.random.normal(jax.random.PRNGKey(2), (5, 4))

    def fused(z):
        out, g = losses.siren_and_input_grad(params, z)
        return jnp.sum(out) + jnp.sum(w * g)

    def plain(z):
        out_fn = lambda zi: model.network.apply(params, zi)[0]
        return jnp.sum(jax.vmap(out_fn)(z)) + jnp.sum(w * jax.vmap(jax.grad(out_fn))(z))

    np.testing.assert_allclose(jax.jit(jax.grad(fused))(inputs), jax.jit(jax.grad(plain))(inputs), rtol=1e-4,
                               atol=1e-4)


def test_boundary_loss_counts_only_t_zero_rows():
    system = Line1D(mode="reach_avoid")
    value = as_value(system, lambda t, x: system.boundary_value(x) + 1.0 + t)  # |V - b| = 1 at t = 0
    t = jnp.array([0.0, 0.3, 0.0, 1.0, 0.0])
    x = jnp.array([[0.1], [2.5], [2.5], [-1.0], [-3.0]])
    assert float(losses.boundary_loss(system, value, t, x)) == pytest.approx(3.0)
    # b = max(l, -g) for reach-avoid: at x = 2.5, l = 2.25, -g = 0.5
    exact = as_value(system, lambda t, x: jnp.maximum(jnp.abs(x[0]) - 0.25, x[0] - 2.0))
    assert float(losses.boundary_loss(system, exact, t, x)) == pytest.approx(0.0, abs=1e-7)


def test_boundary_weight_update_formula():
    g_pde = {"a": jnp.array([1.0, -3.0]), "b": jnp.array([[2.0]])}  # mean |.| = 2
    g_bc = {"a": jnp.array([0.5, 0.5]), "b": jnp.array([[-0.5]])}  # mean |.| = 0.5
    w = losses.update_boundary_weight(jnp.float32(1.0), g_pde, g_bc, jnp.float32(5.0))
    assert float(w) == pytest.approx(0.9 * 1.0 + 0.1 * 2.0 / 0.5)
    w2 = losses.update_boundary_weight(w, g_pde, g_bc, jnp.float32(5.0))
    assert float(w2) == pytest.approx(0.9 * float(w) + 0.4)
    # no update when L_pde <= 0.01, nor when the boundary gradient vanishes
    assert losses.update_boundary_weight(jnp.float32(1.7), g_pde, g_bc, jnp.float32(0.01)) == np.float32(1.7)
    zero = jax.tree.map(jnp.zeros_like, g_bc)
    assert losses.update_boundary_weight(jnp.float32(1.7), g_pde, zero, jnp.float32(5.0)) == np.float32(1.7)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_exact_boundary_holds_by_construction(name):
    system = make_system(name)
    model = ValueModel(system, 32, 2, "exact")
    params = model.init(jax.random.PRNGKey(5))
    x = system.sample_test_box(jax.random.PRNGKey(6), 50)
    t0 = jnp.zeros(50)
    soft = ValueModel(system, 32, 2, "soft")

    @jax.jit
    def compute(params, x):
        v0 = jax.vmap(model.raw_value, (None, 0, 0))(params, t0, x)
        return (v0, jax.vmap(system.boundary_value)(x), losses.boundary_loss(system, model.bind(params), t0, x),
                losses.boundary_loss(system, soft.bind(params), t0, x))

    v0, b, bc_exact, bc_soft = compute(params, x)
    np.testing.assert_array_equal(np.asarray(v0), np.asarray(b))
    assert float(bc_exact) < 1e-5  # 0 up to XLA evaluating b(x) in two fusions (an ulp or so)
    assert float(bc_soft) > 0.0  # while a soft model generally misses it


@pytest.mark.slow
def test_chunked_fused_gradient_equals_the_whole_batch():
    """``pde_loss``'s chunked fused gradient (chunks plus a remainder) equals the unchunked one."""
    system = make_system("dubins3d")
    model = ValueModel(system, 16, 2)
    params = model.init(jax.random.PRNGKey(3))
    t, x = _batch_for(system, n=70, seed=5)
    if jax.default_backend() == "cpu":
        assert losses.fused_chunk_size(512) == 512 and losses.fused_chunk_size(128) == 1024

    @jax.jit
    def compute(params, t, x):
        def run(chunk):
            loss = lambda p, a, b: losses.pde_loss(system, model.bind(p), a, b, chunk_size=chunk)
            return (jax.value_and_grad(loss)(params, t, x),
                    jax.value_and_grad(loss, argnums=(0, 1, 2))(params, t, x), loss(params, t, x))
        return run(None), run(32)

    whole, chunked = compute(params, t, x)
    for got, ref in zip(jax.tree.leaves(chunked), jax.tree.leaves(whole), strict=True):
        scale = float(jnp.max(jnp.abs(ref))) + 1e-12
        np.testing.assert_allclose(np.asarray(got) / scale, np.asarray(ref) / scale, atol=1e-6)
