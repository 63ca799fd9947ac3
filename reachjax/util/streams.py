"""The named random streams of reachjax (docs/method.md §1).

Every random draw of a run comes from ``stream_key(seed, stream, *sub)`` =
``fold_in(...fold_in(fold_in(PRNGKey(seed), stream), sub[0])..., sub[-1])``: the seed picks the
root key, the stream's fixed integer picks an independent branch of it, and ``sub`` (a round,
a refit seed) branches further. Two seeds never share a stream (``seed + constant`` would:
seed 2's ``seed + 1`` is seed 3's ``seed + 0``); tests/util/test_streams.py checks that no key of
seeds 0..50 equals another. JAX is imported only when a key is made, so this module can be
named from JAX-free code.
"""

from __future__ import annotations

import enum
from typing import Any

__all__ = ["Stream", "stream_key"]


@enum.unique
class Stream(enum.IntEnum):
    """One fixed integer per random stream; values never change (results depend on them)."""

    #: uniform test-box samples of the volumes (the same points for every tube at one seed)
    VOLUME = 1
    #: the sweep's fresh draws from the learned set
    SAMPLES = 2
    #: the ``recertify`` procedure's second batch
    RECERTIFY = 3
    #: the falsifier's candidates and perturbations
    FALSIFY = 7
    #: the cost labels' uniform test-box states
    LABELS = 20
    #: the refit's minibatch order (``sub``: the refit seed, when not 0)
    REFIT_MINIBATCH = 21
    #: the iterative baseline's rounds (``sub``: the round)
    ITERATIVE = 22
    #: a training run's network initialisation
    TRAIN_INIT = 23
    #: a training run's collocation points
    TRAIN_DATA = 24
    #: the box states the multivehicle pairwise proofs are checked on
    PROOF_CHECK_BOX = 25
    #: the uniform states of the pairwise proofs' grid-certified volumes
    PROOF_VOLUME = 11
    #: a whole-tube certificate's draws from the learned tube (``sub``: the slice, per slice)
    TUBE_SAMPLES = 26
    #: a whole-tube certificate's uniform (time-to-go, state) or per-slice volume samples
    TUBE_VOLUME = 27
    #: ``grid.metrics.tube_truth_check``'s uniform states of each certified slice (``sub``: the slice)
    TUBE_CHECK = 28
    #: the adversarial disturbance search's restarts
    ADVERSARY = 29
    #: the sampled disturbance of rollouts (``sub``: bits of the initial state, then the segment)
    DISTURBANCE = 30
    #: a disturbed study's uniform states of a certified set checked against the grid game
    #: (``sub``: the set)
    TRUTH_CHECK = 40


def stream_key(seed: int, stream: Stream, *sub: int) -> Any:
    """``(2,) uint32`` PRNG key of ``stream`` at ``seed``, branched by each of ``sub``.

    Raises ValueError for a stream that is not a ``Stream`` or a negative ``sub``.
    """
    import jax

    if not isinstance(stream, Stream):
        raise ValueError(f"stream must be a reachjax.util.streams.Stream; got {stream!r}")
    key = jax.random.fold_in(jax.random.PRNGKey(seed), int(stream))
    for s in sub:
        if not (isinstance(s, int) and s >= 0):
            raise ValueError(f"sub-streams must be non-negative integers; got {s!r}")
        key = jax.random.fold_in(key, s)
    return key
