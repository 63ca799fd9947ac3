"""``reachjax.util.provenance``: what a result records about the machine and the policy."""

import jax

import reachjax as rj
from reachjax.util.provenance import cpu_model, machine, provenance_of


def test_machine_names_the_cpu_backend_devices_and_versions():
    info = machine()
    assert info["cpu"] == cpu_model() and isinstance(info["cpu"], str) and info["cpu"]
    assert info["backend"] == jax.default_backend() and info["devices"] == len(jax.devices()) >= 1
    assert info["processes"] == jax.process_count() and isinstance(info["x64"], bool)
    assert "jax" in info["versions"]


def test_provenance_adds_the_policys_fingerprint():
    system = rj.make_system("dubins3d")
    first = rj.ValueFunction(system, lambda t, x: x[0], takes_params=False)
    other = rj.ValueFunction(system, lambda t, x: x[1], takes_params=False)
    record = provenance_of(first)
    assert record["policy_fingerprint"] == first.fingerprint() != provenance_of(other)["policy_fingerprint"]
    assert {k: v for k, v in record.items() if k != "policy_fingerprint"} == machine()
