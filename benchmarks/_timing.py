"""Timing helpers the benchmarks share: interleaved rounds, calibrated blocks, spreads."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import jax


def timed(fn: Callable) -> tuple[float, float, object]:
    """``(wall seconds, process CPU seconds, output)`` of one call, waiting for JAX results."""
    w0, c0 = time.perf_counter(), time.process_time()
    out = jax.block_until_ready(fn())
    return time.perf_counter() - w0, time.process_time() - c0, out


def warm_timed(fn: Callable) -> tuple[float, float, object]:
    """``timed`` after one untimed call, so that compilation and first-call caches are excluded."""
    jax.block_until_ready(fn())
    return timed(fn)


def spread(values) -> dict:
    """Median, min, max and every value (6 significant digits)."""
    return {"median": statistics.median(values), "min": min(values), "max": max(values),
            "all": [float(f"{v:.6g}") for v in values]}


def interleave(fns: dict, rounds: int, settle_s: float = 0.0) -> tuple[dict, dict, dict]:
    """``rounds`` rounds of every candidate in turn (a shared machine's load hits all alike):
    per-candidate lists of wall and CPU seconds, and each candidate's last output. ``settle_s``
    sleeps before each call (lets another library's idle worker threads go to sleep)."""
    wall = {name: [] for name in fns}
    cpu = {name: [] for name in fns}
    last = {}
    for _ in range(rounds):
        for name, fn in fns.items():
            if settle_s:
                time.sleep(settle_s)
            w, c, last[name] = timed(fn)
            wall[name].append(w)
            cpu[name].append(c)
    return wall, cpu, last


def calibrated_blocks(fns: dict, block_s: float, probes: int = 3) -> tuple[dict, dict]:
    """Each candidate repeated in a block lasting about ``block_s`` (calibrated on ``probes``
    calls after a warm-up): ``(blocks, calls per block)``."""
    calls = {}
    for name, fn in fns.items():
        jax.block_until_ready(fn())  # compile / warm up
        calls[name] = max(1, round(block_s / max(min(timed(fn)[0] for _ in range(probes)), 1e-6)))

    def block(fn, count):
        def run():
            out = None
            for _ in range(count):
                out = fn()
            return out
        return run

    return {name: block(fn, calls[name]) for name, fn in fns.items()}, calls
