"""The pure-JAX reference's own pieces: its numpy safetensors reader and writer against the
safetensors package, its bundle checks, and its scores against closed forms on random inputs.
(Its decisions against the engine's are checked from Rust, in tests/calibration.rs.)"""

import hashlib
import json
import os

import jax
import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from triage_worker import jax_reference as ref

OD, AD = 36, 8


def _sha(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def test_safetensors_reader_and_writer_agree_with_the_package(tmp_path):
    rng = np.random.default_rng()
    tensors = {"a": rng.normal(size=(3, 5)).astype(np.float32), "b": rng.normal(size=7), "c": np.arange(4, dtype=np.int64)}
    p = str(tmp_path / "x.safetensors")
    save_file(tensors, p, metadata={"members": "5"})
    got, meta = ref.read_safetensors(p)
    assert meta == {"members": "5"}
    for k, v in tensors.items():
        assert got[k].dtype == v.dtype and np.array_equal(got[k], v)
    q = str(tmp_path / "y.safetensors")
    ref.write_safetensors(q, {"a": tensors["a"], "d": rng.normal(size=(2, 2, 2))})
    back = load_file(q)
    assert np.array_equal(back["a"], tensors["a"]) and back["d"].dtype == np.float32 and back["d"].shape == (2, 2, 2)
    with open(q, "wb") as f:
        f.write(b"\x05\x00")
    with pytest.raises(ref.ReferenceError, match="not a readable safetensors"):
        ref.read_safetensors(q)


def _bundle(tmp_path, rng, active, widths, reliable):
    """A bundle in the host's format with random models."""
    d = len(active)
    a = rng.normal(size=(d, d))
    cov = a @ a.T / d + np.eye(d)
    chol = np.linalg.cholesky(cov)
    mean = rng.normal(size=d)
    save_file({"active": np.asarray(active, np.float64), "mean": mean, "chol": chol}, str(tmp_path / "aleatoric.safetensors"))
    ens = {"in_mean": rng.normal(size=widths[0]).astype(np.float32), "in_std": rng.uniform(0.5, 2, widths[0]).astype(np.float32),
           "out_mean": rng.normal(size=d).astype(np.float32) * 0.1, "out_std": rng.uniform(0.5, 2, d).astype(np.float32)}
    for k in range(2):
        for i in range(len(widths) - 1):
            ens[f"members.{k}.layers.{i}.weight"] = (rng.normal(size=(widths[i], widths[i + 1])) / np.sqrt(widths[i])).astype(np.float32)
            ens[f"members.{k}.layers.{i}.bias"] = rng.normal(size=widths[i + 1]).astype(np.float32) * 0.1
    save_file(ens, str(tmp_path / "ensemble.safetensors"), metadata={"members": "2", "widths": ",".join(map(str, widths)), "activation": "tanh"})
    manifest = {
        "format": "triage-bundle", "format_version": ref.BUNDLE_VERSION, "reliable": reliable,
        "thresholds": {"tau_alea": 3.0, "tau_epis": 0.5}, "sensor_sigma": [0.05] * OD,
        "files": {f: _sha(tmp_path / f) for f in ("aleatoric.safetensors", "ensemble.safetensors")},
    }
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    return mean, chol, ens


def _policy(tmp_path, rng):
    w = {"layers.0.weight": rng.normal(size=(OD, 16)).astype(np.float32) * 0.2, "layers.0.bias": np.zeros(16, np.float32),
         "layers.1.weight": rng.normal(size=(16, AD)).astype(np.float32) * 0.2, "layers.1.bias": np.zeros(AD, np.float32),
         "obs_mean": np.zeros(OD, np.float32), "obs_std": np.ones(OD, np.float32)}
    p = tmp_path / "pol.safetensors"
    save_file(w, str(p))
    man = {"format": "triage-policy", "format_version": 1, "sha256": _sha(p),
           "architecture": {"hidden": [16], "activation": "elu", "output_activation": "identity"},
           "observation": {"normalisation": {"clip": 5.0, "std_floor": 1e-3}}}
    (tmp_path / "pol.json").write_text(json.dumps(man))
    return str(p), w


def test_scores_match_closed_forms_and_gates_follow_the_rules(tmp_path):
    rng = np.random.default_rng()
    active = sorted(rng.choice(OD, size=20, replace=False).tolist())
    reliable = sorted(rng.choice(20, size=12, replace=False).tolist())
    widths = [20 + AD, 24, 20]
    mean, chol, ens = _bundle(tmp_path, rng, active, widths, reliable)
    pol_path, w = _policy(tmp_path, rng)
    bundle, policy = ref.load_bundle(str(tmp_path)), ref.load_policy(pol_path)
    n = 37
    raw = rng.normal(size=(n, OD)).astype(np.float32)
    rec = rng.normal(size=(n, OD)).astype(np.float32)
    prev = rng.normal(size=(n, OD)).astype(np.float32)
    act = rng.uniform(-1, 1, (n, AD)).astype(np.float32)
    decide = jax.jit(ref.make_decide(bundle, policy, 0.3))
    alea, epis, r, dmp, actions = (np.asarray(v) for v in decide(raw, rec, prev, act, True, np.asarray(ref.METHODS["decomposed"], np.int32)))
    # Mahalanobis: sqrt(x^T Sigma^-1 x), Sigma = L L^T, in float64
    x = raw[:, active].astype(np.float64) - mean
    want = np.sqrt(np.einsum("ni,ij,nj->n", x, np.linalg.inv(chol @ chol.T), x))
    np.testing.assert_allclose(alea, want, rtol=1e-4)
    # ensemble mean prediction, then the RMS residual over the reliable dims
    xin = (np.concatenate([prev[:, active], act], 1) - ens["in_mean"]) / ens["in_std"]
    preds = []
    for k in range(2):
        h = np.tanh(xin @ ens[f"members.{k}.layers.0.weight"] + ens[f"members.{k}.layers.0.bias"])
        preds.append((h @ ens[f"members.{k}.layers.1.weight"] + ens[f"members.{k}.layers.1.bias"]) * ens["out_std"] + ens["out_mean"])
    res = (np.mean(preds, 0) - (raw[:, active] - prev[:, active]))[:, reliable]
    np.testing.assert_allclose(epis, np.sqrt(np.mean(res ** 2, 1)), rtol=1e-4)
    # the scores alone, every output and G's alone (G with a dim listed twice, out of order)
    for g in (reliable, [reliable[3], reliable[0], reliable[3], reliable[7]]):
        bundle["reliable"] = np.asarray(g, np.int32)
        res = (np.mean(preds, 0) - (raw[:, active] - prev[:, active]))[:, g]
        for g_only in (False, True):
            sa, se = (np.asarray(v) for v in jax.jit(ref.make_scores(bundle, g_only=g_only))(raw, prev, act))
            np.testing.assert_allclose(sa, want, rtol=1e-4)
            np.testing.assert_allclose(se, np.sqrt(np.mean(res ** 2, 1)), rtol=1e-4, err_msg=f"G {g}, g_only {g_only}")
    bundle["reliable"] = np.asarray(reliable, np.int32)
    # Decomposed: recover where alea > tau_alea, dampen where epis > tau_epis
    assert np.array_equal(r, alea > 3.0) and np.array_equal(dmp, epis > 0.5)
    used = np.where(r[:, None], rec, raw)
    h = used @ w["layers.0.weight"]
    h = np.where(h > 0, h, np.expm1(np.minimum(h, 0)))
    a = h @ w["layers.1.weight"]
    np.testing.assert_allclose(actions, np.where(dmp[:, None], 0.7 * a, a), rtol=1e-4, atol=1e-5)
    # without a previous step epis is undefined and no epistemic gate fires
    _, epis0, _, d0, _ = decide(raw, rec, prev, act, False, np.asarray(ref.METHODS["total_u"], np.int32))
    assert np.all(np.isnan(np.asarray(epis0))) and np.array_equal(np.asarray(d0), alea > 3.0)


def test_bundle_checks_refuse_other_formats_versions_and_modified_files(tmp_path):
    rng = np.random.default_rng()
    _bundle(tmp_path, rng, list(range(10)), [10 + AD, 8, 10], [0, 1])
    ref.load_bundle(str(tmp_path))
    mp = tmp_path / "manifest.json"
    orig = mp.read_text()
    m = json.loads(orig)
    m["format_version"] = 9
    mp.write_text(json.dumps(m))
    with pytest.raises(ref.ReferenceError, match="format version 9"):
        ref.load_bundle(str(tmp_path))
    m["format_version"], m["format"] = ref.BUNDLE_VERSION, "other"
    mp.write_text(json.dumps(m))
    with pytest.raises(ref.ReferenceError, match="not a TRIAGE calibration bundle"):
        ref.load_bundle(str(tmp_path))
    mp.write_text(orig)
    with open(tmp_path / "ensemble.safetensors", "ab") as f:
        f.write(b"  ")
    with pytest.raises(ref.ReferenceError, match="checksum"):
        ref.load_bundle(str(tmp_path))
    os.remove(mp)
    with pytest.raises(ref.ReferenceError, match="could not be read"):
        ref.load_bundle(str(tmp_path))
