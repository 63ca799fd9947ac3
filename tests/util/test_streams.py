"""The named random streams: distinct values, and no key shared across seeds or streams."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.util.streams import Stream, stream_key


def test_named_streams_have_distinct_values():
    values = [int(s) for s in Stream]
    assert len(values) == len(set(values)) == len(Stream)


def test_no_stream_key_of_one_seed_equals_any_of_another():
    """Every (seed, stream[, sub]) key for seeds 0..50, the streams and sub-streams 0..5 (rounds,
    refit seeds), and the bare root keys ``PRNGKey(s)`` (what ``seed + c`` code drew): all distinct."""
    seeds = jnp.arange(51)
    blocks = {"root": jax.vmap(jax.random.PRNGKey)(seeds)}
    for stream in Stream:
        blocks[stream.name] = jax.vmap(lambda s, stream=stream: stream_key(s, stream))(seeds)
        for sub in range(6):
            branch = jax.vmap(lambda s, stream=stream, sub=sub: stream_key(s, stream, sub))
            blocks[f"{stream.name}/{sub}"] = branch(seeds)
    np.testing.assert_array_equal(blocks["LABELS"][5], stream_key(5, Stream.LABELS))  # vmapped = one at a time
    keys = {}
    for name, block in blocks.items():
        for seed, key in enumerate(np.asarray(block)):
            assert key.tobytes() not in keys, f"{name} of seed {seed} collides with {keys.get(key.tobytes())}"
            keys[key.tobytes()] = (name, seed)
    assert len(keys) == len(seeds) * (1 + 7 * len(Stream))


def test_stream_key_is_fold_in_of_the_seed_key_and_checks_its_arguments():
    np.testing.assert_array_equal(stream_key(3, Stream.LABELS),
                                  jax.random.fold_in(jax.random.PRNGKey(3), int(Stream.LABELS)))
    np.testing.assert_array_equal(stream_key(3, Stream.ITERATIVE, 2),
                                  jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(3), 22), 2))
    with pytest.raises(ValueError, match="stream must be"):
        stream_key(3, 7)
    with pytest.raises(ValueError, match="sub-streams"):
        stream_key(3, Stream.LABELS, -1)


def test_the_library_draws_no_key_from_seed_plus_a_constant():
    """No ``PRNGKey(... + ...)`` and no ``fold_in(PRNGKey(seed), <literal>)`` left in the library."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "reachjax"
    pattern = re.compile(r"PRNGKey\([^)]*\+|fold_in\(jax\.random\.PRNGKey\([^)]*\),\s*\d")
    offenders = [f"{p.relative_to(root)}:{i + 1}" for p in sorted(root.rglob("*.py"))
                 for i, line in enumerate(p.read_text().splitlines()) if pattern.search(line)]
    assert offenders == [], offenders
