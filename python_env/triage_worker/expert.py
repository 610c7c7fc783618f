"""A scripted expert for the lift task, from the clean simulator state.

Memoryless, so that it can label any state a student visits (DAgger): from the hand, the cube
and the target it picks a goal for the grasp site (hover above the cube, descend onto it, or
carry it to the target), a gripper command (close once the grasp site is at the cube's centre),
and turns the goal into joint targets by damped least squares on the site's Jacobian, plus the
gravity torque over the arm's stiffness, so that the soft PD drives reach where they are sent.
The 8-dim action follows the task's semantics (target = q_default + 0.5 a; a_7 < 0 closes).
"""

import mujoco
import numpy as np

from . import task

KP = 80.0  # the arm's joint stiffness (model: position actuators kp=80)
HOVER = 0.10  # m above the cube centre
ALIGN_XY = 0.012  # m: horizontal error under which the hand descends
GRASP_DIST = 0.012  # m: distance to the cube centre under which the gripper closes
CLOSED_FINGER = 0.0205  # m: finger opening at which the cube counts as held (cube half-width 0.02)
MAX_STEP = 0.06  # m: largest Cartesian step per control step
GAIN = 0.8  # fraction of the Cartesian error commanded per control step
VEL_DAMP = 0.05  # s: target offset against joint velocity (extra damping kp * VEL_DAMP)
DAMPING = 0.05
R_DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # site frame: z down, fingers close along y


def rotation_error(R, R_des):
    """Axis-angle-like error rotating R toward R_des (batched (n,3,3))."""
    return 0.5 * (np.cross(R[:, :, 0], R_des[:, 0]) + np.cross(R[:, :, 1], R_des[:, 1]) + np.cross(R[:, :, 2], R_des[:, 2]))


class Expert:
    """Labels states of a mujoco.batch simulation (see backends.MujocoBackend)."""

    def __init__(self, phys):
        self.phys = phys
        m = phys.model
        self.site = m.site("grasp").id
        self.hand_body = m.site_bodyid[self.site]

    def act(self):
        p = self.phys
        b = p.batch
        n = b.nsim
        qpos, qvel = p.qpos, p.qvel
        site_xpos = b.bind("site_xpos")[:, self.site]
        site_xmat = b.bind("site_xmat")[:, self.site].reshape(n, 3, 3)
        bias = b.bind("qfrc_bias")[:, : task.N_ARM]
        cube = qpos[:, task.CUBE_QPOS : task.CUBE_QPOS + 3]
        target = p.episode.target[:, :3]
        finger = qpos[:, 7]

        rel = cube - site_xpos
        dist = np.linalg.norm(rel, axis=1)
        dxy = np.linalg.norm(rel[:, :2], axis=1)
        close = dist < GRASP_DIST + 0.01 * (finger < 0.039)  # a little hysteresis once closing
        held = close & (finger < CLOSED_FINGER) & (finger > 0.012)
        # Height above the cube grows with the horizontal error: aligned, the hand descends onto
        # the cube; misaligned, it hovers (a continuous goal, no switching).
        lift = HOVER * np.clip((dxy - ALIGN_XY) / ALIGN_XY, 0.0, 1.0)
        goal = cube + lift[:, None] * np.array([0.0, 0.0, 1.0])
        goal = np.where(held[:, None], target, goal)
        err = GAIN * (goal - site_xpos)
        norm = np.linalg.norm(err, axis=1, keepdims=True)
        err = err * np.minimum(1.0, MAX_STEP / np.maximum(norm, 1e-9))
        rerr = rotation_error(site_xmat, R_DOWN)

        jacp, jacr = b.jac(np.full(n, self.hand_body), site_xpos)
        J = np.concatenate([jacp[:, :, : task.N_ARM], jacr[:, :, : task.N_ARM]], axis=1)  # (n,6,7)
        e = np.concatenate([err, 0.5 * rerr], axis=1)
        JJt = J @ np.transpose(J, (0, 2, 1)) + (DAMPING**2) * np.eye(6)
        dq = np.transpose(J, (0, 2, 1)) @ np.linalg.solve(JJt, e[:, :, None])
        q_des = qpos[:, : task.N_ARM] + dq[:, :, 0] + bias / KP - VEL_DAMP * qvel[:, : task.N_ARM]
        a = np.empty((n, task.ACT_DIM))
        a[:, : task.N_ARM] = (q_des - task.Q_DEFAULT[: task.N_ARM]) / task.ACTION_SCALE
        a[:, task.N_ARM] = np.where(close | held, -1.0, 1.0)
        return a.astype(np.float32)


def rollout(phys, n, seed, steps=task.EPISODE_STEPS, policy=None, mass=None, fric=None):
    """One batch of episodes; actions from `policy(obs)` if given, else the expert. Returns the
    observations, the expert's labels for every visited state, and the success flags."""
    ex = Expert(phys)
    ones = np.ones(n)
    obs, _, succ = phys.reset(n, seed, ones if mass is None else mass, ones if fric is None else fric)
    O, A = [], []
    for _ in range(steps):
        label = ex.act()
        O.append(obs)
        A.append(label)
        act = label if policy is None else policy(obs)
        obs, _, succ = phys.step(act)
    return np.concatenate(O), np.concatenate(A), succ
