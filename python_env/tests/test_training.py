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


def test_trainer_writes_a_policy_the_host_can_check(tmp_path):
    """A tiny run of the whole trainer: its manifest names the format, version and action mode,
    its sha256 is the weights file's, its imitation loss falls, and the parity fixture's actions
    are the saved weights' forward pass (recomputed here with numpy from the file)."""
    import hashlib
    import json

    from safetensors.numpy import load_file

    fx = tmp_path / "fixture.safetensors"
    argv = ["--out", str(tmp_path), "--fixture", str(fx), "--envs", "32", "--rounds", "1", "--steps-per-round", "300", "--batch", "256", "--eval-envs", "8", "--threads", "2"]
    assert train_policy.main(argv) == 0
    man = json.loads((tmp_path / "lift_policy.json").read_text())
    weights = (tmp_path / "lift_policy.safetensors").read_bytes()
    assert (man["format"], man["format_version"], man["action"]["mode"]) == ("triage-policy", 2, "integral")
    assert man["sha256"] == hashlib.sha256(weights).hexdigest()
    hist = man["training"]["history"]
    assert [h["round"] for h in hist] == [0, 1] and hist[0]["loss_last"] < 0.2 * hist[0]["loss_first"], hist
    t = load_file(str(tmp_path / "lift_policy.safetensors"))
    f = load_file(str(fx))
    norm = man["observation"]["normalisation"]
    h = np.clip((f["obs"] - t["obs_mean"]) / np.maximum(t["obs_std"], norm["std_floor"]), -norm["clip"], norm["clip"])
    n_layers = len(man["architecture"]["hidden"]) + 1
    for i in range(n_layers):
        h = h @ t[f"layers.{i}.weight"] + t[f"layers.{i}.bias"]
        if i + 1 < n_layers:
            h = np.where(h > 0, h, np.expm1(np.minimum(h, 0)))  # ELU
    np.testing.assert_allclose(f["actions"], h, rtol=1e-4, atol=1e-4)
