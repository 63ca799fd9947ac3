"""``reachjax.util.limits``: step counts past int32 and refit seeds that are not counts, refused by name."""

from __future__ import annotations

import dataclasses

import pytest

from reachjax.training.deepreach import TrainSettings
from reachjax.util.limits import WorkLimitExceeded

TINY = TrainSettings(numpoints=64, pretrain_iters=3, counter_end=4, num_steps=8, num_src_samples=8, lr=1e-3,
                     hidden_features=16, num_hidden_layers=1, checkpoint_every=3, log_every=2, seed=1)


@pytest.mark.parametrize("field", ["counter_end", "pretrain_iters", "num_steps"])
@pytest.mark.parametrize("size", [2 ** 70, 2 ** 31])
def test_step_counts_past_int32_are_refused_by_name(field, size):
    with pytest.raises(ValueError, match=f"{field} must be at most 2\\*\\*31 - 1"):
        dataclasses.replace(TINY, **{field: size})


def test_study_refuses_refit_seeds_that_are_not_counts():
    from reachjax.study.pipeline import Study
    from reachjax.util.limits import check_refit_seeds

    assert check_refit_seeds(3) == 3
    for bad in (True, 0, 2.0):
        with pytest.raises(ValueError, match="refit_seeds must be an integer >= 1"):
            check_refit_seeds(bad)
    with pytest.raises(WorkLimitExceeded, match="refit_seeds=1,000,000,000 plans 1,000,000,000 outlier-adjusted"):
        check_refit_seeds(10 ** 9)
    fields = {f.name for f in dataclasses.fields(Study)}
    assert "refit_seeds" in fields
