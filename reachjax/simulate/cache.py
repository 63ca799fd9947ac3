"""Violation flags saved block by block, so an interrupted ``verify`` resumes where it stopped.

In a ``jax.distributed`` run only process 0 reads and writes the block files; it tells the
others which blocks are saved (and their flags), so every process takes the same path
through the sharded rollouts whether or not they share a file system.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from reachjax.types import PathLike

__all__ = ["RolloutCache"]


class RolloutCache:
    """Violation flags saved block by block under ``directory``, so an interrupted ``verify``
    resumes where it stopped. Each block file is named by a fingerprint of the policy, the
    rollout settings and the block's states: a block is reused only for exactly that work.

    Args:
        directory: where the block files go (created).
        block: states per block (per saved file).
    """

    def __init__(self, directory: PathLike, block: int = 4096) -> None:
        if not (isinstance(block, int) and block > 0):
            raise ValueError(f"block must be a positive integer; got {block!r}")
        self.directory, self.block = Path(directory), block
        self.directory.mkdir(parents=True, exist_ok=True)

    def flags(self, compute: Callable, key: str, states: np.ndarray, progress: bool) -> tuple[np.ndarray, np.ndarray]:
        """``(unsafe, nonfinite)`` of ``states``, ``compute(block) -> (unsafe, nonfinite)`` per
        missing block; a damaged block file is recomputed (with a warning) and replaced."""
        from reachjax.util.files import atomic_save_npz
        from reachjax.util.fingerprint import fingerprint

        parts = []
        starts = range(0, len(states), self.block)
        if progress:
            from tqdm.auto import tqdm
            starts = tqdm(starts, desc="rollout blocks", unit="block")
        for start in starts:
            block = states[start:start + self.block]
            path = self.directory / f"{fingerprint(key, block)}.npz"
            saved = _agreed(_saved_block(path, len(block)) if _writer() else None, len(block))
            if saved is not None:
                parts.append(saved)
                continue
            unsafe, nonfinite = compute(block)
            if _writer():
                atomic_save_npz(path, unsafe=unsafe, nonfinite=nonfinite)
            parts.append((unsafe, nonfinite))
        if not parts:
            return np.zeros((0,), bool), np.zeros((0,), bool)
        unsafe, nonfinite = (np.concatenate(column) for column in zip(*parts, strict=True))
        return unsafe, nonfinite


def _writer() -> bool:
    import jax

    return jax.process_index() == 0


def _agreed(saved, n: int):
    """Process 0's ``saved`` block (or None) on every process of a multi-process run."""
    import jax

    if jax.process_count() == 1:
        return saved
    from jax.experimental import multihost_utils

    have = bool(multihost_utils.broadcast_one_to_all(np.int32(saved is not None)))
    if not have:
        return None
    mine = saved if saved is not None else (np.zeros((n,), bool), np.zeros((n,), bool))
    unsafe, nonfinite = multihost_utils.broadcast_one_to_all(tuple(np.asarray(a, np.uint8) for a in mine))
    return np.asarray(unsafe, bool), np.asarray(nonfinite, bool)


def _saved_block(path: Path, n: int) -> tuple[np.ndarray, np.ndarray] | None:
    """A cached block's ``(unsafe, nonfinite)``, or None when it is missing or damaged (truncated,
    empty, not an npz, arrays missing or not ``(n,)`` bool): then it is warned about and redone."""
    from reachjax.util.safe_load import load_npz

    if not path.is_file():
        return None
    try:
        data = load_npz(path, ("unsafe", "nonfinite"), what="rollout cache block")
        for name in ("unsafe", "nonfinite"):
            if data[name].shape != (n,) or data[name].dtype != bool:
                raise ValueError(f"'{name}' is {data[name].dtype} {data[name].shape}, not bool ({n},)")
    except ValueError as err:
        import warnings

        reason = str(err).removeprefix(f"rollout cache block {path} ")
        warnings.warn(f"rollout cache block {path} is damaged ({reason}); its rollouts are done again",
                      RuntimeWarning, stacklevel=3)
        return None
    return data["unsafe"], data["nonfinite"]
