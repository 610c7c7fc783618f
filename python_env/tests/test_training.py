"""A short behaviour-cloning run really reduces the imitation loss; the expert solves the task."""

import jax
import numpy as np

from triage_worker import backends, expert, train_policy


def test_short_bc_run_reduces_imitation_loss():
    phys = backends.make("mujoco", 2, "integral")
    X, Y, _ = expert.rollout(phys, 4, seed=3, steps=80)  # 320 labelled states
    assert X.shape == (320, 36) and Y.shape == (320, 8)
    mean, std = train_policy.normaliser(X)
    params = train_policy.init_params(jax.random.PRNGKey(0), (36, 256, 128, 64, 8))
    opt, step = train_policy.make_trainer(1e-3, 300)
    state = opt.init(params)
    before = float(train_policy.loss_fn(params, mean, std, X, Y))
    params, state, losses = train_policy.train(params, state, step, mean, std, X, Y, 300, 64, np.random.default_rng(0))
    after = float(train_policy.loss_fn(params, mean, std, X, Y))
    assert after < 0.2 * before, (before, after)


def test_expert_lifts_most_cubes():
    phys = backends.make("mujoco", 2, "integral")
    _, _, success = expert.rollout(phys, 32, seed=5)
    assert success.mean() >= 0.9, success.mean()


# The whole trainer at a small size, its output checked by the host: tests/policy.rs
# (the_trainer_writes_a_policy_that_lifts_and_the_host_accepts).


def test_the_ensemble_file_is_the_same_bytes_for_the_same_numbers_and_reads_back(tmp_path):
    """Two writes of the same tensors and metadata, given in different orders, are one file,
    which the safetensors package reads back to the values and metadata written."""
    from safetensors import safe_open
    from triage_worker import train_ensemble

    rng = np.random.default_rng()
    t = {f"members.{k}.layers.0.weight": rng.normal(size=(rng.integers(1, 9), 3)).astype(np.float32) for k in range(3)}
    t["in_mean"] = rng.normal(size=5).astype(np.float32)
    meta = {"members": "3", "widths": "3,8", "activation": "silu"}
    train_ensemble.save_reproducible(t, tmp_path / "a", meta)
    train_ensemble.save_reproducible(dict(reversed(list(t.items()))), tmp_path / "b", dict(reversed(list(meta.items()))))
    assert (tmp_path / "a").read_bytes() == (tmp_path / "b").read_bytes()
    with safe_open(str(tmp_path / "a"), "numpy") as f:
        assert f.metadata() == meta and sorted(f.keys()) == sorted(t)
        for k, v in t.items():
            np.testing.assert_array_equal(f.get_tensor(k), v)
