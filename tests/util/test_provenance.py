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


def test_the_source_revision_is_the_checkouts_commit_and_none_outside_a_checkout(tmp_path, monkeypatch):
    import shutil
    import subprocess
    from pathlib import Path

    from reachjax.util import provenance

    root = Path(provenance.__file__).resolve().parents[2]
    revision = machine()["revision"]
    if (root / ".git").exists():  # a clone (CI, a developer's checkout)
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
        assert revision is not None and revision["commit"] == head and len(head) == 40
        assert isinstance(revision["dirty"], bool)
    else:  # a copied working tree without its git folder
        assert revision is None
    # a copy of the source outside any checkout (as an installed wheel) records no revision
    copy = tmp_path / "src" / "reachjax" / "util"
    copy.mkdir(parents=True)
    shutil.copy(provenance.__file__, copy / "provenance.py")
    monkeypatch.setattr(provenance, "__file__", str(copy / "provenance.py"))
    provenance.source_revision.cache_clear()
    try:
        assert provenance.source_revision() is None
    finally:
        provenance.source_revision.cache_clear()
