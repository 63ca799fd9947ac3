"""Cached rollout flags are keyed on everything that decides them: the value function's code
and the system's class, fields and class data. A change recomputes; the result equals a fresh run."""

import dataclasses
from typing import ClassVar

import jax.numpy as jnp
import pytest

import reachjax as rj
from reachjax.systems import system_identity
from reachjax.util.fingerprint import UnfingerprintableError
from tests.toys import Drifting

SETTINGS = rj.VerifySettings(n=64, epsilon=0.3, beta=0.05, volume_samples=2048, iterative_rounds=0,
                             sample_size_fractions=(1.0,))
ROLL = rj.RolloutSettings(dt=0.05, chunk_size=64)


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


# Every part of the code a policy reaches is in its key (docs/method.md §4).


def _scale(factor, t, x):
    return factor * x[0]


def test_the_second_of_two_partials_is_in_the_code_fingerprint():
    from functools import partial

    from reachjax.util.fingerprint import code_fingerprint

    def pair(second):
        first, other = partial(_scale, 1.0), partial(_scale, second)
        return lambda t, x: first(t, x) + other(t, x)

    assert code_fingerprint(pair(1.0)) != code_fingerprint(pair(-1.0))
    assert code_fingerprint((partial(_scale, 1.0), partial(_scale, 2.0))) != code_fingerprint(
        (partial(_scale, 1.0), partial(_scale, 3.0)))


def test_the_instance_behind_the_second_bound_method_and_kwonly_defaults_are_in_the_fingerprint():
    from reachjax.util.fingerprint import code_fingerprint

    @dataclasses.dataclass(frozen=True)
    class Gain:
        k: float

        def apply(self, x):
            return self.k * x

    def bound(second):
        return (Gain(1.0).apply, Gain(second).apply)

    assert code_fingerprint(bound(2.0)) != code_fingerprint(bound(5.0))

    def kwonly(second):
        def fn(t, x, *, a=1.0, b=second):
            return a * b * x
        return fn

    assert code_fingerprint(kwonly(2.0)) != code_fingerprint(kwonly(3.0))


def _write_module(path, name, text):
    import importlib
    import sys

    (path / f"{name}.py").write_text(text)
    sys.modules.pop(name, None)
    importlib.invalidate_caches()
    return importlib.import_module(name)


def test_code_reached_through_a_user_module_attribute_is_in_the_fingerprint(tmp_path, monkeypatch):
    from reachjax.util.fingerprint import code_fingerprint

    monkeypatch.syspath_prepend(str(tmp_path))
    cfg = _write_module(tmp_path, "rj_user_cfg_a", "DIRECTION = 1.0\n")

    def fn(t, x):
        return cfg.DIRECTION * x[0]

    before = code_fingerprint(fn)
    cfg.DIRECTION = -1.0  # set at run time, the file unchanged
    assert code_fingerprint(fn) != before
    cfg.DIRECTION = 1.0
    assert code_fingerprint(fn) == before
    cfg = _write_module(tmp_path, "rj_user_cfg_a", "DIRECTION = 1.0  # edited\n")
    assert code_fingerprint(fn) != before
    helpers = _write_module(tmp_path, "rj_user_helpers_a", "def direction():\n    return 1.0\n")

    def gn(t, x):
        return helpers.direction() * x[0]

    before = code_fingerprint(gn)
    helpers = _write_module(tmp_path, "rj_user_helpers_a", "def direction():\n    return -1.0\n")
    assert code_fingerprint(gn) != before


def test_an_array_or_list_class_attribute_is_in_the_system_identity():
    import numpy as np

    @dataclasses.dataclass(frozen=True)
    class Geared(Drifting):
        gain: ClassVar = np.array([2.0])
        offsets: ClassVar = [0.0, 1.0]

    @dataclasses.dataclass(frozen=True)
    class Regeared(Drifting):
        gain: ClassVar = np.array([4.0])
        offsets: ClassVar = [0.0, 1.0]

    @dataclasses.dataclass(frozen=True)
    class Reoffset(Drifting):
        gain: ClassVar = np.array([2.0])
        offsets: ClassVar = [0.0, 2.0]

    ids = [system_identity(cls())["class_data"] for cls in (Geared, Regeared, Reoffset)]
    assert ids[0] != ids[1] and ids[0] != ids[2]


@pytest.mark.slow
def test_the_fingerprint_does_not_depend_on_what_the_process_imported(tmp_path):
    import subprocess
    import sys

    # what results.json records (provenance_of, in a process that imported the CLI) equals the
    # API's fingerprint in a plain process and in this one
    script = ("import sys\nif sys.argv[1] == 'cli':\n    import reachjax.cli\nimport reachjax as rj\n"
              "from reachjax.util.provenance import provenance_of\nv = rj.pretrained('dubins3d_poor_avoid')\n"
              "print(provenance_of(v)['policy_fingerprint'] if sys.argv[1] == 'cli' else v.fingerprint())\n")
    runs = {subprocess.run([sys.executable, "-c", script, arg], capture_output=True, text=True, check=True,
                           env=_env()).stdout for arg in ("plain", "cli")}
    here = rj.pretrained("dubins3d_poor_avoid").fingerprint()
    assert runs == {here + "\n"}
    # and the results.json a verify writes records that fingerprint
    from reachjax.cli import main

    out = tmp_path / "v"
    assert main(["verify", "--checkpoint", "pretrained:dubins3d_poor_avoid", "--n", "10", "--epsilon", "0.3",
                 "--beta", "0.1", "--volume-samples", "256", "--iterative-rounds", "0", "--dt", "0.05",
                 "--out", str(out), "--no-progress"]) == 0
    assert rj.load_verification(out).provenance["policy_fingerprint"] == here


def _env():
    import os
    import pathlib

    root = str(pathlib.Path(__file__).resolve().parents[2])
    return {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _direction_value(system, direction):
    """A policy whose sign lives in a second partial: +1 pushes states away from the target."""
    from functools import partial

    base, sign = partial(_scale, 1.0), partial(_scale, direction)
    return rj.ValueFunction(system, lambda t, x: base(t, x) * 0.0 + sign(t, jnp.array([1.0, 0.0])) * (x[0] + 0.6)
                            - 0.2, takes_params=False, name="direction")


@pytest.mark.slow
def test_end_to_end_the_second_partial_edited_reruns_into_the_same_cache_equal_to_fresh(tmp_path):
    system = Drifting()
    out = _verify(_direction_value(system, 1.0), tmp_path / "cache")
    inward = _direction_value(system, -1.0)
    cached = _verify(inward, tmp_path / "cache")
    fresh = _verify(inward, tmp_path / "fresh")
    assert _same(cached, fresh) and cached.learned_set.k == fresh.learned_set.k
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 2 and out.to_json() != cached.to_json()


@pytest.mark.slow
def test_end_to_end_an_edited_user_module_reruns_into_the_same_cache_equal_to_fresh(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    _write_module(tmp_path, "rj_user_cfg_b", "OFFSET = 0.0\n")

    def value():
        import rj_user_cfg_b as cfg

        return rj.ValueFunction(Drifting(), lambda t, x: jnp.sqrt(jnp.sum(jnp.square(x - jnp.array([-0.6, 0.0])))
                                + 1e-12) - 0.2 - cfg.OFFSET, takes_params=False, name="distance")

    first = _verify(value(), tmp_path / "cache")
    _write_module(tmp_path, "rj_user_cfg_b", "OFFSET = 0.5\n")
    cached = _verify(value(), tmp_path / "cache")
    fresh = _verify(value(), tmp_path / "fresh")
    assert _same(cached, fresh) and len(list((tmp_path / "cache").glob("*.npz"))) == 2
    assert first.to_json()["provenance"]["policy_fingerprint"] != cached.to_json()["provenance"]["policy_fingerprint"]


@pytest.mark.slow
def test_end_to_end_an_edited_array_class_attribute_reruns_into_the_same_cache_equal_to_fresh(tmp_path):
    import numpy as np

    def gusty(speed):
        @dataclasses.dataclass(frozen=True)
        class Gusty(Drifting):  # one class name and code, only the array class attribute differs
            gust: ClassVar = np.array([speed])

            def drift(self, x):
                return jnp.array([-self.gust[0], 0.0], x.dtype)

        return Gusty()

    calm, windy = gusty(0.0), gusty(1.5)
    assert system_identity(calm)["class"] == system_identity(windy)["class"]
    first = _verify(_value(calm, 0.0), tmp_path / "cache")
    cached = _verify(_value(windy, 0.0), tmp_path / "cache")
    fresh = _verify(_value(windy, 0.0), tmp_path / "fresh")
    assert _same(cached, fresh) and cached.learned_set.k > first.learned_set.k
