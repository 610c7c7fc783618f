"""Train the noise-augmented forward-dynamics ensemble for TRIAGE's epistemic score.

python -m triage_worker.train_ensemble --train T.safetensors --val V.safetensors --out E.safetensors

Inputs (written by the Rust host): `x` = [o_A, a] (clean), `y` = Delta o_A (clean), and
`sigma` = the sensor model's standard deviation per input column (0 for actions). Every
training transition appears three times, its observation part clean, with noise at 1x and at
2x sigma, always with the clean target. Inputs and targets are standardised with statistics of
the (augmented) training set, stored with the weights. The K members differ by initialisation
and data order; each stops early on the validation loss. The members are trained together
(vmapped), one progress line per epoch on stderr.
"""

import argparse
import json
import struct
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from safetensors.numpy import load_file

ACTIVATIONS = {"silu": jax.nn.silu, "elu": jax.nn.elu, "relu": jax.nn.relu, "tanh": jnp.tanh}


def init_member(key, widths):
    params = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        key, k = jax.random.split(key)
        params.append({"w": jax.random.normal(k, (a, b)) * np.sqrt(1.0 / a), "b": jnp.zeros(b)})
    return params


def forward(params, x, act):
    h = x
    for i, layer in enumerate(params):
        h = h @ layer["w"] + layer["b"]
        if i + 1 < len(params):
            h = act(h)
    return h


def augment(x, y, sigma, rng, copies=(0.0, 1.0, 2.0)):
    xs, ys = [], []
    for c in copies:
        xs.append(x + c * sigma * rng.standard_normal(x.shape).astype(np.float32) if c > 0 else x)
        ys.append(y)
    return np.concatenate(xs), np.concatenate(ys)


def train(x, y, xv, yv, sigma, members, hidden, act_name, epochs, batch, lr, patience, seed, augmentation=True, log=sys.stderr):
    rng = np.random.default_rng(seed)
    if augmentation:
        xa, ya = augment(x, y, sigma, rng)
        xva, yva = augment(xv, yv, sigma, rng)
    else:
        xa, ya, xva, yva = x, y, xv, yv
    in_mean, in_std = xa.mean(0), np.maximum(xa.std(0), 1e-6)
    out_mean, out_std = ya.mean(0), np.maximum(ya.std(0), 1e-9)
    xs = ((xa - in_mean) / in_std).astype(np.float32)
    ys = ((ya - out_mean) / out_std).astype(np.float32)
    xvs = jnp.asarray((xva - in_mean) / in_std, dtype=jnp.float32)
    yvs = jnp.asarray((yva - out_mean) / out_std, dtype=jnp.float32)
    act = ACTIVATIONS[act_name]
    widths = (x.shape[1], *hidden, y.shape[1])
    keys = jax.random.split(jax.random.PRNGKey(seed), members)
    params = jax.vmap(lambda k: init_member(k, widths))(keys)
    n = xs.shape[0]
    steps_per_epoch = max(1, n // batch)
    opt = optax.adam(optax.cosine_decay_schedule(lr, steps_per_epoch * epochs, alpha=0.05))
    state = jax.vmap(opt.init)(params)

    def member_loss(p, xb, yb):
        return jnp.mean((forward(p, xb, act) - yb) ** 2)

    @jax.jit
    def step(params, state, xb, yb):
        loss, g = jax.vmap(jax.value_and_grad(member_loss))(params, xb, yb)
        upd, state = jax.vmap(opt.update)(g, state, params)
        return optax.apply_updates(params, upd), state, loss

    @jax.jit
    def val_loss(params):
        return jax.vmap(lambda p: member_loss(p, xvs, yvs))(params)

    best = np.full(members, np.inf)
    best_params = params
    waited = np.zeros(members, dtype=int)
    t0 = time.time()
    for ep in range(epochs):
        # each member sees its own data order
        perms = np.stack([rng.permutation(n) for _ in range(members)])
        for s in range(steps_per_epoch):
            idx = perms[:, s * batch:(s + 1) * batch]
            params, state, loss = step(params, state, jnp.asarray(xs[idx]), jnp.asarray(ys[idx]))
        vl = np.asarray(val_loss(params))
        improved = vl < best
        best = np.where(improved, vl, best)
        waited = np.where(improved, 0, waited + 1)
        best_params = jax.tree_util.tree_map(
            lambda b, p: jnp.where(improved.reshape((-1,) + (1,) * (p.ndim - 1)), p, b), best_params, params
        )
        print(
            json.dumps({"epoch": ep + 1, "epochs": epochs, "train_loss": float(np.mean(loss)), "val_loss": [round(float(v), 5) for v in vl], "seconds": round(time.time() - t0, 1)}),
            file=log,
            flush=True,
        )
        if np.all(waited >= patience):
            break
    return best_params, (in_mean, in_std, out_mean, out_std), widths


def save(path, params, stats, widths, act_name):
    in_mean, in_std, out_mean, out_std = stats
    t = {
        "in_mean": np.asarray(in_mean, np.float32),
        "in_std": np.asarray(in_std, np.float32),
        "out_mean": np.asarray(out_mean, np.float32),
        "out_std": np.asarray(out_std, np.float32),
    }
    members = params[0]["w"].shape[0]
    for k in range(members):
        for i, layer in enumerate(params):
            t[f"members.{k}.layers.{i}.weight"] = np.asarray(layer["w"][k], np.float32)
            t[f"members.{k}.layers.{i}.bias"] = np.asarray(layer["b"][k], np.float32)
    meta = {"members": str(members), "widths": ",".join(map(str, widths)), "activation": act_name}
    save_reproducible(t, path, meta)


def save_reproducible(tensors, path, metadata):
    """Writes float32 `tensors` as a safetensors file whose bytes depend only on its contents:
    the header's keys in sorted order (the safetensors package's writer orders the metadata as
    a hash map does, so two trainings of the same numbers gave files of different checksums)."""
    header, blobs, offset = {"__metadata__": dict(sorted(metadata.items()))}, [], 0
    for name in sorted(tensors):
        a = np.ascontiguousarray(tensors[name], dtype="<f4")
        header[name] = {"dtype": "F32", "shape": list(a.shape), "data_offsets": [offset, offset + a.nbytes]}
        blobs.append(a.tobytes())
        offset += a.nbytes
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)  # the data starts 8-byte aligned
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(text)) + text + b"".join(blobs))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--train", required=True)
    ap.add_argument("--val", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--members", type=int, default=5)
    ap.add_argument("--hidden", default="256,256")
    ap.add_argument("--activation", default="silu", choices=sorted(ACTIVATIONS))
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--patience", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-augmentation", action="store_true", help="train on clean inputs only (for comparisons)")
    a = ap.parse_args(argv)
    tr, va = load_file(a.train), load_file(a.val)
    hidden = tuple(int(h) for h in a.hidden.split(",") if h)
    params, stats, widths = train(
        tr["x"], tr["y"], va["x"], va["y"], tr["sigma"], a.members, hidden, a.activation, a.epochs, a.batch, a.lr, a.patience, a.seed,
        augmentation=not a.no_augmentation,
    )
    save(a.out, params, stats, widths, a.activation)
    print(json.dumps({"done": a.out}), file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
