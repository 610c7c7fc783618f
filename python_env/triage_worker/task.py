"""The lift-cube task: constants, observation assembly, resets and action mapping.

Everything here is written against an array module `xp` (numpy or jax.numpy), so both physics
backends assemble observations with the same code.
"""

import os

import numpy as np

MODEL_PATH = os.path.join(os.path.dirname(__file__), "model", "panda_lift.xml")


def load_model():
    """The task's MuJoCo model. `TRIAGE_SOLVER_ITERATIONS=I,L` overrides the model's solver
    iterations and line-search iterations (20 and 8): to measure whether the solver's budget
    changes an outcome (docs/performance.md)."""
    import mujoco

    m = mujoco.MjModel.from_xml_path(MODEL_PATH)
    override = os.environ.get("TRIAGE_SOLVER_ITERATIONS")
    if override:
        try:
            it, ls = (int(v) for v in override.split(","))
        except ValueError:
            raise ValueError(f"TRIAGE_SOLVER_ITERATIONS={override!r}: give two positive integers, iterations and line-search iterations, e.g. 20,20") from None
        if it < 1 or ls < 1:
            raise ValueError(f"TRIAGE_SOLVER_ITERATIONS={override!r}: both counts must be at least 1")
        m.opt.iterations, m.opt.ls_iterations = it, ls
    return m


def model_record(m):
    """The task model `m` (as `load_model` gave it) for the host: the model file's sha256 and the
    solver's iteration counts in effect. The host keeps it in a calibration bundle and refuses a
    worker with another."""
    import hashlib

    with open(MODEL_PATH, "rb") as f:
        sha = hashlib.sha256(f.read()).hexdigest()
    return {"sha256": sha, "iterations": int(m.opt.iterations), "ls_iterations": int(m.opt.ls_iterations)}


OBS_DIM = 36
ACT_DIM = 8
N_ARM = 7
N_JOINTS = 9  # 7 arm + 2 fingers
SUBSTEPS = 4  # 4 x 5 ms = 20 ms: 50 Hz control
TIMESTEP = 0.005  # s, the model's physics step
CONTROL_DT = SUBSTEPS * TIMESTEP
EPISODE_STEPS = 250
ACTION_SCALE = 0.5  # the absolute mode's offset: target = q_default + 0.5 a
INTEGRAL_P = 0.5  # the integral mode's offset: target = base + 0.5 a ...
INTEGRAL_I = 0.05  # ... with the base moved by 0.05 a (rad) each control step
# How the 7 arm actions set the joint targets (a policy's manifest names its mode):
# - "integral" (the default: the shipped policy's): target = base + INTEGRAL_P a, the base a running sum (base + INTEGRAL_I a each
#   step) from the targets that hold the default pose, so that the policy's feedback holds the
#   arm against gravity and a load without a feed-forward term, and a dampened action
#   (1 - alpha) a slows the motion instead of moving its end point;
# - "absolute" (the earlier policy's): target = q_default + 0.5 a, so that dampening pulls the
#   target toward the default pose.
ACTION_MODES = ("integral", "absolute")
DEFAULT_ACTION_MODE = "integral"
SUCCESS_HEIGHT = 0.2
# The fastest the cube can move in this scene, doubled: the larger of the hand's top speed (the
# Panda's 1.7 m/s) and a fall from the arm's highest reach (about 1.2 m: 4.9 m/s). A cube
# displaced faster than this over a control step was thrown by the solver, not by the arm (an
# unstable contact, such as a cube squeezed out of a low-friction grasp): the simulation has
# exploded there, and the environment is invalid for the rest of its episode.
MAX_CUBE_SPEED = 10.0  # m/s
CUBE_QPOS = 9  # the cube's free joint starts after the 9 robot joints
CUBE_QVEL = 9
CUBE_REST = np.array([0.5, 0.0, 0.03])
CUBE_XY_RANGE = ((-0.1, 0.1), (-0.25, 0.25))
TARGET_RANGE = ((0.4, 0.6), (-0.25, 0.25), (0.25, 0.5))
FINGER_OPEN = 0.04
FINGER_CLOSED = 0.0

# Isaac Lab's Franka default joint pose (7 arm joints, 2 fingers).
Q_DEFAULT = np.array([0.0, -0.569, 0.0, -2.810, 0.0, 3.037, 0.741, 0.04, 0.04])

# Observation layout: name, first index, width.
LAYOUT = [
    ("joint_pos_rel", 0, 9),
    ("joint_vel", 9, 9),
    ("cube_pos_base", 18, 3),
    ("target_command", 21, 7),
    ("prev_action", 28, 8),
]

# Arm joint ranges (for clipping targets).
ARM_LOW = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
ARM_HIGH = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])


def assemble_obs(xp, qpos, qvel, target, prev_action):
    """The 36-dim observation from the state (batched: leading dim N).

    Joint positions minus default (9), joint velocities (9), cube position in the robot base
    frame (3; the base is the world origin), target command (7), previous action (8).
    """
    q = qpos[:, :N_JOINTS] - xp.asarray(Q_DEFAULT, dtype=qpos.dtype)
    dq = qvel[:, :N_JOINTS]
    cube = qpos[:, CUBE_QPOS:CUBE_QPOS + 3]
    return xp.concatenate([q, dq, cube, target.astype(qpos.dtype), prev_action.astype(qpos.dtype)], axis=1)


def check_action_mode(mode):
    if mode not in ACTION_MODES:
        raise ValueError(f"unknown action mode '{mode}': use one of {', '.join(ACTION_MODES)}")
    return mode


def reset_ctrl(model, mode):
    """The controls at reset (8), the gripper open. The arm's targets: the default pose in the
    absolute mode (a zero action); in the integral mode the targets that hold the arm at its
    default pose against gravity (the default pose plus the gravity torque over the drives'
    stiffness), so that an episode starts at rest and a zero action keeps it there."""
    import mujoco

    arm = Q_DEFAULT[:N_ARM].copy()
    if mode == "integral":
        d = mujoco.MjData(model)
        d.qpos[:N_JOINTS] = Q_DEFAULT
        mujoco.mj_forward(model, d)
        arm += d.qfrc_bias[:N_ARM] / model.actuator_gainprm[:N_ARM, 0]
    return np.concatenate([arm, [FINGER_OPEN]])


def action_to_ctrl(xp, actions, base, mode):
    """Maps actions (..., 8) to actuator controls and the next base (..., 7). Arm targets,
    clipped to the joint range: in the "integral" mode the base moves to `base + 0.05 a`
    (clipped too) and the target is `base + 0.5 a`; in the "absolute" mode the target is
    `q_default + 0.5 a` and the base stays the default pose. Gripper open (0.04) for a >= 0,
    closed (0.0) for a < 0."""
    arm_a = actions[..., :N_ARM]
    if mode == "integral":
        base = xp.clip(base + INTEGRAL_I * arm_a, ARM_LOW, ARM_HIGH)
        arm = xp.clip(base + INTEGRAL_P * arm_a, ARM_LOW, ARM_HIGH)
    else:
        arm = xp.clip(xp.asarray(Q_DEFAULT[:N_ARM]) + ACTION_SCALE * arm_a, ARM_LOW, ARM_HIGH)
    grip = xp.where(actions[..., N_ARM:N_ARM + 1] >= 0.0, FINGER_OPEN, FINGER_CLOSED)
    return xp.concatenate([arm, grip], axis=-1), base


# Episode e of a run starts from draw e mod RESET_BLOCK of the reset stream seeded
# seed + e div RESET_BLOCK, so an episode's start does not depend on how many environments run
# at once or which other episodes share its batch.
RESET_BLOCK = 500


def _sample_block(n, seed):
    """The first n draws of the reset stream seeded `seed`: cube positions and target commands."""
    rng = np.random.default_rng(seed)
    cube = np.tile(CUBE_REST, (n, 1))
    cube[:, 0] += rng.uniform(*CUBE_XY_RANGE[0], size=n)
    cube[:, 1] += rng.uniform(*CUBE_XY_RANGE[1], size=n)
    target = np.zeros((n, 7))
    for j, (lo, hi) in enumerate(TARGET_RANGE):
        target[:, j] = rng.uniform(lo, hi, size=n)
    target[:, 3] = 1.0  # orientation quaternion (1, 0, 0, 0)
    return cube, target


def beyond_training_range(cube, scale):
    """Out-of-distribution starts: each cube's offset from the rest position along x and y,
    a fraction u in [-1, 1] of the training range's half-width, moved out to (1 + |u| (s - 1))
    half-widths on its side, so that scale s > 1 puts every cube beyond the training range on
    both axes, up to s half-widths (s = 1: the training start). `cube`: N x 3, `scale`: N."""
    cube = np.array(cube, dtype=np.float64)
    scale = np.asarray(scale, dtype=np.float64).reshape(-1)
    for j, (lo, hi) in enumerate(CUBE_XY_RANGE):
        half, mid = (hi - lo) / 2.0, (hi + lo) / 2.0
        u = (cube[:, j] - CUBE_REST[j] - mid) / half
        far = scale > 1.0
        cube[far, j] = CUBE_REST[j] + mid + np.sign(u[far]) * half * (1.0 + np.abs(u[far]) * (scale[far] - 1.0))
    return cube


def sample_reset(n, seed, episodes=None, init_scale=None):
    """Initial cube positions (N x 3) and target commands (N x 7): of the given episodes (the
    host's runs), or without them the first n draws of the stream seeded `seed`; `init_scale`
    (N, 1 = the training range) moves the cubes beyond the training range
    (`beyond_training_range`)."""
    if init_scale is not None:
        cube, target = sample_reset(n, seed, episodes)
        return beyond_training_range(cube, init_scale), target
    if episodes is None:
        return _sample_block(n, seed)
    episodes = np.asarray(episodes, dtype=np.uint64).reshape(-1)
    cube = np.zeros((episodes.size, 3))
    target = np.zeros((episodes.size, 7))
    blocks = episodes // RESET_BLOCK
    for b in np.unique(blocks):
        rows = np.nonzero(blocks == b)[0]
        c, t = _sample_block(RESET_BLOCK, (seed + int(b)) % (1 << 64))
        at = (episodes[rows] % RESET_BLOCK).astype(np.int64)
        cube[rows], target[rows] = c[at], t[at]
    return cube, target


def initial_qpos(model_qpos0, cube):
    """Full qpos (N x nq): the arm at its default pose, the cube resting at `cube`."""
    n = cube.shape[0]
    qpos = np.tile(model_qpos0, (n, 1))
    qpos[:, :N_JOINTS] = Q_DEFAULT
    qpos[:, CUBE_QPOS:CUBE_QPOS + 3] = cube
    qpos[:, CUBE_QPOS + 3:CUBE_QPOS + 7] = [1.0, 0.0, 0.0, 0.0]
    return qpos


def handshake(backend, nthread, model, transport="pipe", action_mode=DEFAULT_ACTION_MODE):
    """The worker's self-description, sent as the first frame; `model` is the MuJoCo model the
    backend steps."""
    from . import PROTOCOL_VERSION

    return {
        "protocol": PROTOCOL_VERSION,
        "task": "franka_lift_cube",
        "backend": backend,
        "threads": nthread,
        "obs_dim": OBS_DIM,
        "act_dim": ACT_DIM,
        "layout": [{"name": n, "start": s, "width": w} for n, s, w in LAYOUT],
        "substeps": SUBSTEPS,
        "timestep": TIMESTEP,
        "episode_steps": EPISODE_STEPS,
        "success_height": SUCCESS_HEIGHT,
        "action_mode": action_mode,
        "action_scale": INTEGRAL_P if action_mode == "integral" else ACTION_SCALE,
        "q_default": Q_DEFAULT.tolist(),
        "transport": transport,
        "model": model_record(model),
    }


def exploded(xp, before, after):
    """Per environment: the cube's centre moved faster than MAX_CUBE_SPEED over the control
    step from `before` to `after` (n x 3 positions; numpy or jax.numpy as `xp`). A non-finite
    position gives False: non-finite states are caught as such."""
    d = after - before
    return xp.sum(d * d, axis=1) > (MAX_CUBE_SPEED * CONTROL_DT) ** 2
