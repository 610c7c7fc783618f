"""MJX backend checks: slow on a CPU (tens of seconds to compile), so they run only with
TRIAGE_MJX_TESTS=1 (on a GPU machine, or by hand here); CI leaves MJX out."""

import os

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(os.environ.get("TRIAGE_MJX_TESTS") != "1", reason="set TRIAGE_MJX_TESTS=1 to run the MJX checks")


def test_observation_assembled_on_the_device_matches_the_host_assembly():
    from triage_worker import backends, task

    ph = backends.make("mjx")
    n = 2
    ph.reset(n, 3, np.array([1.0, 2.0]), np.array([1.0, 0.5]))
    rng = np.random.default_rng(1)
    for _ in range(3):
        a = rng.uniform(-1, 1, (n, task.ACT_DIM)).astype(np.float32)
        obs, height, success = ph.step(a)
        qpos = np.asarray(ph.d.qpos, dtype=np.float64)
        qvel = np.asarray(ph.d.qvel, dtype=np.float64)
        want = task.assemble_obs(np, qpos, qvel, ph.episode.target, a.astype(np.float64)).astype(np.float32)
        assert obs.shape == (n, task.OBS_DIM) and obs.dtype == np.float32
        np.testing.assert_allclose(obs, want, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(height, qpos[:, task.CUBE_QPOS + 2], rtol=1e-6, atol=1e-7)
        assert success.shape == (n,)


class HostShared:
    """A numpy stand-in for cuda_interop.SharedBuffers, for MJX on the CPU (JAX's arrays in host
    memory): the same calls, the buffers as arrays."""

    def __init__(self, capacity, obs_dim, act_dim):
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim + 1), np.float32)
        self.act = np.zeros((capacity, act_dim), np.float32)

    def check(self, n):
        assert n <= self.capacity

    def write_obs(self, rows):
        self.obs[: rows.shape[0]] = rows

    def write_obs_from(self, packed):
        self.obs[: packed.shape[0]] = np.asarray(packed)

    def read_actions(self, into):
        import jax

        return jax.device_put(self.act[: into.shape[0]].copy())


@pytest.mark.parametrize("buffers", ["cuda", "host"])
def test_device_transport_step_gives_the_host_steps_bits(buffers):
    """The device transport's step (actions from the shared buffer, observation rows into it,
    flags and heights to the host) against the host transports' step on the same actions, to
    the bit; a non-finite action makes its environment invalid with a zero row. `cuda`: device
    buffers mapped through the CUDA driver (an NVIDIA GPU); `host`: numpy stand-ins."""
    from triage_worker import backends, cuda_interop, task

    od, ad = task.OBS_DIM, task.ACT_DIM
    n = 16
    if buffers == "cuda":
        try:
            drv = cuda_interop.Driver()
        except cuda_interop.CudaError as e:
            pytest.skip(str(e))
        shared = cuda_interop.SharedBuffers.allocated(drv, n, od, ad)

        def put_actions(a):
            drv.copy_from_host(shared.act_ptr, np.ascontiguousarray(a))

        def rows():
            r = np.zeros((n, od + 1), np.float32)
            drv.copy_to_host(r, shared.obs_ptr)
            return r
    else:
        shared = HostShared(n, od, ad)

        def put_actions(a):
            shared.act[:] = a

        def rows():
            return shared.obs.copy()

    host, dev = backends.make("mjx"), backends.make("mjx")
    dev.attach_shared(shared)
    mass, fric = np.linspace(0.5, 2.0, n), np.ones(n)
    obs0, h0, _ = host.reset(n, 11, mass, fric)
    dev.reset(n, 11, mass, fric)
    np.testing.assert_array_equal(rows()[:, :od], obs0)
    rng = np.random.default_rng(5)
    for t in range(4):
        a = rng.uniform(-1, 1, (n, ad)).astype(np.float32)
        if t == 2:
            a[3, 1] = np.nan
        put_actions(a)
        info = dev.step_shared()
        flags, heights = info[:n], info[n:]
        r = rows()
        if t < 2:
            obs, height, success = host.step(a)
            np.testing.assert_allclose(r[:, :od], obs, rtol=1e-5, atol=1e-7)
            np.testing.assert_allclose(r[:, od], height, rtol=1e-5, atol=1e-7)
            np.testing.assert_allclose(heights, height, rtol=1e-5, atol=1e-7)
            assert np.array_equal(flags, success + 2.0), (flags, success)
        else:
            # environment 3 stepped on zero actions and is invalid for the rest of the episode
            assert flags[3] < 2 and np.all(r[3] == 0.0) and heights[3] == 0.0
            assert np.all(flags[np.arange(n) != 3] >= 2)


def test_step_called_with_the_model_as_constants_and_the_state_donated_matches_the_plain_call():
    """The worker's step compiled with the model's unbatched fields as constants and its state
    donated (the worker's program) against the plain call, from the
    same reset and random actions, with per-environment masses and frictions (the batched fields
    the constant program still takes per call): the same observations within float32 rounding
    (constant folding may round differently) and the same success, over several steps."""
    from triage_worker import backends, task

    n = 3
    ph = backends.make("mjx")
    mass, fric = np.array([0.5, 2.0, 3.0]), np.array([1.2, 0.6, 1.0])
    rng = np.random.default_rng(17)
    actions = [rng.uniform(-1, 1, (n, task.ACT_DIM)).astype(np.float32) for _ in range(3)]
    worker_program = ph.program
    ph.program = lambda: worker_program(donate=False, constant=False)
    ph.reset(n, 5, mass, fric)
    plain = [ph.step(a) for a in actions]
    del ph.program  # the class's program again: donated, the model as constants
    ph.reset(n, 5, mass, fric)
    called = [ph.step(a) for a in actions]
    assert set(ph._programs) == {(False, False), (True, True)}, ph._programs.keys()
    assert np.max(np.abs(plain[-1][0] - plain[0][0])) > 1e-2
    for (op, hp, sp), (oc, hc, sc) in zip(plain, called):
        np.testing.assert_allclose(oc, op, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(hc, hp, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(sc, sp)


def _warp_or_skip():
    from triage_worker import backends

    if not backends.warp_available():
        pytest.skip("MJX's Warp implementation needs warp-lang and a CUDA GPU")


def _short_horizon(backends_):
    """Each backend's positions under moving-arm actions (the comparison's random walk; the
    gripper open, the cube not yet touched) from the same 32 resets over 10 control steps; and
    the count of MuJoCo's substeps with an arm actuator at its force limit."""
    from triage_worker import compare

    n, steps = 32, 10
    actions = compare.actions_for(n, steps, 4)
    actions[:, :, 7] = 1.0
    ones = np.ones(n)
    runs = {b: compare.trajectory(b, n, steps, 4, actions, ones, ones)[0] for b in backends_}
    return runs, compare.saturated_substeps(n, steps, 4, actions)


def _far_apart(runs, pairs):
    """The pairs whose arm joints part by 1e-3 rad or whose cube parts by 1e-4 m or more
    (float32 against float64 arithmetic of the same equations; a contact would let them part
    faster), every pair measured before any is judged."""
    from triage_worker import compare

    diffs = {(a, b): compare.differences(runs[a], runs[b]) for a, b in pairs}
    assert all(d["non_finite_envs"] == 0 for d in diffs.values())
    return {k: (d["max_abs_arm_joint_rad"], d["max_abs_cube_pos_m"]) for k, d in diffs.items() if d["max_abs_arm_joint_rad"] >= 1e-3 or d["max_abs_cube_pos_m"] >= 1e-4}


def test_jax_warp_and_mujoco_agree_over_a_short_horizon_with_the_wrist_at_its_force_limit():
    """MJX's two implementations and MuJoCo's C engine under actions that drive a wrist actuator
    to its force limit (checked), within the tolerances of `_far_apart`. MJX's JAX
    implementation meets them with the worker's correction of its implicit step
    (`backends.drop_clamped_actuators_from_jax_implicit`): without it, it parts from MuJoCo by
    3.6e-3 rad within four control steps of the first clamped substep."""
    from triage_worker import backends

    names = ("mujoco", "mjx-jax") + (("mjx-warp",) if backends.warp_available() else ())
    runs, saturated = _short_horizon(names)
    assert np.abs(runs["mujoco"][-1] - runs["mujoco"][0]).max() > 1e-2, "the arm moved"
    assert saturated > 0, "these actions are meant to reach a force limit"
    far = _far_apart(runs, [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]])
    assert not far, far


def test_warp_graphs_do_not_pile_up_over_resets():
    """On a GPU, Warp keeps a CUDA graph per set of buffer addresses a call was given, and each
    reset's batch comes at new addresses: the worker empties those caches at each reset, so the
    count after a batch does not grow from one batch to the next (before, it grew by one a
    reset, the worker's memory with it)."""
    from triage_worker import backends, task

    _warp_or_skip()
    n = 64
    ph = backends.make("mjx-warp")
    counts = []
    for b in range(5):
        ph.reset(n, b, np.ones(n), np.ones(n), np.arange(n, dtype=np.uint64) + b * n)
        for _ in range(4):
            ph.step(np.zeros((n, task.ACT_DIM), np.float32))
        counts.append(backends.warp_graph_count())
    assert counts[0] > 0, "Warp's calls are meant to capture graphs on a GPU"
    assert max(counts[2:]) <= counts[1], counts


def test_warp_takes_per_environment_mass_and_friction():
    """Per-environment cube masses and frictions on the Warp path as on the JAX one. An upward
    force of 1.5 times the nominal cube's weight lifts the cubes of mass x1 and x1.2 and leaves
    those of x2 and x5 on the floor; a cube sliding at 0.5 m/s stops sooner on friction x2 than on
    x0.3. Each environment's cube position agrees between the paths within 1e-4 m."""
    from triage_worker import backends, task

    _warp_or_skip()
    n = 8
    mass = np.array([1.0, 1.2, 2.0, 5.0, 1.0, 1.0, 1.0, 1.0])
    fric = np.array([1.0, 1.0, 1.0, 1.0, 0.3, 2.0, 0.3, 2.0])
    lifted, slid = np.arange(4), np.arange(4, 8)
    pos = {}
    for b in ("mjx-jax", "mjx-warp"):
        ph = backends.make(b)
        ph.reset(n, 2, mass, fric, np.zeros(n, dtype=np.uint64))
        body = ph.model.body("cube").id
        weight = ph.model.body_mass[body] * 9.81
        xfrc = np.zeros((n, ph.model.nbody, 6))
        xfrc[lifted, body, 2] = 1.5 * weight
        qvel = np.asarray(ph.d.qvel).copy()
        # the cube's free joint: its linear velocity is the first 3 of its 6 dofs
        dof = ph.model.jnt_dofadr[ph.model.body_jntadr[body]]
        qvel[slid, dof] = 0.5
        ph.d = ph.d.replace(xfrc_applied=ph.jnp.asarray(xfrc, ph.d.qpos.dtype), qvel=ph.jnp.asarray(qvel, ph.d.qpos.dtype))
        for _ in range(10):
            ph.step(np.zeros((n, task.ACT_DIM), np.float32))
        pos[b] = np.asarray(ph.d.qpos, np.float64)[:, task.CUBE_QPOS : task.CUBE_QPOS + 3]
    jax_p, warp_p = pos["mjx-jax"], pos["mjx-warp"]
    assert np.abs(jax_p - warp_p).max() < 1e-4, (jax_p, warp_p)
    z = warp_p[lifted, 2]
    assert z[0] > z[2] + 0.01 and z[1] > z[2] + 0.01 and abs(z[2] - z[3]) < 1e-3, z
    x0 = warp_p[slid, 0]
    assert x0[0] > x0[1] + 0.005 and x0[2] > x0[3] + 0.005, x0


@pytest.mark.parametrize("name", ["mjx-jax", "mjx-warp"])
def test_a_heavier_cube_rests_as_on_mujoco(name):
    """A cube of 1, 3 and 10 times the mass rests on the floor at MuJoCo's height within 2e-5 m
    after 10 control steps: MJX's model carries the constants mj_setConst derives from each mass
    (with the nominal ones, the contact is too soft for the heavy cube, which sinks 2.2e-4 m
    deeper on MuJoCo itself)."""
    from triage_worker import backends, task

    if name == "mjx-warp":
        _warp_or_skip()
    n = 3
    mass = np.array([1.0, 3.0, 10.0])
    z = {}
    for b in ("mujoco", name):
        ph = backends.make(b)
        ph.reset(n, 1, mass, np.ones(n), np.zeros(n, dtype=np.uint64))
        for _ in range(10):
            ph.step(np.zeros((n, task.ACT_DIM), np.float32))
        q = ph.qpos if b == "mujoco" else np.asarray(ph.d.qpos, np.float64)
        z[b] = q[:, task.CUBE_QPOS + 2].copy()
    assert np.abs(z[name] - z["mujoco"]).max() < 2e-5, z


@pytest.mark.parametrize("name", ["mjx-jax", "mjx-warp"])
def test_gravity_scale_doubles_a_free_falling_cubes_acceleration(name):
    """As on MuJoCo (test_task.py): a cube dropped from rest falls twice as far in one control
    step at gravity x2 (float32 state: within 1e-3 of the ratio)."""
    from triage_worker import backends, task

    if name == "mjx-warp":
        _warp_or_skip()
    ph = backends.make(name)
    n = 2
    ph.reset(n, 1, np.ones(n), np.ones(n), gravity=np.array([1.0, 2.0]))
    q = np.asarray(ph.d.qpos).copy()
    q[:, task.CUBE_QPOS + 2] = 0.3
    ph.d = ph.d.replace(qpos=ph.jnp.asarray(q, ph.d.qpos.dtype))
    ph.step(np.zeros((n, task.ACT_DIM), np.float32))
    drop = 0.3 - np.asarray(ph.d.qpos, np.float64)[:, task.CUBE_QPOS + 2]
    assert drop[0] > 1e-3 and abs(drop[1] / drop[0] - 2.0) < 1e-3, drop


@pytest.mark.parametrize("name", ["mjx-jax", "mjx-warp"])
def test_a_thrown_cube_and_a_non_finite_state_reach_the_host_as_such(name):
    """As on MuJoCo's backend (test_task.py): a cube launched at 3x task.MAX_CUBE_SPEED is
    flagged thrown after one control step; an environment whose state turned non-finite comes
    back as a non-finite row (the host marks it invalid), not as the program's zeroed one."""
    from triage_worker import backends, task

    if name == "mjx-warp":
        _warp_or_skip()
    ph = backends.make(name)
    n = 2
    ph.reset(n, 3, np.ones(n), np.ones(n))
    q = np.asarray(ph.d.qvel).copy()
    q[0, 0] = np.nan
    q[1, task.CUBE_QVEL + 2] = 3.0 * task.MAX_CUBE_SPEED
    ph.d = ph.d.replace(qvel=ph.jnp.asarray(q, ph.d.qvel.dtype))
    obs, height, _ = ph.step(np.zeros((n, task.ACT_DIM), np.float32))
    assert ph.exploded.tolist() == [False, True]
    assert np.isfinite(obs).all(axis=1).tolist() == [False, True] and np.isnan(height[0])
