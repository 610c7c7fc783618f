"""Train the frozen lift policy: behaviour cloning on the scripted expert, then DAgger rounds.

python -m triage_worker.train_policy --out ../experiments/policy

The student is an MLP 36-256-128-64-8 (ELU) with running-mean observation normalisation
(mean and standard deviation over all data seen, inputs clipped to +-5 standard deviations),
in the task's "integral" action mode. Round 0 rolls out the expert with DART noise on its arm
actions; every later round lets the student drive while the expert labels each visited state
from the clean simulator state, aggregates the data and continues training.

The data are collected under a distribution strictly milder than the evaluated perturbations:
a quarter of the environments (--clean-fraction) sees clean observations and the others
observation noise at k x the task's sensor sigmas with k uniform in [0, --max-obs-noise] (0.5), half of the environments have every executed action scaled by a
factor uniform in [--min-action-scale, 1] (0.6), and the cube's mass and friction are scaled
by factors uniform in [0.8, 1.2]. Deterministic from --seed. Writes `lift_policy.safetensors`
and `lift_policy.json` (the manifest the Rust host checks).
"""

import argparse
import hashlib
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from safetensors.numpy import save_file

from . import backends, expert, task

FORMAT = "triage-policy"
FORMAT_VERSION = 2
# the task's sensor sigmas per observation dim (joint positions, joint velocities, cube position)
SENSOR_SIGMA = np.concatenate([np.full(9, 0.05), np.full(9, 0.1), np.full(3, 0.05), np.zeros(15)]).astype(np.float32)
HIDDEN = (256, 128, 64)
CLIP = 5.0
STD_FLOOR = 1e-3


def init_params(key, widths):
    params = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        key, k = jax.random.split(key)
        scale = np.sqrt(2.0 / a) if i + 2 < len(widths) else 0.01
        params.append({"w": jax.random.normal(k, (a, b)) * scale, "b": jnp.zeros(b)})
    return params


def forward(params, mean, std, x):
    """The student's forward pass; the Rust backends compute the same numbers."""
    h = jnp.clip((x - mean) / std, -CLIP, CLIP)
    for i, layer in enumerate(params):
        h = h @ layer["w"] + layer["b"]
        if i + 1 < len(params):
            h = jax.nn.elu(h)
    return h


def loss_fn(params, mean, std, x, y):
    pred = forward(params, mean, std, x)
    # the gripper's sign is what matters: weight it like the arm joints together
    w = jnp.array([1.0] * task.N_ARM + [2.0])
    return jnp.mean(jnp.sum(w * (pred - y) ** 2, axis=1))


def make_trainer(lr, steps_total):
    sched = optax.cosine_decay_schedule(lr, steps_total, alpha=0.05)
    opt = optax.adam(sched)

    @jax.jit
    def step(params, state, mean, std, x, y):
        loss, g = jax.value_and_grad(loss_fn)(params, mean, std, x, y)
        upd, state = opt.update(g, state, params)
        return optax.apply_updates(params, upd), state, loss

    return opt, step


def train(params, opt_state, step_fn, mean, std, X, Y, steps, batch, rng):
    losses = []
    n = X.shape[0]
    for _ in range(steps):
        idx = rng.integers(0, n, size=batch)
        params, opt_state, loss = step_fn(params, opt_state, mean, std, X[idx], Y[idx])
        losses.append(float(loss))
    return params, opt_state, losses


def normaliser(X):
    mean = X.mean(axis=0)
    std = np.maximum(X.std(axis=0), STD_FLOOR)
    return mean.astype(np.float32), std.astype(np.float32)


def save(out_dir, params, mean, std, manifest):
    os.makedirs(out_dir, exist_ok=True)
    tensors = {"obs_mean": np.asarray(mean, np.float32), "obs_std": np.asarray(std, np.float32)}
    for i, layer in enumerate(params):
        tensors[f"layers.{i}.weight"] = np.asarray(layer["w"], np.float32)
        tensors[f"layers.{i}.bias"] = np.asarray(layer["b"], np.float32)
    path = os.path.join(out_dir, "lift_policy.safetensors")
    save_file(tensors, path)
    with open(path, "rb") as f:
        manifest["sha256"] = hashlib.sha256(f.read()).hexdigest()
    with open(os.path.join(out_dir, "lift_policy.json"), "w") as f:
        json.dump(manifest, f, indent=2)
    return path


def training_perturbations(a, n, rng):
    """Per-environment perturbations of one round's data collection (see the module's doc)."""
    k = np.where(rng.random((n, 1)) < a.clean_fraction, 0.0, rng.uniform(0.0, a.max_obs_noise, size=(n, 1))).astype(np.float32)
    scale = np.where(rng.random(n) < 0.5, rng.uniform(a.min_action_scale, 1.0, size=n), 1.0)
    lo, hi = 1.0 - a.dynamics_range, 1.0 + a.dynamics_range
    return {
        "obs_noise": k * SENSOR_SIGMA[None, :],
        "act_scale": scale,
        "mass": rng.uniform(lo, hi, size=n),
        "fric": rng.uniform(lo, hi, size=n),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "..", "experiments", "policy"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--envs", type=int, default=512, help="parallel environments per round")
    ap.add_argument("--rounds", type=int, default=20, help="DAgger rounds after the behaviour-cloning round")
    ap.add_argument("--steps-per-round", type=int, default=4000, help="gradient steps per round")
    ap.add_argument("--batch", type=int, default=2048)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--eval-envs", type=int, default=512)
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--max-obs-noise", type=float, default=0.5, help="largest observation noise in training, x the task's sensor sigmas (at most 0.5)")
    ap.add_argument("--clean-fraction", type=float, default=0.25, help="fraction of each round's environments with clean observations")
    ap.add_argument("--min-action-scale", type=float, default=0.6, help="smallest factor on the executed actions of the scaled half of the environments")
    ap.add_argument("--dynamics-range", type=float, default=0.2, help="cube mass and friction scaled by factors in [1 - r, 1 + r] (r at most 0.2)")
    ap.add_argument("--dart", type=float, default=0.1, help="sigma of the noise on the expert's executed arm actions in round 0 (DART)")
    ap.add_argument("--fixture", default=None, help="where to write the Rust parity test's fixture (default: tests/fixtures/policy_forward.safetensors)")
    a = ap.parse_args(argv)
    if not (0.0 <= a.max_obs_noise <= 0.5 and 0.0 <= a.dynamics_range <= 0.2 and 0.0 < a.min_action_scale <= 1.0):
        ap.error("the training distribution must stay milder than the evaluated conditions: --max-obs-noise in [0, 0.5], --dynamics-range in [0, 0.2], --min-action-scale in (0, 1]")

    t0 = time.time()
    rng = np.random.default_rng(a.seed)
    phys = backends.make("mujoco", a.threads, "integral")
    widths = (task.OBS_DIM, *HIDDEN, task.ACT_DIM)
    params = init_params(jax.random.PRNGKey(a.seed), widths)
    total = a.steps_per_round * (a.rounds + 1)
    opt, step_fn = make_trainer(a.lr, total)
    opt_state = opt.init(params)
    Xs, Ys = [], []
    history = []
    fwd = jax.jit(forward)
    for r in range(a.rounds + 1):
        seed = a.seed * 1000 + r
        perturb = training_perturbations(a, a.envs, rng)
        if r == 0:
            dart = np.concatenate([np.full(task.N_ARM, a.dart), [0.0]]).astype(np.float32)
            X, Y, succ = expert.rollout(phys, a.envs, seed, act_noise=dart, rng=rng, **perturb)
            driver = "expert"
        else:
            m, s = mean, std
            X, Y, succ = expert.rollout(phys, a.envs, seed, policy=lambda o: np.asarray(fwd(params, m, s, o)), rng=rng, **perturb)
            driver = "student"
        Xs.append(X)
        Ys.append(Y)
        XA, YA = np.concatenate(Xs), np.concatenate(Ys)
        mean, std = normaliser(XA)
        params, opt_state, losses = train(params, opt_state, step_fn, mean, std, XA, YA, a.steps_per_round, a.batch, rng)
        rec = {
            "round": r,
            "driver": driver,
            "driver_success": float(succ.mean()),
            "samples": int(XA.shape[0]),
            "loss_first": losses[0],
            "loss_last": float(np.mean(losses[-50:])),
            "seconds": round(time.time() - t0, 1),
        }
        history.append(rec)
        print(
            f"round {r}: {driver} drove, success {rec['driver_success']:.3f}; {rec['samples']} samples; "
            f"loss {rec['loss_first']:.4f} -> {rec['loss_last']:.4f}; {rec['seconds']} s",
            file=sys.stderr,
            flush=True,
        )
    # A quick check of the frozen student on fresh seeds (the premise itself is measured through
    # the Rust host: `triage rollout`, experiments/robustness.toml).
    student = lambda o: np.asarray(fwd(params, mean, std, o))  # noqa: E731
    checks = {}
    for name, kw in [
        ("nominal", {}),
        ("dampen0.3", {"act_scale": np.full(a.eval_envs, 0.7)}),
        ("sensor0.45", {"obs_noise": 0.45 * SENSOR_SIGMA}),
    ]:
        _, _, succ = expert.rollout(phys, a.eval_envs, 10**6 + a.seed, policy=student, rng=np.random.default_rng(10**6 + a.seed), **kw)
        checks[name] = float(succ.mean())
        print(f"student success over {a.eval_envs} episodes, {name}: {succ.mean():.3f}", file=sys.stderr, flush=True)
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "task": "franka_lift_cube",
        "architecture": {
            "inputs": task.OBS_DIM,
            "hidden": list(HIDDEN),
            "outputs": task.ACT_DIM,
            "activation": "elu",
            "output_activation": "identity",
            "weight_layout": "layers.{i}.weight is [inputs, outputs]: y = x W + b",
        },
        "observation": {
            "dim": task.OBS_DIM,
            "layout": [{"name": n, "start": s, "width": w} for n, s, w in task.LAYOUT],
            "normalisation": {"kind": "running_mean_std", "mean": "obs_mean", "std": "obs_std", "clip": CLIP, "std_floor": STD_FLOOR},
        },
        "action": {
            "dim": task.ACT_DIM,
            "mode": "integral",
            "arm": "joint targets base + 0.5 a, the base moving by 0.05 a each control step from the targets that hold the default pose (7 dims, clipped to the joint range)",
            "gripper": "a_7 < 0 closes, a_7 >= 0 opens",
        },
        "training": {
            "method": "behaviour cloning on a scripted feedback expert with DART noise, then DAgger (student drives, expert labels from the clean state)",
            "max_obs_noise": a.max_obs_noise,
            "clean_fraction": a.clean_fraction,
            "min_action_scale": a.min_action_scale,
            "dynamics_range": a.dynamics_range,
            "dart": a.dart,
            "seed": a.seed,
            "envs_per_round": a.envs,
            "rounds": a.rounds,
            "steps_per_round": a.steps_per_round,
            "batch": a.batch,
            "lr": a.lr,
            "optimizer": "adam, cosine decay",
            "samples": int(np.concatenate(Xs).shape[0]),
            "history": history,
            "jax": jax.__version__,
            "seconds": round(time.time() - t0, 1),
        },
        "training_check": {"episodes": a.eval_envs, "success": checks, "backend": "mujoco (python rollout)"},
    }
    path = save(a.out, params, mean, std, manifest)
    print(f"wrote {path} and its manifest", file=sys.stderr)
    # A fixture for the Rust parity test: observations from the last round and JAX's actions.
    fx = np.concatenate(Xs)[rng.integers(0, sum(x.shape[0] for x in Xs), size=97)].astype(np.float32)
    fixture = {"obs": fx, "actions": np.asarray(fwd(params, mean, std, fx), np.float32)}
    fpath = a.fixture or os.path.join(os.path.dirname(__file__), "..", "..", "tests", "fixtures", "policy_forward.safetensors")
    os.makedirs(os.path.dirname(os.path.abspath(fpath)), exist_ok=True)
    save_file(fixture, fpath)
    return 0


if __name__ == "__main__":
    sys.exit(main())
