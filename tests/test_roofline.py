"""The roofline helpers of the speed benchmarks: the SIREN FLOP count and the GEMM reference."""

import numpy as np
import pytest

from benchmarks._roofline import gemm_chain, roofline_entry, siren_state_step_flops, siren_train_point_flops


def test_siren_flops_of_deepreach_network():
    flops = siren_state_step_flops((10, 512, 512, 512, 512, 1))
    assert flops["matmul"] == 4 * (10 * 512 + 3 * 512 ** 2 + 512) == 3_168_256
    # biases (4 x 512 + 1), sine (2 per hidden unit) and its gradient (3 per hidden unit)
    assert flops["elementwise"] == 4 * 512 + 1 + 5 * 4 * 512
    assert flops["total"] == flops["matmul"] + flops["elementwise"]
    assert siren_train_point_flops((3, 8, 1)) == 3 * siren_state_step_flops((3, 8, 1))["total"]
    with pytest.raises(ValueError, match="widths"):
        siren_state_step_flops((10,))


def test_gemm_chain_counts_its_products():
    run, flops = gemm_chain(4, 8, 3)
    out = np.asarray(run())
    assert out.shape == (4, 8) and np.all(np.isfinite(out))
    assert flops == 2 * 4 * 8 * 8 * 6
    entry = roofline_entry(2e9, 2.0, 4.0)
    assert entry == {"gflop_per_s": 1.0, "gemm_gflop_per_s": 4.0, "fraction_of_gemm": 0.25}
