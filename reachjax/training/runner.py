"""One host loop for every optimisation: resume from orbax, config check, divergence, metrics.

An objective supplies a pure jitted step ``step(state) -> (state, metrics)``: ``state`` is a
pytree holding the step counter ``step`` and a PRNG ``key``, and the step draws its own
minibatch from ``fold_in(key, step)``, so a run restarted from a checkpoint continues
exactly as an uninterrupted one. ``run_steps`` owns everything around it:

- the run directory: ``config.json`` (refused if another run's), ``metrics.jsonl`` (one
  JSON object a line; lines past the resume point dropped) and orbax ``checkpoints/``;
- divergence: every step's metrics are checked (one step behind, so the host never waits
  for the device), and the first non-finite one raises ``TrainingDiverged`` naming the step;
  checkpoints never hold such a state;
- an optional ``evaluate(state, metrics) -> (state, record)`` hook at every checkpoint
  (model selection on a validation split), whose record joins that step's log line;
- a tqdm progress bar.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax

from reachjax.training.checkpoints import CheckpointStore, RunDirectoryError, check_run_dir
from reachjax.util.files import atomic_write_bytes, atomic_write_json, directory_lock
from reachjax.util.safe_load import read_jsonl

__all__ = ["LoopSettings", "TrainingDiverged", "run_steps"]


class TrainingDiverged(FloatingPointError):
    """A step produced a non-finite loss or gradient; ``step`` is its index."""

    def __init__(self, message: str, step: int):
        super().__init__(message)
        self.step = step


@dataclasses.dataclass(frozen=True)
class LoopSettings:
    """How often the loop saves and logs.

    Attributes:
        num_steps: total steps of the run.
        checkpoint_every: steps between checkpoints (and ``evaluate`` calls); the last
            step is always saved.
        log_every: steps between ``metrics.jsonl`` lines (every step is checked).
        keep_checkpoints: newest checkpoints kept.
    """

    num_steps: int
    checkpoint_every: int
    log_every: int
    keep_checkpoints: int = 3


def _host_metrics(metrics) -> dict:
    m = jax.device_get(metrics)
    return {k: (int(v) if k == "step" else float(v)) for k, v in m.items()}


def run_steps(step_fn: Callable, state, out_dir, *, config: dict, loop: LoopSettings, resume: bool,
              resumable=(), kind: str = "run", evaluate: Callable | None = None,
              progress: bool = False, desc: str = "steps", max_steps: int | None = None,
              annotate: Callable[[dict], dict] | None = None) -> tuple[Any, dict | None]:
    """Run ``step_fn`` from ``state`` (or the latest checkpoint) to ``loop.num_steps``.

    Args:
        step_fn: jitted ``step(state) -> (state, metrics)``; ``metrics`` a dict of scalars
            with an integer ``"step"`` (the name used in logs and errors).
        state: the initial state (its structure, shapes and dtypes restore checkpoints).
        out_dir: run directory.
        config: what defines the run (``checkpoints.run_config``); refused if the directory
            holds another (``RunDirectoryError``), ``resumable`` settings excepted.
        loop: step count and save / log cadence.
        resume: continue from the latest checkpoint (refused with checkpoints otherwise).

    Other arguments:
        kind: what the run is called in errors (``"run"``, ``"refit"``).
        evaluate: ``(state, metrics) -> (state, record)`` called at every checkpoint.
        progress: tqdm bar; ``desc`` its label.
        max_steps: stop after this many steps of this call, without a final checkpoint
            (as if killed; for tests).
        annotate: extra fields for a log line, from its metrics.

    Returns ``(state, last_metrics)``; every log line also carries ``steps_done`` and
    ``elapsed_s``.
    """
    out = Path(out_dir)
    with directory_lock(out):
        return _run_locked(step_fn, state, out, config=config, loop=loop, resume=resume, resumable=resumable,
                           kind=kind, evaluate=evaluate, progress=progress, desc=desc, max_steps=max_steps,
                           annotate=annotate)


def _run_locked(step_fn, state, out, *, config, loop, resume, resumable, kind, evaluate, progress, desc,
                max_steps, annotate):
    store = CheckpointStore(out / "checkpoints", max_to_keep=loop.keep_checkpoints)
    check_run_dir(out, config, store, resume, resumable=resumable, kind=kind)
    latest = store.latest_step() if resume else None
    if latest is not None and latest > loop.num_steps:
        raise RunDirectoryError(f"{out} holds a {kind} at step {latest}, beyond the {loop.num_steps} steps asked "
                                "for; ask for at least as many steps, or choose another --out")
    if latest is not None:  # a damaged newest checkpoint: resume from the previous good one
        restored, state = store.restore_latest(state)
        for damaged in [step for step in store.steps() if step > restored]:
            store.set_aside(damaged)
    start = int(jax.device_get(_steps_done(state)))
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "config.json", config)
    metrics_path = out / "metrics.jsonl"
    kept = [r for r in read_jsonl(metrics_path) if r.get("steps_done", math.inf) <= start]
    atomic_write_bytes(metrics_path, "".join(json.dumps(r) + "\n" for r in kept).encode())
    end = loop.num_steps if max_steps is None else min(loop.num_steps, start + max_steps)
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=loop.num_steps, initial=start, desc=desc, unit="step")
    t0, last = time.perf_counter(), None

    def checked(metrics) -> dict:
        m = _host_metrics(metrics)
        if not all(math.isfinite(v) for v in m.values()):
            saved = store.latest_step()
            raise TrainingDiverged(
                f"non-finite loss or gradient at step {m['step']} "
                f"({', '.join(f'{k}={v}' for k, v in m.items() if k != 'step')}); last good checkpoint: "
                f"{'none' if saved is None else f'step {saved}'} in {store.directory}", m["step"])
        return m

    def log(m, done, log_file, record=None):
        if done % loop.log_every == 0 or done == end or record is not None:
            row = {**m, **(annotate(m) if annotate else {}), **(record or {}), "steps_done": done,
                   "elapsed_s": round(time.perf_counter() - t0, 3)}
            log_file.write(json.dumps(row) + "\n")
            log_file.flush()
            if bar is not None:
                bar.set_postfix({k: f"{v:.4g}" for k, v in m.items() if k != "step"}, refresh=False)

    pending = None
    try:
        with open(metrics_path, "a") as log_file:
            for k in range(start, end):
                state, metrics = step_fn(state)  # dispatched asynchronously
                if pending is not None:  # the previous step's metrics, while this one runs
                    last = checked(pending[0])
                    log(last, pending[1], log_file)
                pending = (metrics, k + 1)
                if (k + 1) % loop.checkpoint_every == 0 or k + 1 == loop.num_steps:
                    last, record = checked(metrics), None
                    if evaluate is not None:
                        state, record = evaluate(state, last)
                    log(last, k + 1, log_file, record)
                    pending = None
                    store.save(k + 1, state)
                    store.wait()  # the log never runs ahead of the checkpoints
                if bar is not None:
                    bar.update(1)
            if pending is not None:
                last = checked(pending[0])
                log(last, pending[1], log_file)
    finally:
        store.close()
        if bar is not None:
            bar.close()
    return state, last


def _steps_done(state):
    return state["step"] if isinstance(state, dict) else state.step

