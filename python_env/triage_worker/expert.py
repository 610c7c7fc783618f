"""A scripted expert for the lift task, from the clean simulator state.

A feedback law in the task's "delta" action mode (each arm action an increment of the joint
target): from the hand, the cube and the target it picks a goal for the grasp site (hover above
the cube, descend onto it, or carry it to the target) and moves the joint targets a fraction of
the way there each control step, by damped least squares on the site's Jacobian, less a little
of the joint velocity (damping). The target so integrates the Cartesian error, so that the
gravity load and a slowed (dampened) action are made up by feedback, not by a feed-forward
term that a scaled action would cut. The gripper closes once the grasp site is at the cube and
stays closed while the cube is near (a latch on the previous action, which the observation
carries), so that one noisy reading does not open it.

Every label is a function of the observation's clean quantities (joint positions and
velocities, cube position, target, previous action), so that a student can learn it.
"""

import mujoco
import numpy as np

from . import task

HOVER = 0.10  # m above the cube centre
ALIGN_XY = 0.008  # m: horizontal error under which the hand descends all the way
ALIGN_BAND = 0.03  # m: over this much more horizontal error it rises to the hover height
GRASP_DIST = 0.012  # m: distance to the grasp point under which the gripper closes ...
GRASP_XY = 0.008  # m: ... with the hand's horizontal error under this
GRASP_DZ = -0.012  # m: the grasp point below the cube centre (the palm clears the top, the cube does not tip)
RELEASE_DIST = 0.06  # m: a closed gripper opens again only when the cube is this far
CLOSED_FINGER = 0.0215  # m: finger opening at which the cube counts as held (cube half-width 0.02)
MAX_STEP = 0.05  # m: largest Cartesian step toward the goal per control step
CARRY_STEP = 0.015  # m: the same while the cube is held (a gentle lift that does not shake it loose)
GAIN = 1.0  # fraction of the Cartesian error taken as the step toward the goal
P_GAIN = 6.0  # action per radian of the joint step toward the goal
VEL_DAMP = 0.3  # action per rad/s of joint velocity (damping: 0.5 x 0.3 x kp = 12 N m s/rad)
DAMPING = 0.05
NULL_GAIN = 0.1  # fraction of the distance to the default pose taken each step in the Jacobian's null space
R_DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # site frame: z down, fingers close along y


def rotation_error(R, R_des):
    """Axis-angle-like error rotating R toward R_des (batched (n,3,3))."""
    return 0.5 * (np.cross(R[:, :, 0], R_des[:, 0]) + np.cross(R[:, :, 1], R_des[:, 1]) + np.cross(R[:, :, 2], R_des[:, 2]))


class Expert:
    """Labels states of a mujoco.batch simulation (see backends.MujocoBackend) in the integral action mode."""

    def __init__(self, phys):
        if phys.action_mode != "integral":
            raise ValueError("the expert labels the integral action mode")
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
        cube = qpos[:, task.CUBE_QPOS : task.CUBE_QPOS + 3]
        target = p.episode.target[:, :3]
        finger = qpos[:, 7]
        was_closed = p.episode.prev_action[:, task.N_ARM] < 0.0

        rel = cube + np.array([0.0, 0.0, GRASP_DZ]) - site_xpos
        dist = np.linalg.norm(rel, axis=1)
        dxy = np.linalg.norm(rel[:, :2], axis=1)
        closed = np.where(was_closed, dist < RELEASE_DIST, (dist < GRASP_DIST) & (dxy < GRASP_XY))
        held = closed & (finger < CLOSED_FINGER)
        # Height above the cube grows with the horizontal error: aligned, the hand descends onto
        # the cube; misaligned, it hovers (a continuous goal, no switching).
        lift = HOVER * np.clip((dxy - ALIGN_XY) / ALIGN_BAND, 0.0, 1.0)
        goal = cube + (GRASP_DZ + lift[:, None]) * np.array([0.0, 0.0, 1.0])
        goal = np.where(held[:, None], target, goal)
        err = GAIN * (goal - site_xpos)
        norm = np.linalg.norm(err, axis=1, keepdims=True)
        cap = np.where(held, CARRY_STEP, MAX_STEP)[:, None]
        err = err * np.minimum(1.0, cap / np.maximum(norm, 1e-9))
        rerr = GAIN * rotation_error(site_xmat, R_DOWN)

        jacp, jacr = b.jac(np.full(n, self.hand_body), site_xpos)
        J = np.concatenate([jacp[:, :, : task.N_ARM], jacr[:, :, : task.N_ARM]], axis=1)  # (n,6,7)
        e = np.concatenate([err, rerr], axis=1)
        JJt = J @ np.transpose(J, (0, 2, 1)) + (DAMPING**2) * np.eye(6)
        Jpinv = np.transpose(J, (0, 2, 1)) @ np.linalg.inv(JJt)  # (n,7,6)
        dq = Jpinv @ e[:, :, None]
        # the redundant seventh degree of freedom held near the default pose
        null = np.eye(task.N_ARM) - Jpinv @ J
        dq = dq + NULL_GAIN * (null @ (task.Q_DEFAULT[: task.N_ARM] - qpos[:, : task.N_ARM])[:, :, None])
        a = np.empty((n, task.ACT_DIM))
        a[:, : task.N_ARM] = P_GAIN * dq[:, :, 0] - VEL_DAMP * qvel[:, : task.N_ARM]
        a[:, task.N_ARM] = np.where(closed, -1.0, 1.0)
        return a.astype(np.float32)


def rollout(phys, n, seed, steps=task.EPISODE_STEPS, policy=None, mass=None, fric=None, obs_noise=None, act_noise=None, act_scale=None, rng=None):
    """One batch of episodes; actions from `policy(obs)` if given, else the expert. Returns the
    observations the driver saw, the expert's labels for every visited state, and the success
    flags. Optional per-environment perturbations of the data collection: `obs_noise` (N x 36
    sigmas of Gaussian noise on the observation the driver sees, the labels from the clean
    state), `act_noise` (N x 8 sigmas of noise on the executed actions, DART) and `act_scale`
    (N: every executed action scaled, as dampening does)."""
    ex = Expert(phys)
    ones = np.ones(n)
    rng = np.random.default_rng(seed) if rng is None else rng
    obs, _, succ = phys.reset(n, seed, ones if mass is None else mass, ones if fric is None else fric)
    O, A = [], []
    for _ in range(steps):
        label = ex.act()
        seen = obs if obs_noise is None else (obs + obs_noise * rng.standard_normal(obs.shape)).astype(np.float32)
        O.append(seen)
        A.append(label)
        act = label if policy is None else policy(seen)
        if act_noise is not None:
            act = act + act_noise * rng.standard_normal(act.shape)
        if act_scale is not None:
            act = act * act_scale[:, None]
        obs, _, succ = phys.step(np.asarray(act, np.float32))
    return np.concatenate(O), np.concatenate(A), succ
