"""Where and with what a result was computed: recorded with every verification and study.

Sampling, rollouts and the certificates of a fixed network are bitwise reproducible across
machines with the same package versions (XLA CPU rows are independent of the batch); training,
the outlier-adjusted refit and the gradient falsifier are not (float rounding of gradient
sums differs between CPU back ends), so a result records the machine it came from.
"""

from __future__ import annotations

import platform
import shlex
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

__all__ = ["command_line", "cpu_model", "machine", "provenance_of", "source_revision"]


def command_line(module: str, argv: list[str] | None) -> str:
    """``python -m <module> <arguments>``: what ran, for a summary or report; ``argv`` None means
    the process's own arguments (``sys.argv[1:]``), as ``argparse`` reads them."""
    return shlex.join(["python", "-m", module, *(sys.argv[1:] if argv is None else argv)])


@lru_cache(maxsize=1)
def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else ``platform.processor()``)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


@lru_cache(maxsize=1)
def source_revision() -> dict | None:
    """The git commit of the reachjax source that runs (``{"commit": sha, "dirty": bool}``, dirty
    meaning tracked files differ from it), or None outside a git checkout (an installed wheel: its
    version is in ``versions``) or without ``git``."""
    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():
        return None
    try:
        def git(*args: str) -> str:
            return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True,
                                  timeout=20, check=True).stdout.strip()

        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "dirty": dirty}


def machine() -> dict:
    """CPU model, XLA backend, device kinds and counts, jax/jaxlib versions, the x64 flag, the
    package versions (``io.package_versions``) and the source's git revision (``source_revision``)."""
    import jax

    from reachjax.util.fingerprint import package_versions

    devices = jax.devices()
    return {"cpu": cpu_model(), "backend": jax.default_backend(),
            "devices": len(devices), "device_kind": devices[0].device_kind if devices else None,
            "processes": jax.process_count(), "x64": bool(jax.config.read("jax_enable_x64")),
            "versions": package_versions(), "revision": source_revision()}


def provenance_of(policy) -> dict:
    """``machine()`` plus the fingerprint of the value function whose policy was rolled out."""
    return {**machine(), "policy_fingerprint": policy.fingerprint()}
