"""One chunked map: fixed-size row blocks, the last one padded, so one compilation serves any ``n``."""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import numpy as np

__all__ = ["chunked_map", "clip_chunk", "pad_rows"]


def clip_chunk(chunk_size: int, n: int) -> int:
    """``chunk_size``, or the smallest power of two holding ``n`` rows if that is smaller (a
    few rows are not padded to a huge block; powers of two keep compilations few)."""
    return min(int(chunk_size), 1 << max(int(n) - 1, 0).bit_length())


def pad_rows(block: np.ndarray, size: int) -> np.ndarray:
    """``block`` with copies of its last row appended up to ``size`` rows."""
    m = block.shape[0]
    if m < size:
        block = np.concatenate([block, np.repeat(block[-1:], size - m, 0)])
    return block


def chunked_map(fn: Callable, inputs, chunk_size: int, *, progress: bool = False,
                desc: str = "chunks"):
    """``fn`` over ``(n, ...)`` ``inputs`` in blocks of exactly ``chunk_size`` rows.

    ``fn(block)`` returns an array or a tuple of arrays whose leading axis has
    ``chunk_size`` rows; the results are gathered into numpy arrays of ``n`` rows (the
    padded rows dropped). Memory stays bounded by one block; ``progress`` shows a tqdm
    bar over blocks. With ``n == 0`` the output shapes come from ``jax.eval_shape``
    (or, for a host function, one call on a block of zeros).

    Returns:
        an array, or a tuple of arrays, as ``fn`` does.
    """
    if not (isinstance(chunk_size, (int, np.integer)) and chunk_size > 0):
        raise ValueError(f"chunk_size must be a positive integer; got {chunk_size!r}")
    inputs = np.asarray(inputs)
    n = inputs.shape[0]
    starts = range(0, n, chunk_size)
    if progress:
        from tqdm.auto import tqdm
        starts = tqdm(starts, total=math.ceil(n / chunk_size), desc=desc, unit="chunk")
    outs, single = None, False
    for start in starts:
        m = min(chunk_size, n - start)
        result = fn(pad_rows(inputs[start:start + m], chunk_size))
        single = not isinstance(result, tuple)
        parts = [np.asarray(p) for p in ((result,) if single else result)]
        if outs is None:
            outs = [np.empty((n, *p.shape[1:]), p.dtype) for p in parts]
        for out, part in zip(outs, parts, strict=True):
            out[start:start + m] = part[:m]
    if outs is None:
        outs, single = _empty_outputs(fn, inputs, chunk_size)
    return outs[0] if single else tuple(outs)


def _empty_outputs(fn, inputs, chunk_size):
    like = jax.ShapeDtypeStruct((chunk_size, *inputs.shape[1:]), inputs.dtype)
    try:
        shapes = jax.eval_shape(fn, like)
    except Exception:  # a host function: one call on zeros tells the shapes
        shapes = fn(np.zeros(like.shape, like.dtype))
    single = not isinstance(shapes, tuple)
    parts = (shapes,) if single else shapes
    return [np.empty((0, *p.shape[1:]), p.dtype) for p in parts], single
