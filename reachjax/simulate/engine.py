"""Where a verification's network passes and rollouts run: the default device, or sharded.

``Engine.on(None)`` is the default device with the plain jitted paths (``chunked_values``,
``rollout``, ``early_exit_rollout``). ``Engine.on(n)`` (the first ``n`` of ``jax.devices()``)
and ``Engine.on("all")`` (every device of every ``jax.distributed`` process) run the same
work through ``reachjax.simulate.parallel``: states are split by row over a one-axis mesh in blocks
of a fixed size per device, so every row's numbers are the same whatever the device count
(on XLA CPU they are bitwise the default path's too: rows do not depend on the batch,
checked in ``tests/simulate/test_engine.py``). In a multi-process run every process executes the
same host program on the same (deterministically drawn) states and receives every result;
``writes`` is true on process 0 only.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh

from reachjax.simulate import parallel
from reachjax.simulate.early_exit import early_exit_rollout
from reachjax.simulate.rollouts import Rollouts, RolloutSettings, rollout
from reachjax.types import ArrayLike
from reachjax.value.base import Value, chunked_values

__all__ = ["Engine"]



@dataclasses.dataclass(frozen=True)
class Engine:
    """The devices a verification uses.

    Attributes:
        mesh: a one-axis ``reachjax.simulate.parallel`` mesh, or None for the default device.
        per_device_chunk: states per device per network call (default: the rollout
            settings' ``chunk_size``; for value passes ``ceil(8192 / devices)``, so a
            sampler's batch of 8192 is one call).
    """

    mesh: Mesh | None = None
    per_device_chunk: int | None = None

    @classmethod
    def on(cls, devices: int | str | Engine | None = None, *, per_device_chunk: int | None = None) -> Engine:
        """``None``: the default device; ``n``: the first ``n`` of ``jax.devices()``; ``"all"``:
        every device of every process; an ``Engine``: itself."""
        if isinstance(devices, Engine):
            return devices
        if devices is None:
            return cls(None, per_device_chunk)
        available = jax.devices()
        if devices == "all":
            return cls(parallel.device_mesh(available), per_device_chunk)
        if isinstance(devices, bool) or not isinstance(devices, (int, np.integer)) or devices < 1:
            raise ValueError(f"devices must be a positive integer or 'all'; got {devices!r}")
        if devices > len(available):
            cpu = available[0].platform == "cpu"
            hint = (f"; on CPU, split the host into {devices} devices by starting Python with "
                    f"XLA_FLAGS=--xla_force_host_platform_device_count={devices}" if cpu else "")
            raise ValueError(f"devices={devices} but only {len(available)} are available "
                             f"({available[0].platform}); pass at most {len(available)} or 'all'{hint}")
        if jax.process_count() > 1 and devices != len(available):
            raise ValueError(f"a run of {jax.process_count()} processes uses every device: pass devices='all'")
        return cls(parallel.device_mesh(available[:devices]), per_device_chunk)

    @property
    def sharded(self) -> bool:
        return self.mesh is not None

    @property
    def device_count(self) -> int:
        return 1 if self.mesh is None else int(self.mesh.size)

    @property
    def writes(self) -> bool:
        """Whether this process writes files (process 0 of a multi-process run)."""
        return jax.process_index() == 0

    def describe(self) -> dict[str, Any]:
        """``engine``, ``devices``, ``processes`` and ``device_kind``: what served a result."""
        devices = [jax.devices()[0]] if self.mesh is None else list(self.mesh.devices.flat)
        return {"engine": "sharded" if self.sharded else "default_device", "devices": self.device_count,
                "processes": jax.process_count(), "device_kind": devices[0].device_kind}

    def values(self, value: Value, t: float, states: ArrayLike) -> np.ndarray:
        """``(n,)`` float32 values ``V(t, x)`` of ``(n, d)`` states."""
        if self.mesh is None:
            return chunked_values(value, t, states, self.per_device_chunk or 8192)
        chunk = self.per_device_chunk or -(-8192 // self.device_count)
        return parallel.sharded_values(value, t, states, per_device_chunk=chunk, mesh=self.mesh)

    def rollout(self, value: Value, states: ArrayLike, settings: RolloutSettings = RolloutSettings(), *,
                progress: bool = False, disturbance: Any = None) -> Rollouts:
        """``reachjax.simulate.rollouts.rollout`` on this engine (``Rollouts``); ``disturbance`` as there."""
        if self.mesh is None:
            return rollout(value, states, settings, progress=progress, disturbance=disturbance)
        return parallel.sharded_rollout(value, states, settings, per_device_chunk=self.per_device_chunk,
                                        mesh=self.mesh, progress=progress, disturbance=disturbance)

    def early_exit_rollout(self, value: Value, states: ArrayLike, settings: RolloutSettings = RolloutSettings(),
                           **kwargs) -> Rollouts:
        """``reachjax.simulate.early_exit.early_exit_rollout`` on this engine (``Rollouts`` with the
        early-exit fields; the same flags as ``rollout``); ``disturbance`` among ``kwargs``."""
        if self.mesh is None:
            return early_exit_rollout(value, states, settings, **kwargs)
        return parallel.sharded_early_exit_rollout(value, states, settings, per_device_slots=self.per_device_chunk,
                                                   mesh=self.mesh, **kwargs)
