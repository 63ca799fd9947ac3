"""What is bitwise reproducible across machines, pinned: sampling, rollouts and the
certificates of a fixed network; and what is reproducible on one machine: the refit."""

import numpy as np

import reachjax as rj
from reachjax.training import refit as outlier_adjusted


def test_the_certificate_of_a_shipped_network_is_pinned():
    """Numbers computed once (AMD EPYC, jax 0.10.2, CPU) and pinned: a change that breaks the
    cross-machine reproducibility of sampling, values, rollouts or certificates fails here.
    The iterative level is a learned value of one sampled state, so it pins the float32 path."""
    value = rj.pretrained("dubins3d_poor_avoid")
    settings = rj.VerifySettings(n=600, epsilon=0.05, beta=1e-3, volume_samples=8192, iterative_rounds=1, seed=5)
    result = rj.verify(value, settings, rollout_settings=rj.RolloutSettings(dt=0.02, chunk_size=128), progress=False)
    cert = result.certificate
    assert (cert.method, cert.level, cert.k, cert.n, cert.volume.count) == ("adaptive_sequence", 0.0, 2, 450, 7592)
    assert result.learned_volume.count == 7592 and result.learned_set.k == 2
    # iterative: 135 = iterative_sample_size(0.05, 1e-3) samples on the ITERATIVE stream's round 0
    assert result.baseline.n == 135 and result.baseline.k_per_round == (5,)
    assert result.baseline.level == -0.005980622023344039
    assert result.provenance["cpu"] and result.provenance["backend"] == "cpu"


def test_the_refit_is_deterministic_on_one_machine(tmp_path):
    value = rj.pretrained("dubins3d_expert_avoid")
    settings = rj.RetrainSettings(num_labels=256, num_steps=6, batch_size=64, eval_every=3, lr=1e-3)
    labels = outlier_adjusted.cost_labels(value, settings, tmp_path / "labels.npz", rj.RolloutSettings(dt=0.05))
    first = outlier_adjusted.retrain(value, labels, settings, tmp_path / "a")
    second = outlier_adjusted.retrain(value, labels, settings, tmp_path / "b")
    assert first.value.fingerprint() == second.value.fingerprint() and first.history == second.history
    assert len(first.history) == 2 and first.history[-1]["step"] == 6
    x = np.zeros(3, np.float32)
    assert np.asarray(first.value.value(1.0, x)) == np.asarray(second.value.value(1.0, x))
