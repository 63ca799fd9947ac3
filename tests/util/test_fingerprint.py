"""``reachjax.util.fingerprint``: a value function with mixed parameters serialises and fingerprints."""

from __future__ import annotations

import json

import jax.numpy as jnp

from reachjax.systems import make_system

DUBINS_AVOID = make_system("dubins3d", "avoid")


def test_a_value_function_with_mixed_params_serialises(tmp_path):
    from reachjax.certificates.files import save_verification
    from reachjax.util.files import to_json
    from reachjax.value.base import ValueFunction
    from reachjax.verification import VerifySettings, verify

    def fn(p, t, x):
        return jnp.linalg.norm(x[:2]) * p["w"][0] - p["g"] * 0.3

    value = ValueFunction(DUBINS_AVOID, fn, params={"w": jnp.array([1.0]), "g": 1.0})
    other = ValueFunction(DUBINS_AVOID, fn, params={"w": jnp.array([2.0]), "g": 1.0})
    assert value.fingerprint() != other.fingerprint()
    assert to_json({"a": jnp.array([1.0, 2.0])}) == {"a": [1.0, 2.0]}
    result = verify(value, VerifySettings(n=20, epsilon=0.2, beta=0.1, volume_samples=1000, iterative_rounds=0),
                    progress=False)
    path = save_verification(result, tmp_path / "out")
    assert json.loads(path.read_text())["provenance"]["policy_fingerprint"] == value.fingerprint()
