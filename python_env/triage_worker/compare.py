"""MJX against MuJoCo: the same initial states and action sequences, joint and cube positions.

python -m triage_worker.compare --n 64 --steps 50 --out compare.json
"""

import argparse
import json
import time

import numpy as np

from . import backends, task


def run(name, n, steps, seed, actions, mass, fric):
    phys = backends.make(name)
    t = time.perf_counter()
    phys.reset(n, seed, mass, fric)
    qs = []
    for k in range(steps):
        phys.step(actions[k])
        q = phys.qpos if name == "mujoco" else np.asarray(phys.d.qpos, dtype=np.float64)
        qs.append(np.array(q[:, : task.CUBE_QPOS + 3], dtype=np.float64))
    return np.stack(qs), time.perf_counter() - t


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--out", default="compare.json")
    a = ap.parse_args(argv)
    rng = np.random.default_rng(a.seed)
    # A smooth random action sequence (a moving arm), gripper closing half way through.
    actions = np.cumsum(rng.normal(0, 0.1, (a.steps, a.n, task.ACT_DIM)), axis=0).clip(-1, 1).astype(np.float32)
    actions[: a.steps // 2, :, 7] = 1.0
    actions[a.steps // 2 :, :, 7] = -1.0
    mass = np.ones(a.n)
    fric = np.ones(a.n)
    qm, tm = run("mujoco", a.n, a.steps, a.seed, actions, mass, fric)
    qx, tx = run("mjx", a.n, a.steps, a.seed, actions, mass, fric)
    err = np.abs(qm - qx)
    per_step_joint = err[:, :, : task.N_ARM].max(axis=(1, 2))
    per_step_cube = err[:, :, task.CUBE_QPOS :].max(axis=(1, 2))
    res = {
        "n": a.n,
        "steps": a.steps,
        "seed": a.seed,
        "max_abs_arm_joint_rad": float(per_step_joint.max()),
        "max_abs_finger_m": float(err[:, :, task.N_ARM : task.N_JOINTS].max()),
        "max_abs_cube_pos_m": float(per_step_cube.max()),
        "arm_joint_err_at_steps": {str(k + 1): float(per_step_joint[k]) for k in (0, 9, 24, a.steps - 1) if k < a.steps},
        "cube_err_at_steps": {str(k + 1): float(per_step_cube[k]) for k in (0, 9, 24, a.steps - 1) if k < a.steps},
        "median_abs_arm_joint_rad_final": float(np.median(err[-1, :, : task.N_ARM])),
        "mujoco_seconds": tm,
        "mjx_seconds_incl_compile": tx,
    }
    with open(a.out, "w") as f:
        json.dump(res, f, indent=2)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
