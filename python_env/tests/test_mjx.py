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
