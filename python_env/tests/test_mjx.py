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


def test_device_transport_step_gives_the_host_steps_bits():
    """The device transport's step (actions from a device buffer, observation rows into one)
    against the host transports' step on the same actions, to the bit; a non-finite action makes
    its environment invalid with a zero row. Needs an NVIDIA GPU."""
    from triage_worker import backends, cuda_interop, task

    try:
        drv = cuda_interop.Driver()
    except cuda_interop.CudaError as e:
        pytest.skip(str(e))
    n = 16
    host, dev = backends.make("mjx"), backends.make("mjx")
    shared = cuda_interop.SharedBuffers.allocated(drv, n, task.OBS_DIM, task.ACT_DIM)
    dev.attach_shared(shared)
    mass, fric = np.linspace(0.5, 2.0, n), np.ones(n)
    obs0, h0, _ = host.reset(n, 11, mass, fric)
    dobs0, dh0, _ = dev.reset(n, 11, mass, fric)
    rows = np.zeros((n, task.OBS_DIM + 1), np.float32)
    drv.copy_to_host(rows, shared.obs_ptr)
    np.testing.assert_array_equal(rows[:, :task.OBS_DIM], obs0)
    rng = np.random.default_rng(5)
    for t in range(4):
        a = rng.uniform(-1, 1, (n, task.ACT_DIM)).astype(np.float32)
        if t == 2:
            a[3, 1] = np.nan
        obs, height, success = host.step(np.where(np.isfinite(a), a, 0.0).astype(np.float32) if t < 2 else a)
        drv.copy_from_host(shared.act_ptr, np.ascontiguousarray(a))
        flags = dev.step_shared()
        drv.copy_to_host(rows, shared.obs_ptr)
        if t < 2:
            np.testing.assert_array_equal(rows[:, :task.OBS_DIM], obs)
            np.testing.assert_array_equal(rows[:, task.OBS_DIM], height)
            assert np.array_equal(flags, success + 2.0), (flags, success)
        else:
            # environment 3 stepped on zero actions and is invalid for the rest of the episode
            assert flags[3] < 2 and np.all(rows[3] == 0.0)
            assert np.all(flags[np.arange(n) != 3] >= 2)
