"""``python -m reachjax --help``, ``certify`` and argument errors start without JAX."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import reachjax as rj
import reachjax.simulate.rollouts  # loaded, for the shadowing test
from reachjax import cli

REPO_ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("jax", "jaxlib", "flax", "optax", "diffrax", "orbax", "scipy.stats")

#: Each command line run in one fresh interpreter; afterwards no heavy module may be loaded.
COMMANDS = [
    ["--help"], ["--version"], ["certify", "--n", "1000", "--k", "3", "--beta", "1e-6"],
    ["certify", "--n", "ten", "--k", "3", "--beta", "1e-6"],
    ["verify", "--system", "unicycle", "--checkpoint", "x.pth", "--n", "10", "--epsilon", "0.1", "--beta", "0.1",
     "--out", "never"],
    ["rollout", "--system", "my.module:", "--checkpoint", "x.pth", "--states", "a.npz", "--out", "b.npz"],
    ["rollout", "--system", "dubins3d", "--checkpoint", "pretrained:nope", "--states", "a.npz", "--out", "b.npz"],
    ["train", "--system", "dubins3d"], ["pretrained"],
]
PROBE = f"""
import contextlib, io, json, sys
from reachjax.cli import main
runs = []
for argv in {COMMANDS!r}:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exit:
            code = exit.code
    runs.append([code, out.getvalue(), err.getvalue()])
heavy = sorted(m for m in sys.modules if m in {HEAVY!r} or m.split(".")[0] in {HEAVY!r})
print(json.dumps({{"runs": runs, "heavy": heavy}}))
"""


def _heavy(names) -> list[str]:
    return sorted(n for n in names if n in HEAVY or n.split(".")[0] in HEAVY)


def test_help_certify_and_argument_errors_import_no_jax():
    done = subprocess.run([sys.executable, "-c", PROBE], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert report["heavy"] == []
    (help_, version, certify, bad_n, bad_system, bad_path, bad_name, missing, listed) = report["runs"]
    assert help_[0] == 0 and "certify" in help_[1] and "pretrained" in help_[1]
    assert not (REPO_ROOT / "never").exists()
    assert version[0] == 0 and version[1].strip() == f"reachjax {rj.__version__}"
    assert certify[0] == 0 and json.loads(certify[1])["epsilon"] == float(rj.scenario_epsilon(3, 1000, 1e-6))
    assert bad_n[0] == 2 and bad_n[2].strip() == "error: --n must be an integer count; got 'ten'"
    assert bad_system[0] == 2 and bad_system[2].strip() == (
        "error: --system: unknown system 'unicycle'; shipped systems: air3d, dubins3d, dubins3d_wind, dubins_pair, "
        "multivehicle, rocket_landing, rocket_landing_nogo; or give your own System subclass as "
        "package.module:ClassName")
    assert bad_path[0] == 2 and bad_path[2].strip() == ("error: --system 'my.module:' is not an import path; "
                                                        "write package.module:ClassName")
    assert bad_name[0] == 2 and "unknown pretrained network 'nope'" in bad_name[2]
    assert missing[0] == 2 and "--out" in missing[2]
    assert listed[0] == 0 and [line.split("\t")[0] for line in listed[1].splitlines()] == list(rj.pretrained_names())


def test_python_dash_m_help_imports_no_jax():
    done = subprocess.run([sys.executable, "-X", "importtime", "-m", "reachjax", "--help"], cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and "usage: python -m reachjax" in done.stdout, done.stderr
    imported = [line.rsplit("|", 1)[-1].strip() for line in done.stderr.splitlines() if line.startswith("import time:")]
    assert "reachjax.cli" in imported and _heavy(imported) == []


def test_the_probe_would_see_jax():
    assert _heavy(["jax._src.core", "numpy", "orbax.checkpoint", "scipy.special"]) == ["jax._src.core",
                                                                                       "orbax.checkpoint"]


def test_command_line_choices_are_the_librarys():
    from reachjax.certificates.procedures import FINAL_CERTIFICATES
    from reachjax.grid.solve import ACCURACIES
    from reachjax.modes import Mode
    from reachjax.search.falsifier import FALSIFY_METHODS
    from reachjax.systems import ENTRY_POINT_GROUP, SHIPPED_SYSTEMS, SYSTEMS
    from reachjax.training.deepreach import TRAIN_PRESETS
    from reachjax.value.base import BOUNDARIES

    assert cli.SYSTEM_NAMES == SHIPPED_SYSTEMS == tuple(sorted(
        name for name, cls in SYSTEMS.items() if cls.__module__.startswith("reachjax.systems.")))
    assert cli.ENTRY_POINT_GROUP == ENTRY_POINT_GROUP and cli.MODES == tuple(m.value for m in Mode)
    assert (cli.FINAL_CERTIFICATES, cli.FALSIFY_METHODS, cli.TRAIN_PRESETS, cli.BOUNDARIES, cli.ACCURACIES) == (
        FINAL_CERTIFICATES, FALSIFY_METHODS, TRAIN_PRESETS, BOUNDARIES, ACCURACIES)


def test_every_public_name_resolves_lazily_and_star_imports():
    namespace: dict = {}
    exec("from reachjax import *", namespace)
    assert all(namespace[name] is getattr(rj, name) for name in rj.__all__)
    assert rj.value.__name__ == "reachjax.value"  # a sub-package by attribute


def test_no_sub_package_or_module_shadows_a_public_name():
    """Importing ``reachjax.x`` sets the attribute ``rj.x``: no sub-package or top-level module
    may share a name with a public function or class (``rj.rollout`` stays the function)."""
    children = {p.stem if p.suffix == ".py" else p.name for p in Path(rj.__file__).parent.iterdir()
                if (p.suffix == ".py" and p.stem != "__init__") or (p / "__init__.py").is_file()}
    assert {"simulate", "certificates", "value", "cli"} <= children
    assert not children & set(rj.__all__), sorted(children & set(rj.__all__))
    assert "reachjax.simulate.rollouts" in sys.modules  # loaded at the top of this file
    assert callable(rj.rollout) and rj.rollout.__module__ == "reachjax.simulate.rollouts"
