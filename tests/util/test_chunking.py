"""``reachjax.util.chunking``: fixed-size blocks, the last one padded, the padding dropped."""

import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.util.chunking import chunked_map, clip_chunk, pad_rows


def test_clip_chunk_is_the_chunk_or_the_smallest_power_of_two_holding_n():
    assert [clip_chunk(1024, n) for n in (0, 1, 2, 3, 5, 1000, 5000)] == [1, 1, 2, 4, 8, 1024, 1024]
    assert clip_chunk(8, 100) == 8


def test_pad_rows_repeats_the_last_row():
    block = np.arange(6.0).reshape(3, 2)
    padded = pad_rows(block, 5)
    assert padded.shape == (5, 2)
    np.testing.assert_array_equal(padded[:3], block)
    np.testing.assert_array_equal(padded[3:], [[4.0, 5.0], [4.0, 5.0]])
    assert pad_rows(block, 2) is block  # never truncates


def test_chunked_map_equals_one_pass_and_calls_with_full_blocks():
    x = np.arange(22.0, dtype=np.float32).reshape(11, 2)
    seen = []

    def fn(block):
        seen.append(block.shape[0])
        return block.sum(axis=1), block * 2

    sums, doubled = chunked_map(fn, x, 4)
    assert seen == [4, 4, 4]
    np.testing.assert_array_equal(sums, x.sum(axis=1))
    np.testing.assert_array_equal(doubled, x * 2)
    single = chunked_map(lambda b: jnp.square(b[:, 0]), x, 5)
    np.testing.assert_array_equal(single, np.square(x[:, 0]))


def test_chunked_map_of_no_rows_keeps_the_output_shapes():
    empty = chunked_map(lambda b: (b[:, 0], jnp.zeros((b.shape[0], 3), jnp.int32)), np.zeros((0, 2), np.float32), 4)
    assert [(e.shape, e.dtype) for e in empty] == [((0,), np.float32), ((0, 3), np.int32)]


@pytest.mark.parametrize("chunk", [0, -1, 2.5, "4"])
def test_a_bad_chunk_size_is_refused_by_name(chunk):
    with pytest.raises(ValueError, match="chunk_size must be a positive integer"):
        chunked_map(lambda b: b, np.zeros((3, 1)), chunk)
