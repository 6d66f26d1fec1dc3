"""Scripted experts for dm_control: LQR about each task's goal state, read from the simulator.

Each expert linearises the task's MuJoCo model about its goal (finite differences with
MuJoCo steps, one control step = the env's physics sub-steps), solves the discrete-time Riccati
equation (``scipy.linalg.solve_discrete_are``) and drives the state to the goal with the saturated feedback
``u = clip(-K (x - x*))``:

- ``point_mass-easy``: the goal is the mass at the target, at rest;
- ``reacher-easy``: the goal is the joint configuration that puts the finger on the target (two-link inverse
  kinematics, the elbow branch nearest the start), at rest; the gain is recomputed at each episode's goal;
- ``cartpole-balance``: the goal is the pole upright, the cart centred, at rest;
- ``cartpole-swingup``: the pole starts hanging down; an energy-pumping swing-up (push the cart against the
  pole's swing until its energy is that of the upright pole at rest, the cart pulled back to the centre)
  hands over to the balance LQR once the pole is within :attr:`CartpoleSwingupExpert.catch` of upright.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_discrete_are

from torchrl_oat.envs.task_env import TaskEnv
from torchrl_oat.experts.scripted import ScriptedExpert


def lqr_gain(physics, qpos_goal: np.ndarray, q_pos: float, q_vel: float, r: float, sub_steps: int) -> np.ndarray:
    """The LQR feedback gain ``K [nu, 2 nv]`` about ``(qpos_goal, qvel = 0, ctrl = 0)`` for one control step.

    Args:
        physics: a dm_control ``Physics`` (its state is left untouched).
        qpos_goal: ``[nq]`` the goal joint positions (hinge and slide joints: ``nq == nv``).
        q_pos, q_vel: state cost weights on position and velocity errors.
        r: control cost weight.
        sub_steps: physics steps per control step.
    """
    import mujoco

    model = physics.model.ptr
    if model.nq != model.nv:
        raise ValueError("lqr_gain needs hinge and slide joints only (nq == nv)")
    data = mujoco.MjData(model)
    nv, nu = model.nv, model.nu

    def control_step(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        data.qpos[:], data.qvel[:], data.ctrl[:], data.time = x[:nv], x[nv:], u, 0.0
        for _ in range(sub_steps):  # the control is held for the env's physics sub-steps
            mujoco.mj_step(model, data)
        return np.concatenate([data.qpos, data.qvel])

    # central finite differences about the goal (any integrator; mjd_transitionFD does not take RK4)
    x0, u0, eps = np.concatenate([qpos_goal, np.zeros(nv)]), np.zeros(nu), 1e-6
    eye_x, eye_u = np.eye(2 * nv) * eps, np.eye(nu) * eps
    a_step = np.stack([control_step(x0 + d, u0) - control_step(x0 - d, u0) for d in eye_x], 1) / (2 * eps)
    b_step = np.stack([control_step(x0, u0 + d) - control_step(x0, u0 - d) for d in eye_u], 1) / (2 * eps)
    q = np.diag([q_pos] * nv + [q_vel] * nv)
    rr = r * np.eye(nu)
    p = solve_discrete_are(a_step, b_step, q, rr)
    return np.linalg.solve(rr + b_step.T @ p @ b_step, b_step.T @ p @ a_step)


class LQRExpert(ScriptedExpert):
    """Drives a dm_control task to its goal state; writes ``"action" [D]`` (zero-padded to the env's action).

    Args:
        env: the :class:`TaskEnv` over a dm_control backend.
        q_pos, q_vel, r: LQR weights (see :func:`lqr_gain`).
        wrap: indices of joint positions whose error is an angle (wrapped to [-pi, pi)).
    """

    def __init__(self, env: TaskEnv, q_pos: float = 1.0, q_vel: float = 0.1, r: float = 0.01,
                 wrap: tuple[int, ...] = ()):
        super().__init__()
        self.env, self.weights, self.wrap = env, (q_pos, q_vel, r), list(wrap)
        self.dm_env = env.backend.env
        self.sub_steps = max(1, round(self.dm_env.control_timestep() / self.physics.timestep()))
        self.action_size = int(env.action_spec.shape[-1])
        self.reset()

    @property
    def physics(self):
        return self.dm_env.physics

    def goal(self) -> np.ndarray:
        """``[nq]`` the goal joint positions of this episode (read at its first step)."""
        raise NotImplementedError

    def reset(self) -> None:
        """Start a new episode: goal and gain are computed at the first step."""
        self._goal: np.ndarray | None = None
        self._gain: np.ndarray | None = None

    def act(self) -> np.ndarray:
        if self._goal is None:
            self._goal = self.goal()
            self._gain = lqr_gain(self.physics, self._goal, *self.weights, self.sub_steps)
        err_pos = self.physics.data.qpos - self._goal
        err_pos[self.wrap] = (err_pos[self.wrap] + np.pi) % (2 * np.pi) - np.pi
        u = -self._gain @ np.concatenate([err_pos, self.physics.data.qvel])
        out = np.zeros(self.action_size)
        out[: u.shape[0]] = np.clip(u, -1.0, 1.0)
        return out


class PointMassExpert(LQRExpert):
    """``point_mass-easy``: the mass to the target, at rest."""

    def __init__(self, env: TaskEnv):
        super().__init__(env, q_pos=1.0, q_vel=0.2, r=0.01)

    def goal(self) -> np.ndarray:
        return self.physics.data.qpos + self.physics.mass_to_target()[:2]


class ReacherExpert(LQRExpert):
    """``reacher-easy``: the finger on the target (two-link inverse kinematics), at rest. The shoulder turns
    freely (its error is wrapped); the wrist is limited, so its error is not."""

    def __init__(self, env: TaskEnv):
        super().__init__(env, q_pos=1.0, q_vel=0.02, r=0.1, wrap=(0,))  # the wrist is limited to ±160°

    def goal(self) -> np.ndarray:
        named = self.physics.named
        l1 = float(np.linalg.norm(named.model.body_pos["hand"][:2]))
        l2 = float(np.linalg.norm(named.model.body_pos["finger"][:2]))
        x, y = named.data.geom_xpos["target"][:2] - named.data.xpos["arm"][:2]
        cos_elbow = np.clip((x * x + y * y - l1 * l1 - l2 * l2) / (2 * l1 * l2), -1.0, 1.0)
        now = self.physics.data.qpos
        best = None
        for elbow in (np.arccos(cos_elbow), -np.arccos(cos_elbow)):
            shoulder = np.arctan2(y, x) - np.arctan2(l2 * np.sin(elbow), l1 + l2 * np.cos(elbow))
            goal = np.array([shoulder, elbow])
            move = abs((goal[0] - now[0] + np.pi) % (2 * np.pi) - np.pi) + abs(goal[1] - now[1])
            if best is None or move < best[0]:
                best = (move, goal)
        return best[1]


class CartpoleExpert(LQRExpert):
    """``cartpole-balance``: the pole upright, the cart centred, at rest."""

    def __init__(self, env: TaskEnv):
        super().__init__(env, q_pos=1.0, q_vel=0.1, r=0.1, wrap=(1,))

    def goal(self) -> np.ndarray:
        return np.zeros(self.physics.model.nq)


class CartpoleSwingupExpert(CartpoleExpert):
    """``cartpole-swingup``: energy pumping from hanging down, then the balance LQR near upright.

    Far from upright the force is ``gain * E * sign(w cos a) - centre * (x, v)``, saturated: ``E`` is the
    pole's energy relative to upright at rest (``I w^2 / 2 + m g l (cos a - 1)``, with the pole's mass, centre
    of mass and inertia about the hinge read from the model), negative while it hangs, so each push adds
    energy until ``E = 0``; the centring term keeps the cart inside its rail.
    """

    catch = 0.4
    """Angle from upright (rad) inside which the balance LQR takes over."""
    energy_gain, centre = 5.0, (0.3, 0.3)

    def __init__(self, env: TaskEnv):
        super().__init__(env)
        model = self.physics.model
        pole = int(model.jnt_bodyid[1])  # the body the hinge (joint 1, after the slider) moves
        self.mass, self.arm = float(model.body_mass[pole]), float(np.linalg.norm(model.body_ipos[pole]))
        self.inertia = float(model.body_inertia[pole][0]) + self.mass * self.arm**2  # about the hinge
        self.gravity = float(-model.opt.gravity[2])

    def act(self) -> np.ndarray:
        (x, angle), (v, w) = self.physics.data.qpos, self.physics.data.qvel
        if np.cos(angle) > np.cos(self.catch):
            return super().act()
        energy = 0.5 * self.inertia * w * w + self.mass * self.gravity * self.arm * (np.cos(angle) - 1.0)
        u = self.energy_gain * energy * np.sign(w * np.cos(angle)) - self.centre[0] * x - self.centre[1] * v
        out = np.zeros(self.action_size)
        out[0] = np.clip(u, -1.0, 1.0)
        return out


EXPERTS = {"point_mass-easy": PointMassExpert, "reacher-easy": ReacherExpert, "cartpole-balance": CartpoleExpert,
           "cartpole-swingup": CartpoleSwingupExpert}


def make_dmc_expert(env: TaskEnv) -> LQRExpert:
    """The scripted expert for ``env``'s dm_control task."""
    if env.task not in EXPERTS:
        raise ValueError(f"no dm_control expert for task {env.task!r}; experts exist for {', '.join(EXPERTS)}")
    return EXPERTS[env.task](env)


__all__ = ["EXPERTS", "LQRExpert", "lqr_gain", "make_dmc_expert"]
