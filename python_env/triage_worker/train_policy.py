"""Train the frozen lift policy: behaviour cloning on the scripted expert, then DAgger rounds.

python -m triage_worker.train_policy --out ../experiments/policy

The student is an MLP 36-256-128-64-8 (ELU) with running-mean observation normalisation
(mean and standard deviation over all data seen, inputs clipped to +-5 standard deviations).
Round 0 rolls out the expert; every later round lets the student drive while the expert labels
each visited state, aggregates the data and continues training. Deterministic from --seed.
Writes `lift_policy.safetensors` and `lift_policy.json` (the manifest the Rust host checks).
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
FORMAT_VERSION = 1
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


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "..", "experiments", "policy"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--envs", type=int, default=512, help="parallel environments per round")
    ap.add_argument("--rounds", type=int, default=16, help="DAgger rounds after the behaviour-cloning round")
    ap.add_argument("--steps-per-round", type=int, default=4000, help="gradient steps per round")
    ap.add_argument("--batch", type=int, default=2048)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--eval-envs", type=int, default=512)
    ap.add_argument("--threads", type=int, default=0)
    a = ap.parse_args(argv)

    t0 = time.time()
    rng = np.random.default_rng(a.seed)
    phys = backends.make("mujoco", a.threads)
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
        if r == 0:
            X, Y, succ = expert.rollout(phys, a.envs, seed)
            driver = "expert"
        else:
            m, s = mean, std
            X, Y, succ = expert.rollout(phys, a.envs, seed, policy=lambda o: np.asarray(fwd(params, m, s, o)))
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
    # Final evaluation of the frozen student on fresh seeds (nominal).
    _, _, succ = expert.rollout(phys, a.eval_envs, 10**6 + a.seed, policy=lambda o: np.asarray(fwd(params, mean, std, o)))
    print(f"final student success over {a.eval_envs} nominal episodes: {succ.mean():.3f}", file=sys.stderr)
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
            "arm": "joint targets q_default + 0.5 a, clipped to the joint range (7 dims)",
            "gripper": "a_7 < 0 closes, a_7 >= 0 opens",
        },
        "training": {
            "method": "behaviour cloning on a scripted expert, then DAgger (student drives, expert labels)",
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
        "nominal_success": {"episodes": a.eval_envs, "rate": float(succ.mean()), "backend": "mujoco (python rollout)"},
    }
    path = save(a.out, params, mean, std, manifest)
    print(f"wrote {path} and its manifest", file=sys.stderr)
    # A fixture for the Rust parity test: observations from the last round and JAX's actions.
    fx = np.concatenate(Xs)[rng.integers(0, sum(x.shape[0] for x in Xs), size=97)].astype(np.float32)
    fixture = {"obs": fx, "actions": np.asarray(fwd(params, mean, std, fx), np.float32)}
    fdir = os.path.join(os.path.dirname(__file__), "..", "..", "tests", "fixtures")
    os.makedirs(fdir, exist_ok=True)
    save_file(fixture, os.path.join(fdir, "policy_forward.safetensors"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
