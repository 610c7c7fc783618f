"""The lift-cube task on the mujoco backend: layout, resets, dynamics shifts, success, episodes."""

import copy
import io
import os
import struct

import mujoco
import numpy as np
import pytest

from triage_worker import backends, protocol, task


@pytest.fixture(scope="module")
def phys():
    return backends.make("mujoco", 2)


def test_layout_is_contiguous_and_36_wide():
    end = 0
    for _, start, width in task.LAYOUT:
        assert start == end
        end += width
    assert end == task.OBS_DIM == 36
    assert task.ACT_DIM == 8


def test_reset_observation_and_ranges(phys):
    n = 512
    obs, height, success = phys.reset(n, 11, np.ones(n), np.ones(n))
    assert obs.shape == (n, 36) and obs.dtype == np.float32
    # arm at its default pose, at rest
    assert np.allclose(obs[:, 0:9], 0.0, atol=1e-6)
    assert np.allclose(obs[:, 9:18], 0.0, atol=1e-6)
    cube = obs[:, 18:21]
    assert np.all(cube[:, 0] >= 0.4 - 1e-6) and np.all(cube[:, 0] <= 0.6 + 1e-6)
    assert np.all(np.abs(cube[:, 1]) <= 0.25 + 1e-6)
    assert np.allclose(cube[:, 2], 0.03, atol=1e-4)
    # the samples really spread over the ranges
    assert cube[:, 0].max() - cube[:, 0].min() > 0.15 and cube[:, 1].max() - cube[:, 1].min() > 0.4
    tgt = obs[:, 21:28]
    for j, (lo, hi) in enumerate(task.TARGET_RANGE):
        assert np.all(tgt[:, j] >= lo - 1e-6) and np.all(tgt[:, j] <= hi + 1e-6)
        assert tgt[:, j].max() - tgt[:, j].min() > 0.5 * (hi - lo)
    assert np.allclose(tgt[:, 3:], [1, 0, 0, 0])
    assert np.allclose(obs[:, 28:], 0.0)
    assert np.allclose(height, 0.03, atol=1e-4) and not success.any()


def test_same_seed_same_reset_other_seed_differs(phys):
    a, _, _ = phys.reset(8, 5, np.ones(8), np.ones(8))
    b, _, _ = phys.reset(8, 5, np.ones(8), np.ones(8))
    c, _, _ = phys.reset(8, 6, np.ones(8), np.ones(8))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_per_environment_mass_and_friction_applied(phys):
    n = 6
    mass = np.array([1.0, 2.0, 1.5, 5.0, 10.0, 1.0])
    fric = np.array([1.0, 1.0, 0.5, 1.5, 0.2, 1.0])
    phys.reset(n, 1, mass, fric)
    m0 = phys.model.body_mass[phys.cube_body]
    f0 = phys.model.geom_friction[phys.cube_geom, 0]
    assert np.allclose(phys.model_field("body_mass")[:, phys.cube_body], m0 * mass)
    assert np.allclose(phys.model_field("body_inertia")[:, phys.cube_body], phys.model.body_inertia[phys.cube_body] * mass[:, None])
    assert np.allclose(phys.model_field("geom_friction")[:, phys.cube_geom, 0], f0 * fric)
    # other bodies untouched
    assert np.allclose(phys.model_field("body_mass")[:, phys.cube_body - 1], phys.model.body_mass[phys.cube_body - 1])


def test_mjx_takes_the_constants_mujoco_derives_from_each_environments_masses(phys):
    """MJX's batched model gets the constants mj_setConst derives from a cube's mass (the
    contacts' and the free joint's inverse weights, the subtree masses): the worker's
    derived_constants against what mujoco.batch's set_const gives each simulation, on random
    masses and servo gains; and every field set_const changes is among them or unread by the
    step."""
    rng = np.random.default_rng()
    n = 7
    mass = np.round(rng.uniform(0.3, 12.0, n), 1)
    mass[3] = mass[1]  # a repeated scale takes the same constants
    phys.reset(n, 1, mass, np.ones(n), gain=rng.uniform(0.5, 2.0, n))
    got = backends.derived_constants(phys.model, mass, phys.cube_body)
    for name in backends.DERIVED_FIELDS:
        want = phys.model_field(name)
        if want is None:  # set_const left it shared: every simulation has the model's own
            want = np.broadcast_to(getattr(phys.model, name), (n,) + getattr(phys.model, name).shape)
        assert got[name].shape == want.shape, name
        np.testing.assert_allclose(got[name], want, rtol=1e-12, atol=0, err_msg=name)
    assert not np.allclose(got["body_invweight0"][0], got["body_invweight0"][2]) or mass[0] == mass[2]
    # which fields mj_setConst writes for a heavier cube, found by comparing the model before and after
    m = copy.copy(phys.model)
    m.body_mass[phys.cube_body] *= 10.0
    m.body_inertia[phys.cube_body] *= 10.0
    before = {k: np.array(getattr(m, k)) for k in dir(m) if isinstance(getattr(m, k, None), np.ndarray)}
    mujoco.mj_setConst(m, mujoco.MjData(m))
    changed = {k for k, v in before.items() if not np.array_equal(v, getattr(m, k))}
    assert "body_invweight0" in changed
    assert changed <= set(backends.DERIVED_FIELDS) | {"dof_M0", "light_poscom0"}, changed


def test_free_fall_is_mass_independent(phys):
    # Drop the cube from 10 cm: a 5x heavier cube falls the same way.
    n = 2
    phys.reset(n, 1, np.array([1.0, 5.0]), np.ones(n))
    phys.set_cube([0, 1], np.array([[0.5, 0.0, 0.13], [0.5, 0.0, 0.13]]))
    for _ in range(5):
        obs, h, _ = phys.step(np.zeros((n, 8), dtype=np.float32))
    assert abs(h[0] - h[1]) < 1e-3 and h[0] < 0.13


def test_gravity_scale_multiplies_a_free_falling_cubes_acceleration(phys):
    # a cube dropped from rest falls z0 - z = g_eff dt^2 n(n + 1) / 2 after n substeps of the
    # semi-implicit integrator: proportional to the gravity it feels, so x2 gravity, x2 the drop
    n = 3
    phys.reset(n, 1, np.array([1.0, 1.0, 4.0]), np.ones(n), gravity=np.array([1.0, 2.0, 2.0]))
    phys.set_cube([0, 1, 2], np.array([[0.5, 0.0, 0.3]] * n))
    phys.step(np.zeros((n, 8), dtype=np.float32))
    drop = 0.3 - phys.qpos[:, task.CUBE_QPOS + 2]
    assert drop[0] > 1e-3
    assert abs(drop[1] / drop[0] - 2.0) < 1e-6 and abs(drop[2] / drop[0] - 2.0) < 1e-6, drop
    # nominal gravity: the drop of free fall at 9.81 m/s^2 over one control step
    dt, k = phys.model.opt.timestep, task.SUBSTEPS
    assert abs(drop[0] - 9.81 * dt * dt * k * (k + 1) / 2) < 1e-6, drop[0]


def test_actuator_gain_scales_the_arms_servos(phys):
    n = 3
    gain = np.array([0.5, 1.0, 2.0])
    phys.reset(n, 1, np.ones(n), np.ones(n), gain=gain)
    kp = phys.model.actuator_gainprm[:7, 0]
    assert np.allclose(phys.model_field("actuator_gainprm")[:, :7, 0], kp[None, :] * gain[:, None])
    assert np.allclose(phys.model_field("actuator_biasprm")[:, :7, 1:3], phys.model.actuator_biasprm[None, :7, 1:3] * gain[:, None, None])
    # the gripper is left alone
    assert np.allclose(phys.model_field("actuator_gainprm")[:, 7, 0], phys.model.actuator_gainprm[7, 0])
    # a stiffer servo follows the same command faster
    a = np.zeros((n, 8), dtype=np.float32)
    a[:, 0] = 1.0
    for _ in range(3):
        obs, _, _ = phys.step(a)
    q = obs[:, 0]
    assert q[0] < q[1] < q[2], q


def test_starts_beyond_the_training_range():
    rng = np.random.default_rng()
    n = 2000
    cube, _ = task.sample_reset(n, int(rng.integers(0, 1 << 30)), np.arange(n))
    for s in [1.5, 2.0, 3.0]:
        far = task.beyond_training_range(cube, np.full(n, s))
        for j, (lo, hi) in enumerate(task.CUBE_XY_RANGE):
            off = far[:, j] - task.CUBE_REST[j]
            assert np.all((off < lo) | (off > hi)), "every cube is beyond the training range on each axis"
            assert np.all(np.abs(off) <= s * max(-lo, hi) + 1e-12)
            # the same side as its training start
            assert np.all(np.sign(off) == np.sign(cube[:, j] - task.CUBE_REST[j]))
        assert np.array_equal(far[:, 2], cube[:, 2])
    assert np.array_equal(task.beyond_training_range(cube, np.ones(n)), cube)
    # through the reset: a scale per environment
    c2, _ = task.sample_reset(4, 3, np.arange(4), np.array([1.0, 2.0, 1.0, 2.0]))
    c1, _ = task.sample_reset(4, 3, np.arange(4))
    assert np.array_equal(c2[[0, 2]], c1[[0, 2]]) and not np.array_equal(c2[[1, 3]], c1[[1, 3]])


def test_success_detection(phys):
    n = 4
    phys.reset(n, 2, np.ones(n), np.ones(n))
    phys.set_cube([1, 3], np.array([[0.5, 0.0, 0.35], [0.5, 0.1, 0.25]]))
    _, h, success = phys.step(np.zeros((n, 8), dtype=np.float32))
    assert list(success) == [0.0, 1.0, 0.0, 1.0]
    # the cube falls back, but success is the episode's highest height
    for _ in range(50):
        _, h, success = phys.step(np.zeros((n, 8), dtype=np.float32))
    assert h[1] < 0.2 and success[1] == 1.0 and success[0] == 0.0


def test_episode_length_and_moving_arm(phys):
    n = 16
    phys.reset(n, 3, np.ones(n), np.ones(n))
    rng = np.random.default_rng(0)
    for _ in range(task.EPISODE_STEPS):
        obs, _, _ = phys.step(rng.uniform(-1, 1, (n, 8)).astype(np.float32))
    assert phys.episode.step == task.EPISODE_STEPS == 250
    assert np.isfinite(obs).all()
    assert np.abs(obs[:, 0:7]).max() > 0.1, "random actions must move the arm"


def test_action_mapping():
    a = np.array([[1.0] * 7 + [-0.5], [0.0] * 7 + [0.0], [-10.0] * 7 + [0.3]])
    base = np.random.default_rng(0).uniform(-0.3, 0.3, (3, 7)) + task.Q_DEFAULT[:7]
    c, kept = task.action_to_ctrl(np, a, base, "absolute")
    assert np.array_equal(kept, base), "the absolute mode ignores the base"
    assert np.allclose(c[1, :7], task.Q_DEFAULT[:7])
    assert np.allclose(c[0, :7], np.clip(task.Q_DEFAULT[:7] + 0.5, task.ARM_LOW, task.ARM_HIGH))
    assert np.allclose(c[2, :7], np.clip(task.Q_DEFAULT[:7] - 5.0, task.ARM_LOW, task.ARM_HIGH))
    assert list(c[:, 7]) == [task.FINGER_CLOSED, task.FINGER_OPEN, task.FINGER_OPEN]
    # integral: the base moves by 0.05 a, the target sits 0.5 a beyond it (both clipped)
    c, nxt = task.action_to_ctrl(np, a, base, "integral")
    want_base = np.clip(base + 0.05 * a[:, :7], task.ARM_LOW, task.ARM_HIGH)
    assert np.allclose(nxt, want_base)
    assert np.allclose(c[:, :7], np.clip(want_base + 0.5 * a[:, :7], task.ARM_LOW, task.ARM_HIGH))
    assert list(c[:, 7]) == [task.FINGER_CLOSED, task.FINGER_OPEN, task.FINGER_OPEN]
    with pytest.raises(ValueError, match="integral, absolute"):
        task.check_action_mode("relative")


def test_integral_mode_holds_the_default_pose_and_sums_actions():
    # zero actions from the reset: the arm stays at rest at its default pose (the reset's
    # targets hold it against gravity), where the absolute mode sags under gravity
    held, sagged = backends.make("mujoco", 2, "integral"), backends.make("mujoco", 2, "absolute")
    n = 3
    for ph in (held, sagged):
        ph.reset(n, 1, np.ones(n), np.ones(n))
        for _ in range(50):
            obs, _, _ = ph.step(np.zeros((n, 8), np.float32))
        ph.final = obs
    assert np.abs(held.final[:, :7]).max() < 0.01, np.abs(held.final[:, :7]).max()
    assert np.abs(sagged.final[:, :7]).max() > 0.05
    # the base is the running sum of 0.05 a from the holding targets
    rng = np.random.default_rng(2)
    held.reset(n, 1, np.ones(n), np.ones(n))
    acts = rng.uniform(-0.5, 0.5, (10, n, 8)).astype(np.float32)
    for a in acts:
        held.step(a)
    want = held.ctrl0[:7] + 0.05 * acts[:, :, :7].astype(np.float64).sum(axis=0)
    assert np.allclose(held.base, want, atol=1e-5)
    assert np.allclose(held.ctrl[:, :7], want + 0.5 * acts[-1, :, :7], atol=1e-5)


def test_protocol_frames():
    buf = io.BytesIO()
    protocol.write_frame(buf, protocol.STEP, struct.pack("<I", 1) + np.zeros(8, "<f4").tobytes())
    buf.seek(0)
    kind, payload = protocol.read_frame(buf)
    assert kind == protocol.STEP and protocol.parse_step(payload, 8).shape == (1, 8)
    with pytest.raises(protocol.ProtocolError):
        protocol.parse_step(payload[:-1], 8)
    with pytest.raises(protocol.ProtocolError):
        protocol.read_frame(io.BytesIO(struct.pack("<I", 10) + b"abc"))
    with pytest.raises(protocol.ProtocolError):
        protocol.parse_reset(struct.pack("<IQ", 3, 1) + np.zeros(3, "<u8").tobytes() + np.ones(14, "<f4").tobytes())
    params = np.arange(15, dtype="<f4") + 1
    n, seed, episodes, p = protocol.parse_reset(struct.pack("<IQ", 3, 7) + np.array([4, 5, 6], "<u8").tobytes() + params.tobytes())
    assert (n, seed, list(episodes)) == (3, 7, [4, 5, 6])
    # per environment, in order: mass, friction, gravity, gain, init
    assert list(p["mass"]) == [1, 6, 11] and list(p["init"]) == [5, 10, 15]


def test_shared_file_frames(tmp_path):
    # the host's layout: actions, observations, heights, success flags (float32)
    n, od, ad = 3, 36, 8
    path = tmp_path / "shm.f32"
    rng = np.random.default_rng(5)
    actions = rng.standard_normal((n, ad)).astype("<f4")
    path.write_bytes(actions.tobytes() + bytes(4 * n * (od + 2)))
    shared = protocol.SharedArrays(str(path), od, ad)
    shared.remap()
    assert np.array_equal(protocol.parse_step_shm(struct.pack("<I", n), shared), actions)
    obs, height, success = rng.standard_normal((n, od)), rng.standard_normal(n), np.array([True, False, True])
    buf = io.BytesIO()
    protocol.obs_frame(buf, 7, 0.25, obs, height, success, shared)
    buf.seek(0)
    kind, payload = protocol.read_frame(buf)
    assert kind == protocol.OBS_SHM and struct.unpack("<IIf", payload) == (n, 7, 0.25)
    shared.buf.flush()
    raw = np.frombuffer(path.read_bytes(), "<f4")
    assert np.array_equal(raw[: n * ad], actions.ravel())
    assert np.array_equal(raw[n * ad : n * (ad + od)], obs.astype("<f4").ravel())
    assert np.array_equal(raw[n * (ad + od) :], np.concatenate([height.astype("<f4"), [1, 0, 1]]))
    # too small a file for the batch, and STEP_SHM without a shared file, are errors
    with pytest.raises(protocol.ProtocolError):
        protocol.parse_step_shm(struct.pack("<I", n + 1), shared)
    with pytest.raises(protocol.ProtocolError):
        protocol.parse_step_shm(struct.pack("<I", n), None)
    # a file that is gone names the fallback
    gone = protocol.SharedArrays(str(tmp_path / "gone.f32"), od, ad)
    with pytest.raises(protocol.ProtocolError, match="--transport pipe"):
        gone.remap()


def test_host_memory_check_refuses_past_what_is_available(monkeypatch):
    per = 200 * 1024
    backends.check_host_memory(1000, per, "x", available=1000 * per)  # exactly fits
    with pytest.raises(MemoryError) as e:
        backends.check_host_memory(1001, per, "MuJoCo's simulations", available=1000 * per)
    msg = str(e.value)
    assert "1001 environments" in msg and "about 1000 fit" in msg and "MuJoCo's simulations" in msg
    monkeypatch.setattr(backends, "_proc_kb", lambda path, key: None)
    backends.check_host_memory(10**12, per, "x")  # MemAvailable unknown: not checked


def test_reset_over_host_memory_is_refused_before_allocating(phys, monkeypatch):
    per = phys.bytes_per_env()
    # at least the simulation's data buffer, and no more than a megabyte (measured: ~200 KiB)
    assert 20_000 < per < 1 << 20
    real = backends._proc_kb
    monkeypatch.setattr(backends, "_proc_kb", lambda path, key: 300 * per if key == "MemAvailable:" else real(path, key))
    n = 301
    with pytest.raises(MemoryError, match="about 300 fit"):
        phys.reset(n, 1, np.ones(n), np.ones(n))
    assert phys.batch is None and phys.episode is None
    with pytest.raises(RuntimeError, match="step before reset"):
        phys.step(np.zeros((n, task.ACT_DIM)))
    obs, _, _ = phys.reset(300, 1, np.ones(300), np.ones(300))
    assert obs.shape == (300, 36)


def test_mjx_reset_over_device_memory_is_refused_before_allocating(monkeypatch):
    # building the backend compiles nothing (put_model and the jit wrappers only), so this runs
    # on the CPU too; the device's figures are given, as a GPU's memory_stats() gives them
    ph = backends.make("mjx")
    per = ph.bytes_per_env()
    # at least two copies of the simulation's state (qpos alone is 16 floats), under a megabyte
    assert 2 * 8 * ph.model.nq < per < 1 << 20
    stats = {"bytes_limit": 1000 * per, "bytes_in_use": 700 * per}
    monkeypatch.setattr(backends, "_device_memory_stats", lambda jax: stats)
    n = 301
    with pytest.raises(MemoryError, match="about 300 fit") as e:
        ph.reset(n, 1, np.ones(n), np.ones(n))
    assert "GPU memory" in str(e.value) and "MJX" in str(e.value)
    assert ph.episode is None and ph.d is None
    with pytest.raises(RuntimeError, match="step before reset"):
        ph.step(np.zeros((n, task.ACT_DIM)))
    backends.check_device_memory(300, per, "x", stats)  # exactly fits
    backends.check_device_memory(10**9, per, "x", None)  # no figures (the CPU): not checked


def test_an_episode_starts_where_its_block_of_the_reset_stream_says():
    # episode e: draw e mod RESET_BLOCK of the stream seeded seed + e div RESET_BLOCK, whatever
    # the other episodes of the batch (the reference: each block drawn whole)
    rng = np.random.default_rng()
    seed = int(rng.integers(0, 1 << 40))
    b = task.RESET_BLOCK
    episodes = rng.permutation(3 * b)[: b + 7]
    cube, target = task.sample_reset(len(episodes), seed, episodes)
    blocks = [task.sample_reset(b, seed + k) for k in range(3)]
    for row, e in enumerate(episodes):
        c, t = blocks[e // b]
        assert np.array_equal(cube[row], c[e % b]) and np.array_equal(target[row], t[e % b])
    # a whole block is the stream's first RESET_BLOCK draws
    whole, _ = task.sample_reset(b, seed, np.arange(b, 2 * b))
    assert np.array_equal(whole, blocks[1][0])


def test_the_solver_budget_can_be_raised_and_bad_values_are_refused(monkeypatch):
    m = task.load_model()
    assert (m.opt.iterations, m.opt.ls_iterations) == (20, 8)
    monkeypatch.setenv("TRIAGE_SOLVER_ITERATIONS", "5,16")
    m = task.load_model()
    assert (m.opt.iterations, m.opt.ls_iterations) == (5, 16)
    for bad in ["20", "a,b", "0,8"]:
        monkeypatch.setenv("TRIAGE_SOLVER_ITERATIONS", bad)
        with pytest.raises(ValueError, match="TRIAGE_SOLVER_ITERATIONS"):
            task.load_model()


def test_the_handshake_names_the_model_file_and_the_solver_budget_in_effect(monkeypatch):
    import hashlib
    import re

    with open(task.MODEL_PATH, "rb") as f:
        raw = f.read()
    want_it = int(re.search(rb' iterations="(\d+)"', raw).group(1))
    want_ls = int(re.search(rb' ls_iterations="(\d+)"', raw).group(1))
    rec = task.handshake("mujoco", 1, task.load_model())["model"]
    assert rec == {"sha256": hashlib.sha256(raw).hexdigest(), "iterations": want_it, "ls_iterations": want_ls}
    monkeypatch.setenv("TRIAGE_SOLVER_ITERATIONS", "7,9")
    assert task.handshake("mujoco", 1, task.load_model())["model"]["iterations"] == 7
    assert task.handshake("mujoco", 1, task.load_model())["model"]["ls_iterations"] == 9


def test_what_native_code_prints_to_stdout_stays_off_the_frames():
    # the worker's frames go to a copy of descriptor 1, and descriptor 1 to stderr: a write to
    # fd 1 (as Warp's kernels print their warnings) must not land in the channel
    import subprocess
    import sys

    code = (
        "import os, sys\n"
        "from triage_worker import __main__ as w\n"
        "real = w.protocol.hello\n"
        "def hello(stream, info):\n"
        "    os.write(1, b'linesearch iterations limit reached\\n')\n"
        "    real(stream, info)\n"
        "w.protocol.hello = hello\n"
        "sys.exit(w.main(['--backend', 'mujoco']))\n"
    )
    p = subprocess.run([sys.executable, "-c", code], input=b"", capture_output=True, timeout=120, cwd=os.path.dirname(os.path.dirname(os.path.abspath(task.__file__))))
    frame = protocol.read_frame(io.BytesIO(p.stdout))
    assert frame is not None and frame[0] == protocol.HELLO, (p.stdout[:80], p.stderr[-300:])
    assert b"linesearch" in p.stderr


def test_a_cube_the_solver_throws_is_flagged_and_a_fast_real_one_is_not():
    """task.exploded against its closed form (displacement over a control step beyond
    MAX_CUBE_SPEED), and on MuJoCo's backend: a cube launched at 3x the bound is flagged after
    one control step, one at 0.4x (faster than anything the arm does) and one at rest are not."""
    from triage_worker import backends, task

    rng = np.random.default_rng()
    before = rng.standard_normal((500, 3))
    step = rng.uniform(0.0, 2.0, 500) * task.MAX_CUBE_SPEED * task.CONTROL_DT
    way = rng.standard_normal((500, 3))
    after = before + way / np.linalg.norm(way, axis=1, keepdims=True) * step[:, None]
    assert np.array_equal(task.exploded(np, before, after), step > task.MAX_CUBE_SPEED * task.CONTROL_DT)
    assert not task.exploded(np, before[:1], np.full((1, 3), np.nan))[0], "non-finite is caught as such"
    ph = backends.make("mujoco", nthread=1)
    n = 3
    ph.reset(n, 4, np.ones(n), np.ones(n))
    assert not ph.exploded.any()
    ph.qvel[1, task.CUBE_QVEL + 2] = 3.0 * task.MAX_CUBE_SPEED
    ph.qvel[2, task.CUBE_QVEL + 2] = 0.4 * task.MAX_CUBE_SPEED
    ph.step(np.zeros((n, task.ACT_DIM), np.float32))
    assert ph.exploded.tolist() == [False, True, False], ph.exploded
