"""A pure-JAX reference of the evaluation loop, used only as the comparator in benchmarks.

It is what a user would otherwise write next to MJX: one jitted control step that assembles
observations, applies the sensor model, scores them (Mahalanobis over the active dims, the
ensemble residual over the reliable dims), gates, recovers, runs the policy, dampens and steps
MJX. It loads the same calibration bundle and policy files as the Rust host. The engine's
decisions are made in Rust; this module only reproduces them for comparison:

    python -m triage_worker.jax_reference decide --bundle DIR --policy F --input F --out F
        scores and gates for recorded step inputs (checked against the engine in tests)
    python -m triage_worker.jax_reference bench --bundle DIR --policy F --sizes 256,4096
        environment steps/s of the reference loop and of bare MJX stepping (JSON on stdout)

Sensor noise here comes from jax.random (the engine uses its own per-environment streams),
so a rollout of the reference is statistically, not bitwise, the engine's.
"""

import argparse
import hashlib
import json
import os
import sys
import time

import numpy as np

BUNDLE_FORMAT = "triage-bundle"
BUNDLE_VERSION = 3
POLICY_FORMAT = "triage-policy"
POLICY_VERSIONS = (1, 2)  # 2 names the action mode
# Gate rule codes, as in the Rust host's controller module.
NEVER, ALWAYS, ALEA_ABOVE, EPIS_ABOVE, EITHER = range(5)
METHODS = {
    "vanilla": (NEVER, NEVER),
    "recovery_only": (ALWAYS, NEVER),
    "dampen_only": (NEVER, ALWAYS),
    "total_u": (EITHER, EITHER),
    "decomposed": (ALEA_ABOVE, EPIS_ABOVE),
}


class ReferenceError(Exception):
    """A bundle or policy this reference cannot use."""


def _sha(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


_DTYPES = {"F32": np.float32, "F64": np.float64, "I32": np.int32, "I64": np.int64}


def read_safetensors(path):
    """The tensors and metadata of a safetensors file (numpy only, so that this module runs
    where the safetensors package is not installed, e.g. the GPU machine)."""
    try:
        with open(path, "rb") as f:
            raw = f.read()
        n = int.from_bytes(raw[:8], "little")
        header = json.loads(raw[8:8 + n])
    except (OSError, ValueError) as e:
        raise ReferenceError(f"{path}: not a readable safetensors file ({e})")
    meta = header.pop("__metadata__", {}) or {}
    body = memoryview(raw)[8 + n:]
    out = {}
    for name, t in header.items():
        if t["dtype"] not in _DTYPES:
            raise ReferenceError(f"{path}: tensor {name} has dtype {t['dtype']}, expected one of {', '.join(_DTYPES)}")
        a, b = t["data_offsets"]
        out[name] = np.frombuffer(body[a:b], dtype=_DTYPES[t["dtype"]]).reshape(t["shape"]).copy()
    return out, meta


def write_safetensors(path, tensors):
    """Writes float32 tensors as a safetensors file."""
    header, chunks, off = {}, [], 0
    for name, v in tensors.items():
        v = np.ascontiguousarray(v, dtype=np.float32)
        header[name] = {"dtype": "F32", "shape": list(v.shape), "data_offsets": [off, off + v.nbytes]}
        chunks.append(v.tobytes())
        off += v.nbytes
    h = json.dumps(header).encode()
    h += b" " * (-len(h) % 8)
    with open(path, "wb") as f:
        f.write(len(h).to_bytes(8, "little") + h + b"".join(chunks))


def _read_json(path, what):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        raise ReferenceError(f"{what} {path} could not be read: {e}")


def load_bundle(bundle_dir):
    """The bundle's manifest, aleatoric model and ensemble as numpy arrays (checked as the host
    checks them: format, version and the checksums of the model files)."""
    m = _read_json(os.path.join(bundle_dir, "manifest.json"), "bundle manifest")
    if m.get("format") != BUNDLE_FORMAT:
        raise ReferenceError(f"{bundle_dir} is not a TRIAGE calibration bundle")
    if m.get("format_version") != BUNDLE_VERSION:
        raise ReferenceError(f"{bundle_dir}: bundle format version {m.get('format_version')}, this reference reads {BUNDLE_VERSION}")
    for name in ("aleatoric.safetensors", "ensemble.safetensors"):
        path = os.path.join(bundle_dir, name)
        if _sha(path) != m["files"][name]:
            raise ReferenceError(f"{path}: checksum differs from the manifest; recalibrate")
    al, _ = read_safetensors(os.path.join(bundle_dir, "aleatoric.safetensors"))
    ens, meta = read_safetensors(os.path.join(bundle_dir, "ensemble.safetensors"))
    members = int(meta["members"])
    widths = [int(w) for w in meta["widths"].split(",")]
    layers = []
    for i in range(len(widths) - 1):
        w = np.stack([ens[f"members.{k}.layers.{i}.weight"] for k in range(members)])
        b = np.stack([ens[f"members.{k}.layers.{i}.bias"] for k in range(members)])
        layers.append((w, b))
    return {
        "manifest": m,
        "active": al["active"].astype(np.int32),
        "mean": al["mean"],
        "chol": al["chol"],
        "ens_layers": layers,
        "ens_activation": meta["activation"],
        "in_mean": ens["in_mean"],
        "in_scale": 1.0 / np.maximum(ens["in_std"], 1e-6),
        "out_mean": ens["out_mean"],
        "out_std": ens["out_std"],
        "reliable": np.asarray(m["reliable"], dtype=np.int32),
        "tau_alea": float(m["thresholds"]["tau_alea"]),
        "tau_epis": float(m["thresholds"]["tau_epis"]),
        "sensor_sigma": np.asarray(m["sensor_sigma"], dtype=np.float32),
    }


def load_policy(weights):
    """The frozen policy: layers, normalisation and activations from its safetensors file and
    JSON manifest (the sha256 in the manifest is checked)."""
    man = _read_json(os.path.splitext(weights)[0] + ".json", "policy manifest")
    if man.get("format") != POLICY_FORMAT or man.get("format_version") not in POLICY_VERSIONS:
        raise ReferenceError(f"{weights}: not a TRIAGE policy of version {' or '.join(map(str, POLICY_VERSIONS))}")
    if _sha(weights) != man["sha256"]:
        raise ReferenceError(f"{weights}: sha256 differs from its manifest")
    st, _ = read_safetensors(weights)
    arch = man["architecture"]
    n_layers = len(arch["hidden"]) + 1
    norm = man["observation"]["normalisation"]
    return {
        "layers": [(st[f"layers.{i}.weight"], st[f"layers.{i}.bias"]) for i in range(n_layers)],
        "activation": arch["activation"],
        "output_activation": arch["output_activation"],
        "obs_mean": st["obs_mean"],
        "obs_scale": 1.0 / np.maximum(st["obs_std"], norm["std_floor"]),
        "clip": float(norm["clip"]),
        "sha256": man["sha256"],
        # version 1 manifests predate the action modes: absolute
        "action_mode": man.get("action", {}).get("mode", "absolute"),
    }


def _activation(jnp, name):
    import jax

    return {
        "identity": lambda x: x,
        "linear": lambda x: x,
        "none": lambda x: x,
        "relu": lambda x: jnp.maximum(x, 0.0),
        "elu": lambda x: jnp.where(x > 0.0, x, jnp.expm1(jnp.minimum(x, 0.0))),
        "silu": jax.nn.silu,
        "swish": jax.nn.silu,
        "tanh": jnp.tanh,
    }[name.lower()]


def make_scores(bundle, precision=None, g_only=False):
    """A jittable function of (obs_raw, prev_obs, prev_act) returning alea and the epistemic
    score (Mahalanobis distance and the ensemble's RMS residual over G), float32 with the given
    matmul precision (default HIGHEST). With g_only, the last layer computes only the outputs
    in G (the engine's head does so where the prediction is not read)."""
    import jax
    import jax.numpy as jnp
    from jax.scipy.linalg import solve_triangular

    hi = jax.lax.Precision.HIGHEST if precision is None else precision
    f32 = jnp.float32
    active = jnp.asarray(bundle["active"])
    mean = jnp.asarray(bundle["mean"], f32)
    chol = jnp.asarray(bundle["chol"], f32)
    reliable = np.asarray(bundle["reliable"])
    layers = list(bundle["ens_layers"])
    out_mean, out_std = np.asarray(bundle["out_mean"]), np.asarray(bundle["out_std"])
    out_dims = np.arange(len(out_mean))
    if g_only:
        # the distinct dims of G; r's columns below index into them (a dim listed twice counts twice)
        out_dims, reliable = np.unique(reliable, return_inverse=True)
        w, b = layers[-1]
        layers[-1] = (w[:, :, out_dims], b[:, out_dims])
        out_mean, out_std = out_mean[out_dims], out_std[out_dims]
    reliable = jnp.asarray(reliable)
    ens = [(jnp.asarray(w, f32), jnp.asarray(b, f32)) for w, b in layers]
    ens_act = _activation(jnp, bundle["ens_activation"])
    in_mean, in_scale = jnp.asarray(bundle["in_mean"]), jnp.asarray(bundle["in_scale"])
    out_mean, out_std = jnp.asarray(out_mean), jnp.asarray(out_std)
    out_active = jnp.asarray(np.asarray(bundle["active"])[out_dims])

    def scores(obs_raw, prev_obs, prev_act):
        # aleatoric: || L^-1 (o_A - mu) ||
        z = solve_triangular(chol, (obs_raw[:, active] - mean).T, lower=True)
        alea = jnp.sqrt(jnp.sum(z * z, axis=0))
        # epistemic: ensemble mean of Delta o_A from (o_used_{t-1}, a'_{t-1}) against the observed change
        x = (jnp.concatenate([prev_obs[:, active], prev_act], axis=1) - in_mean) * in_scale
        h = jnp.broadcast_to(x, (ens[0][0].shape[0],) + x.shape)
        for i, (w, b) in enumerate(ens):
            h = jnp.einsum("kni,kio->kno", h, w, precision=hi) + b[:, None, :]
            if i + 1 < len(ens):
                h = ens_act(h)
        pred = jnp.mean(h * out_std + out_mean, axis=0)
        observed = obs_raw[:, out_active] - prev_obs[:, out_active]
        r = (pred - observed)[:, reliable]
        return alea, jnp.sqrt(jnp.mean(r * r, axis=1))

    return scores


def make_decide(bundle, policy, alpha, tau_alea=None, tau_epis=None):
    """A jittable function of (obs_raw, obs_rec, prev_obs, prev_act, has_prev, rules) returning
    alea, epis (NaN without a previous step), recovered, dampened and the applied actions; the
    order of operations is DESIGN.md's, the arithmetic float32 with HIGHEST matmul precision."""
    import jax
    import jax.numpy as jnp

    hi = jax.lax.Precision.HIGHEST
    f32 = jnp.float32
    scores = make_scores(bundle)
    pol = [(jnp.asarray(w, f32), jnp.asarray(b, f32)) for w, b in policy["layers"]]
    pol_act = _activation(jnp, policy["activation"])
    pol_out = _activation(jnp, policy["output_activation"])
    p_mean, p_scale, clip = jnp.asarray(policy["obs_mean"]), jnp.asarray(policy["obs_scale"]), policy["clip"]
    tau_a = bundle["tau_alea"] if tau_alea is None else tau_alea
    tau_e = bundle["tau_epis"] if tau_epis is None else tau_epis
    keep = 1.0 - alpha

    def fires(rule, alea, epis):
        return jnp.select(
            [rule == NEVER, rule == ALWAYS, rule == ALEA_ABOVE, rule == EPIS_ABOVE],
            [jnp.zeros_like(alea, bool), jnp.ones_like(alea, bool), alea > tau_a, epis > tau_e],
            (alea > tau_a) | (epis > tau_e),
        )

    def decide(obs_raw, obs_rec, prev_obs, prev_act, has_prev, rules):
        alea, epis = scores(obs_raw, prev_obs, prev_act)
        epis = jnp.where(has_prev, epis, jnp.nan)
        rec = fires(rules[0], alea, epis)
        damp = fires(rules[1], alea, epis)
        used = jnp.where(rec[:, None], obs_rec, obs_raw)
        y = jnp.clip((used - p_mean) * p_scale, -clip, clip)
        for i, (w, b) in enumerate(pol):
            y = jnp.dot(y, w, precision=hi) + b
            y = pol_act(y) if i + 1 < len(pol) else pol_out(y)
        actions = jnp.where(damp[:, None], keep * y, y)
        return alea, epis, rec, damp, actions

    return decide


def cmd_decide(args):
    import jax
    import jax.numpy as jnp

    bundle, policy = load_bundle(args.bundle), load_policy(args.policy)
    if args.method not in METHODS:
        raise ReferenceError(f"unknown method '{args.method}': use one of {', '.join(METHODS)}")
    decide = jax.jit(make_decide(bundle, policy, args.alpha, args.tau_alea, args.tau_epis))
    t, _ = read_safetensors(args.input)
    rules = jnp.asarray(METHODS[args.method], jnp.int32)
    alea, epis, rec, damp, actions = decide(
        jnp.asarray(t["obs_raw"]), jnp.asarray(t["obs_recovered"]), jnp.asarray(t["prev_obs"]),
        jnp.asarray(t["prev_act"]), bool(args.has_prev), rules,
    )
    write_safetensors(args.out, {
        "alea": np.asarray(alea, np.float32), "epis": np.asarray(epis, np.float32),
        "recovered": np.asarray(rec, np.float32), "dampened": np.asarray(damp, np.float32),
        "actions": np.asarray(actions, np.float32),
    })


def make_loop(bundle, policy, method, alpha, sensor_scale, samples, model_constant=False):
    """The reference loop's jitted control step on MJX and its initial state for N environments
    (one function: reset(n, seed, mass_scale, friction_scale) -> (state, step)). With
    `model_constant`, the model's unbatched fields are compiled into the step as constants and
    a call passes only the batched ones (as the engine's worker can, TRIAGE_MJX_MODEL_CONSTANT)."""
    import jax
    import jax.numpy as jnp

    from . import task
    from .backends import MjxBackend

    mjx_backend = MjxBackend(action_mode=policy["action_mode"])
    decide = make_decide(bundle, policy, alpha)
    rules = jnp.asarray(METHODS[method], jnp.int32)
    sigma = jnp.asarray(bundle["sensor_sigma"] * sensor_scale)
    control = mjx_backend.control  # vmap(4 substeps) with per-environment masses and frictions

    def step(mb, state):
        d, target, applied, max_h, key, prev_used, prev_act, has_prev = state
        obs = task.assemble_obs(jnp, d.qpos, d.qvel, target, applied)
        key, k_raw, k_rec = jax.random.split(key, 3)
        raw = obs + sigma * jax.random.normal(k_raw, obs.shape, obs.dtype)
        eps = jax.random.normal(k_rec, (samples,) + obs.shape, obs.dtype)
        rec = obs + sigma * jnp.mean(eps, axis=0)
        prev_used = jnp.where(has_prev, prev_used, raw)
        alea, epis, r, dmp, actions = decide(raw, rec, prev_used, prev_act, has_prev, rules)
        used = jnp.where(r[:, None], rec, raw)
        d = control(mb, d, actions)
        max_h = jnp.maximum(max_h, d.qpos[:, task.CUBE_QPOS + 2])
        stats = (jnp.sum(r), jnp.sum(dmp))
        return (d, target, actions, max_h, key, used, actions, jnp.bool_(True)), stats

    def bare(mb, d, key):
        key, k = jax.random.split(key)
        a = jax.random.uniform(k, (d.qpos.shape[0], task.ACT_DIM), d.qpos.dtype, -1.0, 1.0)
        return control(mb, d, a), key

    model = mjx_backend.with_constant_model if model_constant else (lambda fn: fn)
    step_jit, bare_jit = jax.jit(model(step)), jax.jit(model(bare))

    def reset(n, seed, mass_scale, friction_scale):
        obs0, _, _ = mjx_backend.reset(n, seed, np.full(n, mass_scale), np.full(n, friction_scale))
        d = mjx_backend.d
        target = jnp.asarray(mjx_backend.episode.target, d.qpos.dtype)
        zeros_a = jnp.zeros((n, task.ACT_DIM), d.qpos.dtype)
        state = (d, target, zeros_a, d.qpos[:, task.CUBE_QPOS + 2], jax.random.PRNGKey(seed),
                 jnp.asarray(obs0), zeros_a, jnp.bool_(False))
        return mjx_backend.model_arg(model_constant), state

    return reset, step_jit, bare_jit


def call_times(jax, call, steps):
    """Seconds of each of `steps` calls of `call` (no arguments), each waited for."""
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        jax.block_until_ready(call())
        times.append(time.perf_counter() - t0)
    return times


def pipelined_ms(jax, call, steps):
    """Milliseconds a call of `call` when `steps` calls are issued back to back and waited for
    once at the end: the host's dispatch overlaps the card's work, so this is close to the
    card's own time a call (the engine's "device" figure), and never above the waited median."""
    t0 = time.perf_counter()
    out = None
    for _ in range(steps):
        out = call()
    jax.block_until_ready(out)
    return 1e3 * (time.perf_counter() - t0) / steps


def bench_decide(bundle, policy, args):
    """Milliseconds per jitted scoring+gates+policy step alone (no physics): the part of the
    reference that the engine's scoring backend does."""
    import jax
    import jax.numpy as jnp

    decide = jax.jit(make_decide(bundle, policy, args.alpha))
    scores_hi = jax.jit(make_scores(bundle))
    scores_default = jax.jit(make_scores(bundle, jax.lax.Precision.DEFAULT))
    # and with the last layer over G's outputs alone, as the engine's head computes the scores
    scores_hi_g = jax.jit(make_scores(bundle, g_only=True))
    rules = jnp.asarray(METHODS[args.method], jnp.int32)
    rng = np.random.default_rng(args.seed)
    rows = []
    for n in [int(s) for s in args.sizes.split(",")]:
        obs = rng.normal(0.0, 0.2, (n, policy["obs_mean"].shape[0])).astype(np.float32)
        inputs = [jnp.asarray(obs + rng.normal(0.0, 0.05, obs.shape).astype(np.float32)) for _ in range(3)]
        act = jnp.asarray(rng.uniform(-1, 1, (n, 8)).astype(np.float32))
        call = lambda: decide(inputs[0], inputs[1], inputs[2], act, True, rules)
        (compile_s,) = call_times(jax, call, 1)
        times = call_times(jax, call, args.steps)
        row = {"n": n, "reps": args.steps, "device": str(jax.devices()[0]), "compile_s": compile_s,
               "decide_median_ms": 1e3 * float(np.median(times)), "decide_min_ms": 1e3 * float(np.min(times)),
               "decide_pipelined_ms": pipelined_ms(jax, call, args.steps)}
        # the scores alone (Mahalanobis + ensemble, as the JAX figures), float32 HIGHEST
        # and the default precision (TF32 on recent NVIDIA cards)
        for name, fn in (("scores_highest", scores_hi), ("scores_default", scores_default), ("scores_highest_g", scores_hi_g)):
            call = lambda: fn(inputs[0], inputs[2], act)  # noqa: B023 - called within this iteration
            call_times(jax, call, 2)  # compile and warm up
            row[f"{name}_median_ms"] = 1e3 * float(np.median(call_times(jax, call, args.steps)))
            row[f"{name}_pipelined_ms"] = pipelined_ms(jax, call, args.steps)
        print(json.dumps(row), file=sys.stderr, flush=True)
        rows.append(row)
    return rows


def cmd_bench(args):
    import jax

    bundle, policy = load_bundle(args.bundle), load_policy(args.policy)
    if args.decide_only:
        _emit(bench_decide(bundle, policy, args), args.json)
        return
    reset, step, bare = make_loop(bundle, policy, args.method, args.alpha, args.sensor_scale, args.samples, args.model_constant)
    rows = []
    for n in [int(s) for s in args.sizes.split(",")]:
        mb, state = reset(n, args.seed, args.mass_scale, args.friction_scale)
        # Two warm-up steps: the first step's output state differs from the reset state in
        # its arrays' types (weak types of MJX's fresh data), so the second call compiles
        # again. Timing from the second call on measured one compile as 100 steps' worth
        # (478 ms a step at N = 4096 on an H100, where a step takes ~20 ms).
        t0 = time.perf_counter()
        for _ in range(2):
            state, stats = step(mb, state)
        jax.block_until_ready(state)
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        rec = damp = 0
        for _ in range(args.steps):
            state, stats = step(mb, state)
        jax.block_until_ready(state)
        loop_s = time.perf_counter() - t0
        rec, damp = (int(s) for s in stats)
        d, key = state[0], jax.random.PRNGKey(args.seed)
        d2, key = bare(mb, d, key)
        d2, key = bare(mb, d2, key)
        jax.block_until_ready(d2)
        t0 = time.perf_counter()
        for _ in range(args.steps):
            d2, key = bare(mb, d2, key)
        jax.block_until_ready(d2)
        bare_s = time.perf_counter() - t0
        row = {
            "n": n, "steps": args.steps, "method": args.method, "device": str(jax.devices()[0]),
            "model_constant": bool(args.model_constant),
            "compile_s": compile_s,
            "reference_ms_per_step": 1e3 * loop_s / args.steps,
            "reference_env_steps_per_s": n * args.steps / loop_s,
            "bare_mjx_ms_per_step": 1e3 * bare_s / args.steps,
            "bare_mjx_env_steps_per_s": n * args.steps / bare_s,
            "last_step_recovered": rec, "last_step_dampened": damp,
        }
        print(json.dumps(row), file=sys.stderr, flush=True)
        rows.append(row)
    _emit(rows, args.json)


def _emit(rows, path):
    out = json.dumps({"rows": rows}, indent=2)
    if path:
        with open(path, "w") as f:
            f.write(out)
    print(out)


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m triage_worker.jax_reference", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("decide", "bench"):
        s = sub.add_parser(name)
        s.add_argument("--bundle", required=True, help="calibration bundle directory")
        s.add_argument("--policy", required=True, help="policy weights (.safetensors, manifest beside it)")
        s.add_argument("--method", default="decomposed", help="vanilla, recovery_only, dampen_only, total_u, decomposed (default decomposed)")
        s.add_argument("--alpha", type=float, default=0.3, help="dampening factor (default 0.3)")
        s.add_argument("--tau-alea", type=float, help="aleatoric threshold (default: the bundle's)")
        s.add_argument("--tau-epis", type=float, help="epistemic threshold (default: the bundle's runtime one)")
    d = sub.choices["decide"]
    d.add_argument("--input", required=True, help="safetensors with obs_raw, obs_recovered, prev_obs, prev_act")
    d.add_argument("--out", required=True, help="safetensors written with alea, epis, recovered, dampened, actions")
    d.add_argument("--has-prev", type=int, default=1, help="1: a previous step exists (epis defined), 0: t = 0")
    b = sub.choices["bench"]
    b.add_argument("--sizes", default="256,1024,4096,16384", help="environment counts (default 256,1024,4096,16384)")
    b.add_argument("--steps", type=int, default=100, help="timed control steps per size (default 100)")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--sensor-scale", type=float, default=1.0, help="sensor noise multiple (compound: 1)")
    b.add_argument("--mass-scale", type=float, default=2.0, help="cube mass multiple (compound: 2)")
    b.add_argument("--friction-scale", type=float, default=1.0)
    b.add_argument("--samples", type=int, default=5, help="sensor samples averaged by the oracle recovery (default 5)")
    b.add_argument("--json", help="also write the rows to this file")
    b.add_argument("--model-constant", action="store_true", help="the model's unbatched fields compiled into the step as constants (the default passes the whole model to every call, as MJX's examples do)")
    b.add_argument("--decide-only", action="store_true", help="time only the jitted scoring, gates and policy (no MJX): the engine's scoring step")
    args = p.parse_args(argv)
    try:
        {"decide": cmd_decide, "bench": cmd_bench}[args.cmd](args)
    except (ReferenceError, KeyError, OSError) as e:
        print(f"jax_reference: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
