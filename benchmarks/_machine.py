"""Machine facts every benchmark records beside its numbers."""

from __future__ import annotations

import os
import platform
import sys

import jax


def machine_facts(load_before: tuple[float, float, float] | None = None) -> dict:
    """Platform, processor, cores, jax and its device, Python; with ``load_before`` also the
    load averages before the run and now."""
    facts = {"platform": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
             "jax": jax.__version__, "device": str(jax.devices()[0]), "python": sys.version.split()[0]}
    if load_before is not None:
        facts.update(loadavg_before=load_before, loadavg_after=os.getloadavg())
    return facts
