"""Cached rollout flags are keyed on everything that decides them: the value function's code
and the system's class, fields and class data. A change recomputes; the result equals a fresh run."""

import dataclasses
from typing import ClassVar

import jax.numpy as jnp
import pytest

import reachjax as rj
from reachjax.systems import system_identity
from reachjax.util.fingerprint import UnfingerprintableError

SETTINGS = rj.VerifySettings(n=64, epsilon=0.3, beta=0.05, volume_samples=2048, iterative_rounds=0,
                             sample_size_fractions=(1.0,))
ROLL = rj.RolloutSettings(dt=0.05, chunk_size=64)


@dataclasses.dataclass(frozen=True)
class Drifting(rj.ControlAffineSystem):
    """A point pushed by a wind of speed ``wind`` (a class attribute) towards the target disc."""

    mode: str = "avoid"
    t_max: float = 1.0
    name: ClassVar[str] = "drifting"
    state_dim: ClassVar[int] = 2
    control_dim: ClassVar[int] = 2
    state_test_range: ClassVar[tuple] = ((-1.0, 1.0), (-1.0, 1.0))
    control_bounds: ClassVar[tuple] = ((-0.2, -0.2), (0.2, 0.2))
    wind: ClassVar[float] = 0.0

    def drift(self, x):
        return jnp.array([-self.wind, 0.0], x.dtype)

    def control_matrix(self, x):
        return jnp.eye(2, dtype=x.dtype)

    def target(self, x):
        return jnp.sqrt(jnp.sum(jnp.square(x - jnp.array([-0.6, 0.0], x.dtype))) + 1e-12) - 0.2


def _value(system, offset):
    return rj.ValueFunction(system, lambda t, x: jnp.sqrt(jnp.sum(jnp.square(x - jnp.array([-0.6, 0.0]))) + 1e-12)
                            - 0.2 - offset, takes_params=False, name="distance")


def _verify(value, cache_dir):
    return rj.verify(value, SETTINGS, rollout_settings=ROLL, progress=False, cache_dir=cache_dir)


def _same(a, b):
    ja, jb = a.to_json(), b.to_json()
    for d in (ja, jb):
        d.pop("timings")
        d["provenance"].pop("policy_fingerprint")
    return ja == jb


def test_a_changed_class_attribute_recomputes_the_cached_flags(tmp_path):
    calm = Drifting()
    first = _verify(_value(calm, 0.0), tmp_path / "cache")

    @dataclasses.dataclass(frozen=True)
    class Windy(Drifting):
        wind: ClassVar[float] = 1.5  # the same fields, a different class attribute: other dynamics

    windy = Windy()
    assert system_identity(windy) != system_identity(calm)
    cached = _verify(_value(windy, 0.0), tmp_path / "cache")
    fresh = _verify(_value(windy, 0.0), tmp_path / "fresh")
    assert _same(cached, fresh) and cached.learned_set.k == fresh.learned_set.k
    assert cached.learned_set.k > first.learned_set.k  # the wind blows states into the target


def test_a_changed_value_function_body_recomputes_the_cached_flags(tmp_path):
    system = Drifting()
    _verify(_value(system, 0.0), tmp_path / "cache")
    changed = _value(system, 0.3)  # same name, other code (a closure constant): another policy
    assert changed.fingerprint() != _value(system, 0.0).fingerprint()
    cached = _verify(changed, tmp_path / "cache")
    fresh = _verify(changed, tmp_path / "fresh")
    assert _same(cached, fresh)
    blocks = list((tmp_path / "cache").glob("*.npz"))
    assert len(blocks) == 2  # one block per policy, none reused for the other


def test_a_function_whose_closure_cannot_be_hashed_needs_a_cache_key(tmp_path):
    class Table:  # an object whose content no hash covers (its repr is only an address)
        scale = 1.0

    table = Table()
    value = rj.ValueFunction(Drifting(), lambda t, x: table.scale * x[0], takes_params=False)
    with pytest.raises(UnfingerprintableError, match="cache_key"):
        _verify(value, tmp_path / "cache")
    keyed = dataclasses.replace(value, cache_key="x0 scaled v1")
    assert isinstance(keyed.fingerprint(), str)
    assert _verify(keyed, tmp_path / "cache").learned_set.n == SETTINGS.n  # cached under the given key
