"""Physics backends behind one interface: MuJoCo's C engine (mujoco.batch), and MJX in either of
its implementations (JAX's, or MuJoCo Warp inside MJX).

Both keep the episode's bookkeeping (target command, previous action, highest cube height) in
`Episode` and assemble observations with `task.assemble_obs`.
"""

import copy
import os
import sys
import time

import mujoco
import mujoco.batch
import numpy as np

from . import task


class Episode:
    """Per-environment episode state shared by both backends."""

    def __init__(self, n, target):
        self.n = n
        self.step = 0
        self.target = target.astype(np.float64)
        self.prev_action = np.zeros((n, task.ACT_DIM))
        self.max_height = np.full(n, -np.inf)

    def observe(self, qpos, qvel):
        obs = task.assemble_obs(np, qpos, qvel, self.target, self.prev_action)
        return self.observed(obs.astype(np.float32), qpos[:, task.CUBE_QPOS + 2].astype(np.float32))

    def observed(self, obs, height):
        """(obs, height, success) from an observation assembled elsewhere (MJX: on the device)."""
        self.max_height = np.maximum(self.max_height, height)
        success = (self.max_height > task.SUCCESS_HEIGHT).astype(np.float32)
        return obs, height, success


def _proc_kb(path, key):
    """A "Key:  value kB" field of a Linux /proc file, in bytes; None where it cannot be read."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith(key):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _refuse_past(n, bytes_per_env, available, what, where):
    """MemoryError where `n` environments at `bytes_per_env` each exceed `available` bytes of
    `where`; the message names the sizes and how many environments fit."""
    need = n * bytes_per_env
    if available is None or need <= available:
        return
    fits = int(max(available, 0) // bytes_per_env)
    raise MemoryError(
        f"{n} environments need about {need / 2**30:.1f} GiB of {where} for {what} "
        f"(about {bytes_per_env / 1024:.0f} KiB each), and {max(available, 0) / 2**30:.1f} GiB is available; "
        f"about {fits} fit: use fewer environments per worker, or more machines"
    )


def check_host_memory(n, bytes_per_env, what, available=None):
    """Raises MemoryError, before anything is allocated, where `n` environments at
    `bytes_per_env` each would not fit in the memory Linux says is available without swapping
    (MemAvailable); the message names the sizes and how many environments fit. Nothing is
    checked where the figure cannot be read (not Linux)."""
    if available is None:
        available = _proc_kb("/proc/meminfo", "MemAvailable:")
    _refuse_past(n, bytes_per_env, available, what, "host memory")


def _device_memory_stats(jax):
    """JAX's figures for its first device's memory (bytes_limit, bytes_in_use), or None where the
    device gives none (the CPU)."""
    try:
        return jax.devices()[0].memory_stats()
    except Exception:  # a backend without the call
        return None


def check_device_memory(n, bytes_per_env, what, stats):
    """Raises MemoryError where `n` environments at `bytes_per_env` each would not fit in what
    JAX's allocator has left on the device (`stats`: its memory_stats(), bytes_limit less
    bytes_in_use); nothing is checked where the device gives no figures."""
    if not stats or "bytes_limit" not in stats:
        return
    available = stats["bytes_limit"] - stats.get("bytes_in_use", 0)
    _refuse_past(n, bytes_per_env, available, what, "GPU memory (JAX's pool)")


def _check_scales(n, mass_scale, friction_scale, gravity=None, gain=None, init=None):
    """The reset's per-environment scales as float64 arrays of n (gravity, gain and init 1
    where not given); each must be finite and positive."""
    out = []
    for name, v in [("mass", mass_scale), ("friction", friction_scale), ("gravity", gravity), ("gain", gain), ("init", init)]:
        v = np.ones(n) if v is None else np.asarray(v, dtype=np.float64).reshape(-1)
        if v.shape != (n,):
            raise ValueError(f"expected {n} {name} scales, got {v.shape}")
        if not (np.all(np.isfinite(v)) and np.all(v > 0)):
            raise ValueError(f"{name} scales must be finite and positive")
        out.append(v)
    return out


def gravity_forces(model, body_mass, gravity):
    """The forces that make gravity `gravity` times the model's on every body: (k - 1) m g on
    each body's centre of mass (MuJoCo's xfrc_applied), for N environments with their own body
    masses (N x nbody) and scales (N); N x nbody x 6."""
    f = np.zeros((body_mass.shape[0], model.nbody, 6))
    f[:, :, :3] = (gravity[:, None, None] - 1.0) * body_mass[:, :, None] * np.asarray(model.opt.gravity)[None, None, :]
    return f


# The model constants MuJoCo derives from the masses when it compiles a model (mj_setConst) that
# MJX's step reads: the constraint solver's regularisation scales each contact and joint row by
# its bodies' and dofs' inverse weights, so a cube of 10x the mass with the nominal weights
# is held by contacts 10x too soft. mj_setConst also writes dof_M0 and light_poscom0, which the
# step does not read.
DERIVED_FIELDS = ("body_subtreemass", "body_invweight0", "dof_invweight0", "actuator_acc0")
# every model field MJX's batched model takes per environment: the condition's own, then the
# constants derived from them
BATCHED_FIELDS = ("body_mass", "body_inertia", "geom_friction", "actuator_gainprm", "actuator_biasprm") + DERIVED_FIELDS


def derived_constants(model, mass_scale, cube_body):
    """DERIVED_FIELDS for environments whose cube has `mass_scale` times its mass and inertia,
    as MuJoCo's mj_setConst computes them (what mujoco.batch's set_const gives each
    simulation): a dict of arrays with a leading axis of len(mass_scale), one mj_setConst per
    distinct scale."""
    scales, which = np.unique(np.asarray(mass_scale, dtype=np.float64), return_inverse=True)
    per_scale = {name: [] for name in DERIVED_FIELDS}
    for k in scales:
        m = copy.copy(model)
        m.body_mass[cube_body] = model.body_mass[cube_body] * k
        m.body_inertia[cube_body] = model.body_inertia[cube_body] * k
        mujoco.mj_setConst(m, mujoco.MjData(m))
        for name in DERIVED_FIELDS:
            per_scale[name].append(np.array(getattr(m, name)))
    return {name: np.stack(v)[which] for name, v in per_scale.items()}


# the arm's seven position actuators: their gain (kp) and bias (-kp, -kv) scaled by `gain`
ARM_ACTUATORS = slice(0, task.N_ARM)


class MujocoBackend:
    """MuJoCo 4's mujoco.batch.Batch: N persistent simulations on a thread pool."""

    name = "mujoco"

    def __init__(self, nthread=0, action_mode=task.DEFAULT_ACTION_MODE):
        self.model = task.load_model()
        self.nthread = nthread
        self.action_mode = task.check_action_mode(action_mode)
        self.ctrl0 = task.reset_ctrl(self.model, self.action_mode)
        self.batch = None
        self.episode = None
        self.cube_body = self.model.body("cube").id
        self.cube_geom = self.model.geom("cube").id
        self._per_env = None

    def bytes_per_env(self):
        """Resident host bytes one simulation of mujoco.batch takes once stepped, measured once
        on a small batch (the growth of this process's resident memory, per simulation), plus
        the worker's own float64 arrays of an environment; at least the simulation's data
        buffer."""
        if self._per_env is None:
            probe = 64
            before = _proc_kb("/proc/self/status", "VmRSS:")
            b = mujoco.batch.Batch(self.model, probe, nthread=1, persistent=True)
            b.reset(keyframe=-1, stage=mujoco.mjtStage.mjSTAGE_NONE)
            b.forward()
            b.step(nstep=task.SUBSTEPS, stage=mujoco.mjtStage.mjSTAGE_VEL)
            after = _proc_kb("/proc/self/status", "VmRSS:")
            del b
            measured = 0 if before is None or after is None else max(0, after - before) // probe
            arrays = 8 * (4 * task.OBS_DIM + 4 * task.ACT_DIM + 8)
            self._per_env = max(measured, mujoco.MjData(self.model).nbuffer) + arrays
        return self._per_env

    def threads(self):
        return self.batch.nthread if self.batch is not None else self.nthread

    def reset(self, n, seed, mass_scale, friction_scale, episodes=None, gravity=None, gain=None, init=None):
        mass_scale, friction_scale, gravity, gain, init = _check_scales(n, mass_scale, friction_scale, gravity, gain, init)
        if self.batch is None or self.batch.nsim != n:
            # the old batch and its views go before the new one is made
            self.batch = self.qpos = self.qvel = self.ctrl = self.base = self.episode = None
            check_host_memory(n, self.bytes_per_env(), "MuJoCo's simulations")
            self.batch = mujoco.batch.Batch(self.model, n, nthread=self.nthread, persistent=True)
            self.qpos = self.batch.bind("qpos")
            self.qvel = self.batch.bind("qvel")
            self.ctrl = self.batch.bind("ctrl")
            self.base = self.batch.bind("userdata")
            self.xfrc = self.batch.bind("xfrc_applied")
        b = self.batch
        b.reset(keyframe=-1, stage=mujoco.mjtStage.mjSTAGE_NONE)
        body = b.body("cube")
        body.mass = (self.model.body_mass[self.cube_body] * mass_scale)[:, None]
        body.inertia = self.model.body_inertia[self.cube_body][None, :] * mass_scale[:, None]
        fr = np.tile(self.model.geom_friction[self.cube_geom], (n, 1))
        fr[:, 0] *= friction_scale
        b.geom("cube").friction = fr
        for a in range(self.model.nu)[ARM_ACTUATORS]:
            act = b.actuator(self.model.actuator(a).name)
            act.gainprm = self.model.actuator_gainprm[a][None, :] * np.where(np.arange(10) == 0, gain[:, None], 1.0)
            act.biasprm = self.model.actuator_biasprm[a][None, :] * np.where((np.arange(10) == 1) | (np.arange(10) == 2), gain[:, None], 1.0)
        b.set_const()
        cube, target = task.sample_reset(n, seed, episodes, init)
        self.qpos[:] = task.initial_qpos(self.model.qpos0, cube)
        self.qvel[:] = 0.0
        bm = np.tile(self.model.body_mass, (n, 1))
        bm[:, self.cube_body] *= mass_scale
        self.xfrc[:] = gravity_forces(self.model, bm, gravity)
        self.ctrl[:] = self.ctrl0
        self.base[:] = self.ctrl0[: task.N_ARM]
        b.forward()
        self.episode = Episode(n, target)
        self.exploded = np.zeros(n, bool)
        return self.episode.observe(self.qpos, self.qvel)

    def step(self, actions):
        ep = self.episode
        if ep is None:
            raise RuntimeError("step before reset")
        self.ctrl[:], self.base[:] = task.action_to_ctrl(np, actions.astype(np.float64), self.base, self.action_mode)
        cube = self.qpos[:, task.CUBE_QPOS:task.CUBE_QPOS + 3].copy()
        self.batch.step(nstep=task.SUBSTEPS, stage=mujoco.mjtStage.mjSTAGE_VEL)
        self.exploded = task.exploded(np, cube, self.qpos[:, task.CUBE_QPOS:task.CUBE_QPOS + 3])
        ep.prev_action = actions.astype(np.float64)
        ep.step += 1
        return ep.observe(self.qpos, self.qvel)

    def set_cube(self, ids, pos):
        """Places the cube of the given environments (tests)."""
        self.qpos[ids, task.CUBE_QPOS:task.CUBE_QPOS + 3] = pos
        self.batch.forward(ids)

    def model_field(self, name):
        """Per-simulation values of a model field (tests)."""
        return self.batch.expanded(name)


def _observed_steps(jnp, stepped):
    """The worker's two programs around a batched control step `stepped(m, d, actions)`:
    step_and_observe(m, d, actions, target) -> (d, packed rows) and the device transport's
    step_shared(m, d, actions, target, max_h, valid) -> (d, packed, max_h, valid, info)."""

    def step_and_observe(m, d, actions, target):
        # the observation and the cube height assembled on the device, in one array, so
        # that one transfer brings them to the host (not qpos and qvel, then numpy)
        d = stepped(m, d, actions)
        obs = task.assemble_obs(jnp, d.qpos, d.qvel, target, actions)
        height = d.qpos[:, task.CUBE_QPOS + 2:task.CUBE_QPOS + 3]
        return d, jnp.concatenate([obs, height], axis=1).astype(jnp.float32)

    def step_shared(m, d, actions, target, max_h, valid):
        # the device transport's step: the host's checks of the pipe transports done here
        # (an environment whose actions or state are not finite, or whose cube the solver threw
        # (task.exploded), is invalid for the episode, steps on zero actions and reports a zero
        # row), and the episode's success
        valid = valid & jnp.all(jnp.isfinite(actions), axis=1)
        actions = jnp.where(valid[:, None], actions, 0.0)
        cube = d.qpos[:, task.CUBE_QPOS:task.CUBE_QPOS + 3]
        d, packed = step_and_observe(m, d, actions, target)
        thrown = task.exploded(jnp, cube, d.qpos[:, task.CUBE_QPOS:task.CUBE_QPOS + 3])
        valid = valid & jnp.all(jnp.isfinite(packed), axis=1) & ~thrown
        packed = jnp.where(valid[:, None], packed, 0.0)
        max_h = jnp.maximum(max_h, packed[:, task.OBS_DIM].astype(max_h.dtype))
        success = valid & (max_h > task.SUCCESS_HEIGHT)
        flags = success.astype(jnp.float32) + 2.0 * valid.astype(jnp.float32) + 4.0 * thrown.astype(jnp.float32)
        # what crosses to the host on the device transport: the flags, then the heights
        info = jnp.concatenate([flags, packed[:, task.OBS_DIM]])
        return d, packed, max_h, valid, info

    return step_and_observe, step_shared


# MJX's Warp implementation allocates contacts and constraint rows up front: at most this many
# contacts per environment (the cube on the floor and between the pads: 8 + 2 x 8), pooled over
# the batch, and per environment 4 rows a contact (pyramidal friction cone, condim 3) and one per
# joint limit.
WARP_CONTACTS_PER_ENV = 32
WARP_ROWS_PER_ENV = 4 * WARP_CONTACTS_PER_ENV + 16


def warp_available():
    """Whether MJX's Warp implementation can run here: warp-lang installed and a CUDA GPU."""
    try:
        import warp  # noqa: F401
        import jax

        return any(d.platform == "gpu" for d in jax.devices())
    except Exception:  # noqa: BLE001 - not installed, or no CUDA device
        return False


def warp_graph_count():
    """The CUDA graphs Warp's JAX calls hold in their caches (MJX's Warp implementation on a
    GPU; the worker empties them at each reset); None where Warp is not loaded."""
    ffi = sys.modules.get("warp._src.jax.ffi")
    return None if ffi is None else sum(len(c.captures) for c in ffi._FFI_CALLABLE_REGISTRY.values())


def cache_dir(kind):
    """The persistent compilation cache of `kind` (xla, warp): $XDG_CACHE_HOME/triage/<kind>,
    ~/.cache/triage/<kind> by default."""
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    path = os.path.join(root, "triage", kind)
    os.makedirs(path, exist_ok=True)
    return path


def use_compilation_caches(jax):
    """XLA's compiled programs and Warp's kernels kept across runs, under the user's cache
    folder, so that a second run skips the compile."""
    jax.config.update("jax_compilation_cache_dir", cache_dir("xla"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    try:
        import warp

        warp.config.kernel_cache_dir = cache_dir("warp")
    except ImportError:
        pass


def drop_clamped_actuators_from_jax_implicit():
    """Makes MJX's JAX implementation integrate a force-clamped actuator as MuJoCo does. MuJoCo's
    implicitfast leaves an actuator whose force sits at its forcerange bound out of the velocity
    derivative (its force no longer depends on the velocity), and so does MuJoCo Warp; MJX's JAX
    implementation (mujoco-mjx 3.17.0) keeps it, and from the first clamped substep its
    trajectories leave MuJoCo's (3.6e-3 rad within four control steps, float64). This wraps
    MJX's derivative to take those actuators' terms out again; applied once per process."""
    from mujoco.mjx._src import derivative
    from mujoco.mjx._src.types import BiasType, DisableBit, DynType, GainType

    original = derivative.deriv_smooth_vel
    if getattr(original, "drops_clamped_actuators", False):
        return
    import jax.numpy as jp

    def deriv_smooth_vel(m, d):
        qderiv = original(m, d)
        if qderiv is None or m.opt.disableflags & DisableBit.ACTUATION or not np.any(m.actuator_forcelimited):
            return qderiv
        # the velocity gain each actuator added (affine bias and gain terms), kept only where clamped
        ctrl = d.ctrl.at[m.actuator_dyntype != DynType.NONE].set(d.act)
        vel = m.actuator_biasprm[:, 2] * (m.actuator_biastype == BiasType.AFFINE) + m.actuator_gainprm[:, 2] * (m.actuator_gaintype == GainType.AFFINE) * ctrl
        lo, hi = m.actuator_forcerange[:, 0], m.actuator_forcerange[:, 1]
        clamped = m.actuator_forcelimited & ((d.actuator_force <= lo) | (d.actuator_force >= hi))
        moment = d._impl.actuator_moment
        return qderiv - moment.T @ (moment * jp.where(clamped, vel, 0.0)[:, None])

    deriv_smooth_vel.drops_clamped_actuators = True
    derivative.deriv_smooth_vel = deriv_smooth_vel


class MjxBackend:
    """MJX: one jit-compiled, vmapped control step (a loop of 4 substeps) with per-environment masses
    and frictions as batched model fields, on JAX's implementation or on Warp's (`impl`:
    `jax`, `warp`, or `auto`, Warp's where warp-lang and a CUDA GPU are found)."""

    def __init__(self, nthread=0, action_mode=task.DEFAULT_ACTION_MODE, impl="auto"):
        mark = time.perf_counter()
        import jax
        import jax.numpy as jnp

        use_compilation_caches(jax)
        from mujoco import mjx

        # where the start-up goes, reported in the handshake: the imports, the GPU's start, the model's upload
        self.startup = {"imports_s": time.perf_counter() - mark}
        mark = time.perf_counter()
        jax.devices()
        if impl == "auto":
            impl = "warp" if warp_available() else "jax"
        self.startup["gpu_start_s"] = time.perf_counter() - mark
        if impl == "warp":
            import warp

            mark = time.perf_counter()
            warp.init()
            self.startup["warp_init_s"] = time.perf_counter() - mark
        if impl not in ("jax", "warp"):
            raise ValueError(f"unknown MJX implementation '{impl}': use jax or warp")
        if impl == "jax":
            drop_clamped_actuators_from_jax_implicit()
            # XLA multiplies float32 matrices in TF32 on an NVIDIA GPU by default: the arm's
            # joints then part from MuJoCo's by 1.16e-3 rad over the short-horizon test on an
            # H200 (tolerance 1e-3), and in full float32 the test passes there
            # (docs/method.md, "The physics backends")
            jax.config.update("jax_default_matmul_precision", "highest")
        self.impl = impl
        self.name = f"mjx-{impl}"
        self.jax, self.jnp, self.mjx = jax, jnp, mjx
        mark = time.perf_counter()
        self.model = task.load_model()
        self.mx = mjx.put_model(self.model, impl=impl)
        self.startup["model_upload_s"] = time.perf_counter() - mark
        self.cube_body = self.model.body("cube").id
        self.cube_geom = self.model.geom("cube").id
        self.episode = None
        self.n = None
        self.nthread = nthread
        self.action_mode = mode = task.check_action_mode(action_mode)
        ctrl0 = task.reset_ctrl(self.model, mode)
        self._per_env = None
        self._inits = {}

        def control_step(m, d, actions):
            ctrl, base = task.action_to_ctrl(jnp, actions, d.userdata, mode)
            d = d.replace(ctrl=ctrl, userdata=base)
            # a loop, not SUBSTEPS unrolled copies of the step: XLA compiles one copy (measured
            # on this 2-core CPU at N = 2: 27 s against 100 s unrolled)
            return jax.lax.fori_loop(0, task.SUBSTEPS, lambda _, dd: mjx.step(m, dd), d)

        stepped = jax.vmap(control_step, in_axes=(self._axes(), 0, 0))
        self.control = stepped  # (model, data, actions) -> data, for callers that jit it in their own step
        step_and_observe, step_shared = _observed_steps(jnp, stepped)
        self._step = jax.jit(step_and_observe)
        self._step_shared = step_shared

        # How the step is called: the state's buffers donated to the step, so that its output
        # reuses them instead of new ones; and the model's unbatched fields compiled into the
        # step as constants, so that a call passes only the batched ones (3 arrays, not the
        # model's 124, whose flattening and checks cost the host about 1 ms a call on the
        # critical path): together the engine's loop 9% faster on an H100
        # (docs/performance.md), the same decisions.
        self._programs = {}

        self.shared = None

        def init_for(n):
            # Warp's contact pool is sized for the batch: one program per batch size
            if impl == "warp":
                def blank(_m):
                    return mjx.make_data(self.model, impl="warp", naconmax=WARP_CONTACTS_PER_ENV * n, njmax=WARP_ROWS_PER_ENV)
            else:
                blank = mjx.make_data

            def init(m, qpos, xfrc):
                d = blank(m).replace(qpos=qpos, ctrl=jnp.asarray(ctrl0, dtype=qpos.dtype), userdata=jnp.asarray(ctrl0[: task.N_ARM], dtype=qpos.dtype), xfrc_applied=xfrc)
                return mjx.forward(m, d)

            return jax.jit(jax.vmap(init, in_axes=(self._axes(), 0, 0)))

        self._init_for = init_for

    def _init(self, mb, qpos, xfrc):
        n = qpos.shape[0]
        if n not in self._inits:
            self._inits[n] = self._init_for(n)
        return self._inits[n](mb, qpos, xfrc)

    def threads(self):
        return self.nthread

    def program(self, donate=True, constant=True):
        """The device transport's step program, jitted once per way of calling it:
        `call(d, actions, target, max_h, valid) -> (d, packed, max_h, valid, info)` on this
        episode's model. `donate` and `constant`: see __init__ (the plain call, both off, is
        the tests' reference). A donated state must not be used after the call."""
        key = (donate, constant)
        if key not in self._programs:
            fn = self._step_shared
            if constant:
                fn = self.with_constant_model(fn)
            self._programs[key] = self.jax.jit(fn, donate_argnums=(1,) if donate else ())
        jitted = self._programs[key]
        m = self.model_arg(constant)
        return lambda d, actions, target, max_h, valid: jitted(m, d, actions, target, max_h, valid)

    def with_constant_model(self, fn):
        """`fn(m, *rest)` as `f(fields, *rest)`: the model's unbatched fields closed over, so that
        jit compiles them in as constants, and only its per-environment ones passed (`fields`, as
        `model_arg(True)` gives them)."""
        base = self.mx
        return lambda fields, *rest: fn(base.tree_replace(fields), *rest)

    def model_arg(self, constant):
        """This episode's model as a program takes it: the per-environment fields for one built
        with `with_constant_model` (`constant`), else the whole batched model."""
        return self.fields if constant else self.mb

    def bytes_per_env(self):
        """A lower bound on the device bytes one environment takes: its mjx.Data twice (the
        step's input and its output are both live), its batched model fields, and its
        observation; XLA's scratch for the step comes on top. Traced from shapes once."""
        if self._per_env is None:
            jax = self.jax
            if self.impl == "warp":
                data = jax.eval_shape(lambda: self.mjx.make_data(self.model, impl="warp", naconmax=WARP_CONTACTS_PER_ENV, njmax=WARP_ROWS_PER_ENV))
            else:
                data = jax.eval_shape(self.mjx.make_data, self.mx)
            data_bytes = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(data))
            m = self.model
            fields = 8 * sum(getattr(m, f).size for f in BATCHED_FIELDS)
            self._per_env = 2 * data_bytes + fields + 4 * (task.OBS_DIM + 1)
        return self._per_env

    def _axes(self):
        axes = self.jax.tree_util.tree_map(lambda _: None, self.mx)
        return axes.tree_replace({name: 0 for name in BATCHED_FIELDS})

    def reset(self, n, seed, mass_scale, friction_scale, episodes=None, gravity=None, gain=None, init=None):
        jnp = self.jnp
        mass_scale, friction_scale, gravity, gain, init = _check_scales(n, mass_scale, friction_scale, gravity, gain, init)
        # the old batch goes before the new one is made
        self.d = self.mb = self.fields = self.episode = None
        if self.impl == "warp":
            # On a GPU, Warp replays a CUDA graph per set of buffer addresses a call was given,
            # and keeps the last 32 a call: a new batch's buffers are new addresses, so each
            # reset added a graph that no later step replays (the worker grew 8% over 20
            # batches to a plateau, docs/reliability.md). The old batch's graphs go with it.
            import warp

            warp.clear_jax_callable_graph_cache()
        stats = _device_memory_stats(self.jax)
        per, what = self.bytes_per_env(), "MJX's simulations"
        if stats:
            check_device_memory(n, per, what, stats)
        else:  # JAX on the CPU: its arrays live in host memory
            check_host_memory(n, per, what)
        bm = np.tile(self.model.body_mass, (n, 1))
        bm[:, self.cube_body] *= mass_scale
        bi = np.tile(self.model.body_inertia, (n, 1, 1))
        bi[:, self.cube_body] *= mass_scale[:, None]
        gf = np.tile(self.model.geom_friction, (n, 1, 1))
        gf[:, self.cube_geom, 0] *= friction_scale
        gp = np.tile(self.model.actuator_gainprm, (n, 1, 1))
        gp[:, ARM_ACTUATORS, 0] *= gain[:, None]
        bp = np.tile(self.model.actuator_biasprm, (n, 1, 1))
        bp[:, ARM_ACTUATORS, 1:3] *= gain[:, None, None]
        self.fields = {
            "body_mass": jnp.asarray(bm),
            "body_inertia": jnp.asarray(bi),
            "geom_friction": jnp.asarray(gf),
            "actuator_gainprm": jnp.asarray(gp),
            "actuator_biasprm": jnp.asarray(bp),
        }
        # the constants MuJoCo derives from these masses, as its own backend's set_const does
        for name, v in derived_constants(self.model, mass_scale, self.cube_body).items():
            self.fields[name] = jnp.asarray(v)
        self.mb = self.mx.tree_replace(self.fields)
        cube, target = task.sample_reset(n, seed, episodes, init)
        qpos = jnp.asarray(task.initial_qpos(self.model.qpos0, cube))
        self.d = self._init(self.mb, qpos, jnp.asarray(gravity_forces(self.model, bm, gravity), dtype=qpos.dtype))
        self.n = n
        self.episode = Episode(n, target)
        self.exploded = np.zeros(n, bool)
        self.target = jnp.asarray(target, dtype=self.d.qpos.dtype)
        obs, height, success = self.episode.observe(np.asarray(self.d.qpos, dtype=np.float64), np.asarray(self.d.qvel, dtype=np.float64))
        self.all_valid = jnp.ones(n, bool)
        self.max_h = jnp.asarray(height, self.d.qpos.dtype)
        if self.shared is not None:
            self._reset_shared(obs, height)
        return obs, height, success

    def attach_shared(self, shared):
        """Steps on the device transport's buffers (a cuda_interop.SharedBuffers) from now on."""
        self.shared = shared

    def _reset_shared(self, obs, height):
        """The reset's observation into the shared buffer, and the device-side episode state."""
        jnp = self.jnp
        n = obs.shape[0]
        if self.d.qpos.dtype != jnp.float32:
            raise ValueError(f"the device transport carries float32, and MJX runs in {self.d.qpos.dtype} here (unset JAX_ENABLE_X64)")
        self.shared.check(n)
        rows = np.ascontiguousarray(np.concatenate([obs, height[:, None]], axis=1), dtype=np.float32)
        self.shared.write_obs(rows)
        self.valid = jnp.asarray(np.all(np.isfinite(rows), axis=1))
        self.act_in = self.jax.device_put(np.zeros((n, task.ACT_DIM), np.float32))

    def step_shared(self):
        """One control step on the actions in the shared buffer; the observation rows go to the
        shared buffer, and to the host only each environment's flags (1 success, 2 valid), then
        its cube height (one float32 array of 2n)."""
        ep = self.episode
        if ep is None or self.shared is None:
            raise RuntimeError("step before reset" if ep is None else "no shared buffers")
        self.act_in = self.shared.read_actions(self.act_in)
        self.d, packed, self.max_h, self.valid, info = self.program()(self.d, self.act_in, self.target, self.max_h, self.valid)
        info.copy_to_host_async()
        self.shared.write_obs_from(packed)
        ep.step += 1
        return np.asarray(info)

    def step(self, actions):
        ep = self.episode
        if ep is None:
            raise RuntimeError("step before reset")
        dtype = self.d.qpos.dtype
        # the device transport's program, its validity and success left to the host here: both
        # transports then step one compiled program, to the bit
        self.d, packed, _, _, info = self.program()(self.d, self.jnp.asarray(actions, dtype=dtype), self.target, self.max_h, self.all_valid)
        # the observation's copy to the host queued behind the step at once, not when numpy
        # asks for it below
        packed.copy_to_host_async()
        info.copy_to_host_async()
        ep.prev_action = actions.astype(np.float64)
        ep.step += 1
        packed = np.asarray(packed)
        # (the flags from the copy already on its way, not a slice taken on the device)
        flags = np.asarray(info)[: self.n].astype(np.int32)
        self.exploded = (flags & 4) != 0
        obs, height = packed[:, :task.OBS_DIM], packed[:, task.OBS_DIM]
        # the program zeroes a non-finite environment's row; the host learns of it as on
        # MuJoCo's backend, from a non-finite row, and marks the environment invalid
        broken = (flags & 6) == 0
        if broken.any():
            obs, height = obs.copy(), height.copy()
            obs[broken], height[broken] = np.nan, np.nan
        return ep.observed(obs, height)


BACKENDS = {
    "mujoco": MujocoBackend,
    "mjx": MjxBackend,
    "mjx-jax": lambda nthread, mode: MjxBackend(nthread, mode, impl="jax"),
    "mjx-warp": lambda nthread, mode: MjxBackend(nthread, mode, impl="warp"),
}


def make(name, nthread=0, action_mode=task.DEFAULT_ACTION_MODE):
    """A physics backend by name: mujoco, mjx (Warp's implementation where warp-lang and a CUDA
    GPU are found, else JAX's), mjx-jax or mjx-warp."""
    if name not in BACKENDS:
        raise ValueError(f"unknown physics backend '{name}': use one of {', '.join(BACKENDS)}")
    return BACKENDS[name](nthread, action_mode)


def timed(fn, *args):
    t = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t
