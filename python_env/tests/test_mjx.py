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
            np.testing.assert_array_equal(r[:, :od], obs)
            np.testing.assert_array_equal(r[:, od], height)
            np.testing.assert_array_equal(heights, height)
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
