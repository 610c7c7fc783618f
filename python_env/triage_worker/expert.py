"""A scripted expert for the lift task, from the clean simulator state.

A feedback law in the task's "integral" action mode (target = base + 0.5 a, the base moving by
0.05 a a step). The arm's action is a joint step toward a Cartesian goal for the grasp site (by
damped least squares on the site's Jacobian, the redundant degree of freedom held near the
default pose), times a gain, less a little of the joint velocity (damping). Before the grasp
the goal is a point just below the cube's centre, the vertical error weighted down so that the
hand aligns before it descends; once the cube is held, the hand rises straight up toward the
target's height. The base integrates the error, so that the gravity load, a heavier cube and a
dampened action are made up by feedback rather than by a feed-forward term that scaling would
cut.

The gripper command is a saturating filter kept in the previous action's gripper entry (which
the observation carries, clean): it steps toward closing while the grasp point is within reach
(a wider reach once closed) and toward opening otherwise, so that it closes after a few steps
of evidence, one noisy reading does not open it, and its value says how long it has been
closed (the cube counts as held from then on).

Every label is a function of what the observation carries (joint positions and velocities,
cube position, target, previous action) in clean form, so that a student can learn it.
"""

import mujoco
import numpy as np

from . import task

GRASP_DZ = -0.012  # m: the grasp point below the cube centre (the palm clears the top, the cube does not tip)
GRASP_DIST = 0.012  # m: distance to the grasp point under which the gripper closes ...
RELEASE_DIST = 0.06  # m: ... and over which a closed gripper opens again
GRIP_MEMORY = 0.75  # the gripper command's filter: g = clip(m g_prev + GRIP_GAIN (+-1), -1, 1) ...
GRIP_GAIN = 0.5  # ... which saturates, so that a dampened command (g_prev scaled) still settles beyond HELD_BELOW
HELD_BELOW = -0.45  # the cube counts as held once the previous command is under this
Z_GAIN = 0.5  # the vertical error's weight against the horizontal one's: the hand aligns, then descends
MAX_STEP = 0.05  # m: largest Cartesian step toward the goal per control step
CARRY_STEP = 0.015  # m: the lift's step while the cube is held (gentle: it does not shake the cube loose)
CARRY_TURN = 0.2  # the orientation error's weight while the cube is held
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

    def sense(self):
        """What the law reads of the state: the grasp site's position and frame, the cube's
        position and the joint velocities (all batched)."""
        p, b = self.phys, self.phys.batch
        n = b.nsim
        site_xpos = b.bind("site_xpos")[:, self.site]
        site_xmat = b.bind("site_xmat")[:, self.site].reshape(n, 3, 3)
        return site_xpos, site_xmat, p.qpos[:, task.CUBE_QPOS : task.CUBE_QPOS + 3], p.qvel[:, : task.N_ARM]

    def act(self):
        p = self.phys
        b = p.batch
        n = b.nsim
        qpos = p.qpos
        site_xpos, site_xmat, cube, qvel = self.sense()
        target = p.episode.target[:, :3]
        g_prev = p.episode.prev_action[:, task.N_ARM]

        # The gripper: a saturating filter of "the grasp point is within reach" (wider once
        # closed), kept in the previous action's gripper entry, which the observation carries:
        # it closes after a few steps of evidence, and its value says how long it has been closed.
        rel = cube + np.array([0.0, 0.0, GRASP_DZ]) - site_xpos
        dist = np.linalg.norm(rel, axis=1)
        near = dist < np.where(g_prev < 0.0, RELEASE_DIST, GRASP_DIST)
        g = np.clip(GRIP_MEMORY * g_prev + GRIP_GAIN * np.where(near, -1.0, 1.0), -1.0, 1.0)
        held = g_prev < HELD_BELOW
        # The arm: toward the grasp point, the vertical error weighted down so that the hand
        # aligns before it descends (a linear law, no switch on a noisy distance); once held,
        # straight up toward the target's height at CARRY_STEP a step, a command that reads no
        # position until the hand nears that height (success needs the height alone).
        grasp = cube + np.array([0.0, 0.0, GRASP_DZ])
        err = GAIN * (grasp - site_xpos) * np.array([1.0, 1.0, Z_GAIN])
        norm = np.linalg.norm(err, axis=1, keepdims=True)
        err = err * np.minimum(1.0, MAX_STEP / np.maximum(norm, 1e-9))
        rise = np.clip(target[:, 2] - site_xpos[:, 2], -CARRY_STEP, CARRY_STEP)
        err = np.where(held[:, None], np.stack([np.zeros(n), np.zeros(n), rise], axis=1), err)
        rerr = GAIN * rotation_error(site_xmat, R_DOWN) * np.where(held, CARRY_TURN, 1.0)[:, None]

        jacp, jacr = b.jac(np.full(n, self.hand_body), b.bind("site_xpos")[:, self.site])
        J = np.concatenate([jacp[:, :, : task.N_ARM], jacr[:, :, : task.N_ARM]], axis=1)  # (n,6,7)
        e = np.concatenate([err, rerr], axis=1)
        JJt = J @ np.transpose(J, (0, 2, 1)) + (DAMPING**2) * np.eye(6)
        Jpinv = np.transpose(J, (0, 2, 1)) @ np.linalg.inv(JJt)  # (n,7,6)
        dq = Jpinv @ e[:, :, None]
        # the redundant seventh degree of freedom held near the default pose
        null = np.eye(task.N_ARM) - Jpinv @ J
        dq = dq + NULL_GAIN * (null @ (task.Q_DEFAULT[: task.N_ARM] - qpos[:, : task.N_ARM])[:, :, None])
        a = np.empty((n, task.ACT_DIM))
        a[:, : task.N_ARM] = P_GAIN * dq[:, :, 0] - VEL_DAMP * qvel
        a[:, task.N_ARM] = g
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
