"""Physics backends against each other: the same initial states and action sequences, joint
and cube positions after each control step, each backend against the first.

python -m triage_worker.compare --backends mujoco,mjx-jax,mjx-warp --n 64 --steps 50 --out compare.json
"""

import argparse
import json
import time

import numpy as np

from . import backends, task


def trajectory(name, n, steps, seed, actions, mass, fric):
    """Positions (steps x n x the arm, fingers and cube's position) of backend `name` under
    `actions` from the reset of (seed, episodes 0..n), and the seconds it took (with MJX's
    compile)."""
    phys = backends.make(name)
    t = time.perf_counter()
    phys.reset(n, seed, mass, fric, np.arange(n, dtype=np.uint64))
    qs = []
    for k in range(steps):
        phys.step(actions[k])
        q = phys.qpos if name == "mujoco" else np.asarray(phys.d.qpos, dtype=np.float64)
        qs.append(np.array(q[:, : task.CUBE_QPOS + 3], dtype=np.float64))
    return np.stack(qs), time.perf_counter() - t


def saturated_substeps(n, steps, seed, actions):
    """How many substeps of MuJoCo's run of `trajectory` (the same reset and actions, nominal
    model) end with an arm actuator at its force limit: where MJX's JAX implementation, left to
    itself, integrates differently from MuJoCo (backends.drop_clamped_actuators_from_jax_implicit)."""
    import mujoco

    phys = backends.make("mujoco")
    phys.reset(n, seed, np.ones(n), np.ones(n), np.arange(n, dtype=np.uint64))
    m = phys.model
    limit = m.actuator_forcerange[: task.N_ARM]
    count = 0
    for i in range(n):
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:], d.ctrl[:], d.userdata[:] = phys.qpos[i], phys.qvel[i], phys.ctrl[i], phys.base[i]
        mujoco.mj_forward(m, d)
        base = phys.base[i : i + 1].copy()
        for k in range(steps):
            ctrl, base = task.action_to_ctrl(np, actions[k, i : i + 1].astype(np.float64), base, phys.action_mode)
            d.ctrl[:] = ctrl[0]
            for _ in range(task.SUBSTEPS):
                mujoco.mj_step(m, d)
                f = d.actuator_force[: task.N_ARM]
                count += int(np.any((f <= limit[:, 0] + 1e-9) | (f >= limit[:, 1] - 1e-9)))
    return count


def actions_for(n, steps, seed):
    """A smooth random action sequence (a moving arm), the gripper closing half way through."""
    rng = np.random.default_rng(seed)
    actions = np.cumsum(rng.normal(0, 0.1, (steps, n, task.ACT_DIM)), axis=0).clip(-1, 1).astype(np.float32)
    actions[: steps // 2, :, 7] = 1.0
    actions[steps // 2 :, :, 7] = -1.0
    return actions


def differences(ref, other):
    """The largest differences of `other` from `ref` per part, over all steps and per step."""
    err = np.abs(ref - other)
    joint = err[:, :, : task.N_ARM].max(axis=(1, 2))
    cube = err[:, :, task.CUBE_QPOS :].max(axis=(1, 2))
    steps = ref.shape[0]
    return {
        "max_abs_arm_joint_rad": float(joint.max()),
        "max_abs_finger_m": float(err[:, :, task.N_ARM : task.N_JOINTS].max()),
        "max_abs_cube_pos_m": float(cube.max()),
        "arm_joint_err_at_steps": {str(k + 1): float(joint[k]) for k in (0, 9, 24, steps - 1) if k < steps},
        "cube_err_at_steps": {str(k + 1): float(cube[k]) for k in (0, 9, 24, steps - 1) if k < steps},
        "non_finite_envs": int((~np.isfinite(other).all(axis=(0, 2))).sum()),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--backends", default="mujoco,mjx-jax", help="comma list; each is compared with the first")
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--out", default="compare.json")
    a = ap.parse_args(argv)
    names = a.backends.split(",")
    actions = actions_for(a.n, a.steps, a.seed)
    ones = np.ones(a.n)
    runs = {name: trajectory(name, a.n, a.steps, a.seed, actions, ones, ones) for name in names}
    ref = runs[names[0]][0]
    res = {
        "n": a.n,
        "steps": a.steps,
        "seed": a.seed,
        "reference": names[0],
        "seconds_incl_compile": {name: r[1] for name, r in runs.items()},
        "against_reference": {name: differences(ref, runs[name][0]) for name in names[1:]},
    }
    with open(a.out, "w") as f:
        json.dump(res, f, indent=2)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
