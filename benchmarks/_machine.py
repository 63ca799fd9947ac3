"""Machine facts every benchmark records beside its numbers."""

from __future__ import annotations

import os
import platform
import sys

import jax

from reachjax.util.provenance import command_line, cpu_model

__all__ = ["command_line", "cpu_model", "machine_facts", "write_report"]


def machine_facts(load_before: tuple[float, float, float] | None = None) -> dict:
    """Platform, processor (and its model name), cores, jax and its device, Python; with ``load_before`` also the
    load averages before the run and now."""
    facts = {"platform": platform.platform(), "processor": platform.processor(), "cpu_model": cpu_model(),
             "cpu_count": os.cpu_count(),
             "jax": jax.__version__, "device": str(jax.devices()[0]), "python": sys.version.split()[0]}
    if load_before is not None:
        facts.update(loadavg_before=load_before, loadavg_after=os.getloadavg())
    return facts


def write_report(out, report: dict, *, started: float | None = None,
                 load_before: tuple[float, float, float] | None = None) -> dict:
    """Add the machine facts (and ``seconds`` since ``started``, a ``time.time()``) to ``report``,
    write it to ``out`` atomically and say so; returns ``report``."""
    import time

    from reachjax.util.files import atomic_write_json

    report["machine"] = machine_facts(load_before)
    if started is not None:
        report["seconds"] = round(time.time() - started, 1)
    atomic_write_json(out, report)
    print(f"wrote {out}")
    return report
