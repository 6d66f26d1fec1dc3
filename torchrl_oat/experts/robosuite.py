"""Waypoint experts for robosuite (Panda, OSC_POSE delta control) that read object poses from the simulator.

An expert is a list of :class:`Phase` s. Each phase names an end-effector target (a function of the
simulator state), a gripper command, a yaw target and when it is done; the expert steers the end effector
toward the target with a saturated proportional law and advances phase by phase. robomimic's human demos are
download-only, so these experts are how robosuite demonstrations are made here.

Pitfalls handled (FACTS §2): the PickPlaceCan target bin centre is out of the Panda's reach, so the can is
placed in the reachable part of its bin quadrant; the square nut is turned to a peg-compatible yaw (the peg
is symmetric under quarter turns) before it is lowered.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from torchrl_oat.envs.task_env import TaskEnv
from torchrl_oat.experts.scripted import ScriptedExpert

POS_SCALE = 0.05  # OSC_POSE output_max for position (m per step at |action| = 1)
ROT_SCALE = 0.5  # ... and for rotation (rad per step)
OPEN, CLOSE = -1.0, 1.0

Vec = Callable[[], np.ndarray]
Scalar = Callable[[], float]


@dataclass
class Phase:
    """One waypoint: move the end effector to ``target()`` with the gripper at ``grip``.

    Args:
        target: world position the end effector (or, with ``steer``, the held object) should reach.
        grip: gripper command during the phase (``OPEN`` or ``CLOSE``).
        tol: the phase ends once within ``tol`` metres of the target ...
        min_steps: ... and after at least this many steps (time for the gripper to close or open).
        max_steps: the phase ends regardless after this many steps.
        steer: if given, the position whose error is driven to zero instead of the end effector's
            (e.g. the nut's centre while carrying it), as a function of the simulator state.
        gain: proportional gain on the position error.
        speed: the largest position action (1 = 5 cm per step).
        yaw: the end-effector yaw (world frame, radians) to turn to during the phase; ``None`` holds the
            last yaw goal.
        yaw_tol: the phase also waits until the yaw is within ``yaw_tol`` radians of its goal.
    """

    target: Vec
    grip: float
    tol: float = 0.01
    min_steps: int = 0
    max_steps: int = 60
    steer: Vec | None = None
    gain: float = 1.0
    speed: float = 1.0
    yaw: Scalar | None = None
    yaw_tol: float = np.inf


class WaypointExpert(ScriptedExpert):
    """Runs a robosuite waypoint plan; writes ``"action" [7]`` (delta position, delta rotation, gripper).

    Args:
        env: the :class:`TaskEnv` whose simulator the plan reads.
        plan: builds the list of phases at the start of each episode (positions are read lazily).
        noise: standard deviation of Gaussian noise added to the position and rotation actions.
        seed: seeds the noise.
    """

    def __init__(
        self,
        env: TaskEnv,
        plan: Callable[[], list[Phase]],
        noise: float = 0.0,
        seed: int = 0,
    ):
        super().__init__()
        self.env, self.plan, self.noise = env, plan, noise
        self.sim_env = env.backend.env
        self._rng = np.random.default_rng(seed)
        self.reset()

    # -- simulator reads -----------------------------------------------------------------------------
    @property
    def _sim(self):
        return self.sim_env.sim

    def eef_pos(self) -> np.ndarray:
        return self._sim.data.site_xpos[self.sim_env.robots[0].eef_site_id["right"]].copy()

    def eef_mat(self) -> np.ndarray:
        return self._sim.data.site_xmat[self.sim_env.robots[0].eef_site_id["right"]].reshape(3, 3).copy()

    def body_pos(self, body_id: int) -> np.ndarray:
        return self._sim.data.body_xpos[body_id].copy()

    def body_yaw(self, body_id: int) -> float:
        mat = self._sim.data.body_xmat[body_id].reshape(3, 3)
        return float(np.arctan2(mat[1, 0], mat[0, 0]))

    def site_pos(self, name: str) -> np.ndarray:
        return self._sim.data.site_xpos[self._sim.model.site_name2id(name)].copy()

    def eef_yaw(self) -> float:
        mat = self.eef_mat()
        return float(np.arctan2(mat[1, 0], mat[0, 0]))

    # -- control -------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Start a new episode: the plan is rebuilt lazily at the first call."""
        self._phases: list[Phase] | None = None
        self._phase = self._steps = 0
        self._rest_mat: np.ndarray | None = None
        self._yaw_goal = 0.0

    def _rotation_action(self) -> tuple[np.ndarray, float]:
        """Axis-angle action toward the start orientation turned to the yaw goal; also the yaw error."""
        if self._rest_mat is None:
            self._rest_mat = self.eef_mat()
        rest_yaw = float(np.arctan2(self._rest_mat[1, 0], self._rest_mat[0, 0]))
        target = _rot_z(self._yaw_goal - rest_yaw) @ self._rest_mat
        err = _axis_angle(target @ self.eef_mat().T)
        return np.clip(err / ROT_SCALE, -1.0, 1.0), abs(_wrap(self._yaw_goal - self.eef_yaw()))

    def act(self) -> np.ndarray:
        if self._phases is None:
            self._phases = self.plan()
            self._yaw_goal = self.eef_yaw()
        phase = self._phases[min(self._phase, len(self._phases) - 1)]
        if phase.yaw is not None:
            self._yaw_goal = phase.yaw()
        current = phase.steer() if phase.steer is not None else self.eef_pos()
        error = phase.target() - current
        rot, yaw_error = self._rotation_action()
        self._steps += 1
        done = np.linalg.norm(error) < phase.tol and yaw_error < phase.yaw_tol and self._steps >= phase.min_steps
        if (done or self._steps >= phase.max_steps) and self._phase < len(self._phases) - 1:
            self._phase, self._steps = self._phase + 1, 0
        pos = np.clip(phase.gain * error / POS_SCALE, -phase.speed, phase.speed)
        if self.noise:
            pos = pos + self._rng.normal(0.0, self.noise, 3)
            rot = rot + self._rng.normal(0.0, self.noise, 3)
        return np.clip(np.concatenate([pos, rot, [phase.grip]]), -1.0, 1.0)


def _wrap(angle: float, period: float = 2 * np.pi) -> float:
    """Wrap ``angle`` to [-period / 2, period / 2)."""
    return (angle + period / 2) % period - period / 2


def _axis_angle(rot: np.ndarray) -> np.ndarray:
    """Rotation matrix → axis-angle (rotation) vector."""
    return Rotation.from_matrix(rot).as_rotvec()


def _rot_z(angle: float) -> np.ndarray:
    """The rotation by ``angle`` about z, as a matrix."""
    return Rotation.from_euler("z", angle).as_matrix()


def _once(fn: Scalar) -> Scalar:
    """Evaluate ``fn`` at the first call and return that value from then on (a goal fixed at phase start)."""
    cache: list[float] = []
    return lambda: cache[0] if cache else (cache.append(fn()) or cache[0])


# -- plans ---------------------------------------------------------------------------------------------
def _lift(expert: WaypointExpert) -> list[Phase]:
    env = expert.sim_env
    cube = lambda: expert.body_pos(env.cube_body_id)  # noqa: E731
    align = lambda: _nearest_quarter_turn(expert.body_yaw(env.cube_body_id), expert.eef_yaw())  # noqa: E731
    return [
        Phase(lambda: cube() + [0, 0, 0.08], OPEN, tol=0.01, yaw=align, yaw_tol=0.05),
        Phase(lambda: cube() + [0, 0, -0.005], OPEN, tol=0.006, yaw=align),
        Phase(lambda: cube() + [0, 0, -0.005], CLOSE, min_steps=12, tol=1.0),
        Phase(lambda: np.r_[expert.eef_pos()[:2], 1.0], CLOSE, tol=0.0, max_steps=1000),
    ]


def _can(expert: WaypointExpert) -> list[Phase]:
    env = expert.sim_env
    can = lambda: expert.body_pos(env.obj_body_id["Can"])  # noqa: E731
    # the can's bin quadrant is x in [bin2_x, bin2_x + w/2], y in [bin2_y, bin2_y + d/2]; its centre is out
    # of reach, so aim for the reachable corner of the quadrant, clear of the walls
    drop = np.array([env.bin2_pos[0] + 0.06, env.bin2_pos[1] + 0.07, env.bin2_pos[2] + 0.2])
    carry_z = env.bin2_pos[2] + 0.25
    return [
        Phase(lambda: can() + [0, 0, 0.08], OPEN, tol=0.01),
        Phase(lambda: can() + [0, 0, -0.01], OPEN, tol=0.008),
        Phase(lambda: can() + [0, 0, -0.01], CLOSE, min_steps=12, tol=1.0),
        Phase(lambda: np.r_[expert.eef_pos()[:2], carry_z], CLOSE, tol=0.03),
        Phase(lambda: np.r_[drop[:2], carry_z], CLOSE, tol=0.02, max_steps=80),
        Phase(lambda: drop, CLOSE, tol=0.02),
        Phase(lambda: drop, OPEN, min_steps=10, tol=1.0, max_steps=1000),
    ]


def _square(expert: WaypointExpert) -> list[Phase]:
    env = expert.sim_env
    nut_id = env.obj_body_id[env.nuts[0].name]
    handle = lambda: expert.site_pos(env.nuts[0].important_sites["handle"])  # noqa: E731
    nut = lambda: expert.body_pos(nut_id)  # noqa: E731
    peg = lambda: expert.body_pos(env.peg1_body_id)  # noqa: E731
    # the nut's geometry is turned against its body frame: read its yaw off the handle's direction
    nut_yaw = lambda: float(np.arctan2(*(handle() - nut())[1::-1]))  # noqa: E731
    # the fingers close along the hand's x axis: turn it across the handle
    grasp_yaw = lambda: _nearest_half_turn(nut_yaw() + np.pi / 2, expert.eef_yaw())  # noqa: E731
    # once lifted, turn the nut to a multiple of a quarter turn (the square peg's symmetry), choosing one
    # whose handle does not point away from the robot (the hand would leave the Panda's reach over the peg)
    def place_turn() -> float:
        return min((_wrap(goal - nut_yaw()) for goal in (np.pi / 2, np.pi, -np.pi / 2)), key=abs)

    place_yaw = _once(lambda: expert.eef_yaw() + place_turn())
    lifted = _once(lambda: np.r_[expert.eef_pos()[:2], 1.0])
    return [
        Phase(lambda: handle() + [0, 0, 0.08], OPEN, tol=0.01, max_steps=80, yaw=grasp_yaw, yaw_tol=0.05),
        Phase(lambda: handle() + [0, 0, -0.005], OPEN, tol=0.006, yaw=grasp_yaw),
        Phase(lambda: handle() + [0, 0, -0.005], CLOSE, min_steps=15, tol=1.0),
        Phase(lifted, CLOSE, tol=0.02),
        Phase(lifted, CLOSE, tol=0.02, yaw=place_yaw, yaw_tol=0.03, max_steps=40),
        Phase(lambda: np.r_[peg()[:2], 0.98], CLOSE, tol=0.003, steer=nut, gain=2.0, max_steps=150),
        Phase(lambda: np.r_[peg()[:2], 0.86], CLOSE, tol=0.01, steer=nut, gain=2.0, speed=0.3, max_steps=60),
        Phase(lambda: np.r_[peg()[:2], 0.86], OPEN, min_steps=10, tol=1.0, steer=nut, max_steps=1000),
    ]


def _stack(expert: WaypointExpert) -> list[Phase]:
    env = expert.sim_env
    cube_a = lambda: expert.body_pos(env.cubeA_body_id)  # noqa: E731
    cube_b = lambda: expert.body_pos(env.cubeB_body_id)  # noqa: E731
    align = lambda: _nearest_quarter_turn(expert.body_yaw(env.cubeA_body_id), expert.eef_yaw())  # noqa: E731
    on_b = lambda: cube_b() + [0, 0, 0.05]  # noqa: E731  (A's centre resting on B: half sizes 0.02 + 0.025, 5 mm)
    carry = _once(lambda: cube_b()[2] + 0.12)
    return [
        Phase(lambda: cube_a() + [0, 0, 0.08], OPEN, tol=0.01, yaw=align, yaw_tol=0.05),
        Phase(lambda: cube_a() + [0, 0, -0.005], OPEN, tol=0.006, yaw=align),
        Phase(lambda: cube_a() + [0, 0, -0.005], CLOSE, min_steps=12, tol=1.0),
        Phase(lambda: np.r_[expert.eef_pos()[:2], carry()], CLOSE, tol=0.02),
        Phase(lambda: np.r_[cube_b()[:2], carry()], CLOSE, tol=0.005, steer=cube_a, max_steps=100),
        Phase(on_b, CLOSE, tol=0.006, steer=cube_a, speed=0.3, max_steps=60),
        Phase(on_b, OPEN, min_steps=10, tol=1.0, steer=cube_a),
        Phase(lambda: cube_b() + [0, 0, 0.2], OPEN, tol=0.0, max_steps=1000),
    ]


def _nearest_quarter_turn(obj_yaw: float, eef_yaw: float) -> float:
    """The yaw closest to ``eef_yaw`` that is aligned with a box of yaw ``obj_yaw`` (4-fold symmetry)."""
    return eef_yaw + _wrap(obj_yaw - eef_yaw, np.pi / 2)


def _nearest_half_turn(target: float, eef_yaw: float) -> float:
    """The yaw closest to ``eef_yaw`` equal to ``target`` modulo a half turn (a parallel gripper's symmetry)."""
    return eef_yaw + _wrap(target - eef_yaw, np.pi)


PLANS = {"lift": _lift, "can": _can, "square": _square, "stack": _stack}


def make_robosuite_expert(env: TaskEnv, noise: float = 0.0, seed: int = 0) -> WaypointExpert:
    """The waypoint expert for ``env``'s robosuite task (lift, can, square, stack)."""
    if env.task not in PLANS:
        raise ValueError(f"no robosuite expert for task {env.task!r}; experts exist for {', '.join(PLANS)}")
    expert = WaypointExpert(env, plan=lambda: [], noise=noise, seed=seed)
    expert.plan = lambda: PLANS[env.task](expert)
    return expert
