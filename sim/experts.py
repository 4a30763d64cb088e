"""Scripted experts: inverse kinematics (pybullet.calculateInverseKinematics) turned into delta-joint actions.

    expert = make_expert(env)          # env: an in-process vec env (make_vec_env(cfg, num_workers=1))
    actions = expert.act(obs)          # (N, A) float32 in [-1, 1]

Each env gets a small controller that reads the env's internals (object, goal and handle poses, the drive
target) and moves the hand along a straight line, at most `CARTESIAN_STEP` per control step, towards the pose
its phase asks for: Reach goes to the goal; Pick/Move open, hover above the cube, descend, close, then lift or
carry; Cabinet hovers in front of the handle with the fingers vertical, advances, closes and pulls.
Actions servo the drive target to the IK solution: a = (q_ik - target) / (speed_scale * dt * 7.5), clipped.
"""
import numpy as np
import pybullet as pb

from sim.env import ACTION_SCALE, CONTROL_DT, TaskEnv
from sim.tasks import Cabinet, Move, Pick, Reach
from sim.vec_env import LocalVecEnv, Observation

CARTESIAN_STEP = 0.01
"""Metres the hand's commanded position may move per control step (0.6 m/s)."""
HOVER_HEIGHT = 0.1
"""Pick/Move: height above the cube's centre from which the hand descends."""
PRE_GRASP_DISTANCE = 0.1
"""Cabinet: distance in front of the handle from which the hand advances."""
GRASP_OVERSHOOT = 0.008
"""Cabinet: how far past the handle bar's centre (towards the cabinet) the hand aims before closing."""
LOST_GRIP_DISTANCE = 0.05
"""Cabinet: a hand this far from the handle while pulling has lost it."""
POSITION_TOLERANCE = 0.01
"""Metres within which a phase's waypoint counts as reached."""
PHASE_PATIENCE = 60
"""Control steps after which a phase accepts a looser waypoint tolerance."""
CLOSE_STEPS = 12
"""Control steps the fingers get to close before lifting or pulling."""


def frame_quaternion(approach: np.ndarray, opening: np.ndarray) -> list[float]:
    """Quaternion (xyzw) of a hand frame whose z axis is `approach` (along the fingers) and whose y axis is
    `opening` (the direction the fingers open along); both (3,) unit, orthogonal."""
    z, y = np.asarray(approach, float), np.asarray(opening, float)
    x = np.cross(y, z)
    m = np.stack([x, y, z], axis=1)
    w = np.sqrt(max(0.0, 1 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    qx = np.copysign(np.sqrt(max(0.0, 1 + m[0, 0] - m[1, 1] - m[2, 2])) / 2, m[2, 1] - m[1, 2])
    qy = np.copysign(np.sqrt(max(0.0, 1 - m[0, 0] + m[1, 1] - m[2, 2])) / 2, m[0, 2] - m[2, 0])
    qz = np.copysign(np.sqrt(max(0.0, 1 - m[0, 0] - m[1, 1] + m[2, 2])) / 2, m[1, 0] - m[0, 1])
    return [qx, qy, qz, w]


def hand_postures(robot) -> tuple[np.ndarray, np.ndarray]:
    """Open and closed hand joint targets: the Franka's finger limits; the Kuka's Allegro grasp postures."""
    if robot.spec.name == "Kuka":
        from sim.kuka_allegro import hand_posture
        return np.array(hand_posture(0.0)), np.array(hand_posture(1.0))
    n_arm = len(robot.arm_ids)
    return robot.upper[n_arm:], robot.lower[n_arm:]


class IKSolver:
    """Inverse kinematics on a private copy of the robot, so that the solver can iterate from its own
    solutions (pybullet's IK starts from the body's current joints) without touching the simulated robot."""

    def __init__(self, env: TaskEnv):
        self.client = pb.connect(pb.DIRECT)
        self.body = pb.loadURDF(env.robot.spec.urdf_path, env.robot.base_position, env.robot.base_orientation,
                                useFixedBase=True,
                                physicsClientId=self.client)
        self.joint_ids, self.ee_link = env.robot.joint_ids, env.robot.ee_link_id
        movable = [i for i in range(pb.getNumJoints(self.body, physicsClientId=self.client))
                   if pb.getJointInfo(self.body, i, physicsClientId=self.client)[2] != pb.JOINT_FIXED]
        self.columns = [movable.index(j) for j in self.joint_ids]
        # The null space prefers the home pose: without it the solver drifts into twisted, elbow-down poses.
        order = np.argsort(self.columns)
        robot = env.robot
        self.null_space = dict(lowerLimits=list(robot.lower[order]), upperLimits=list(robot.upper[order]),
                               jointRanges=list((robot.upper - robot.lower)[order]),
                               restPoses=list(np.asarray(env.home)[order]))

    def solve(self, q: np.ndarray, position: np.ndarray, orientation=None, iterations: int = 4) -> np.ndarray:
        """Joint positions (J,) that put the ee link at `position` (and `orientation`, xyzw, if given),
        starting from q (J,)."""
        options = dict(self.null_space)
        if orientation is not None:
            options["targetOrientation"] = orientation
        for _ in range(iterations):
            for j, value in zip(self.joint_ids, q):
                pb.resetJointState(self.body, j, float(value), physicsClientId=self.client)
            if np.linalg.norm(np.array(pb.getLinkState(self.body, self.ee_link, computeForwardKinematics=True,
                                                       physicsClientId=self.client)[4]) - position) < 1e-3:
                break
            q = np.array(pb.calculateInverseKinematics(self.body, self.ee_link, list(position),
                                                       maxNumIterations=50, residualThreshold=1e-4,
                                                       physicsClientId=self.client, **options))[self.columns]
        return q

    def close(self) -> None:
        pb.disconnect(physicsClientId=self.client)


class Controller:
    """One env's scripted policy; `phase` restarts whenever the env starts a new episode."""

    def __init__(self, env: TaskEnv):
        self.env, self.robot, self.task = env, env.robot, env.task
        self.ik = IKSolver(env)
        self.n_arm = len(self.robot.arm_ids)
        self.hand_open, self.hand_closed = hand_postures(self.robot)
        self.phase, self.phase_steps = None, 0

    def act(self) -> np.ndarray:
        if self.env.step_count == 0:
            self.phase, self.phase_steps = self.first_phase(), 0
            self.command = self.hand()
        action = self.phase_action()
        self.phase_steps += 1
        return action

    def arrived(self, distance: float) -> bool:
        """Whether the current phase's waypoint counts as reached; a phase that has not got within
        POSITION_TOLERANCE after PHASE_PATIENCE steps (the IK settled a little off) accepts twice that."""
        limit = POSITION_TOLERANCE * (2 if self.phase_steps > PHASE_PATIENCE else 1)
        return distance < limit

    def goto(self, phase: str) -> None:
        self.phase, self.phase_steps = phase, 0

    def first_phase(self) -> str:
        raise NotImplementedError

    def phase_action(self) -> np.ndarray:
        raise NotImplementedError

    def hand(self) -> np.ndarray:
        return self.robot.link_position(self.robot.ee_link_id)

    def move(self, position, orientation, hand_open: bool) -> tuple[np.ndarray, float]:
        """Action towards `position`/`orientation` (None: any) of the ee link, and the hand's distance to
        `position`.

        The commanded position walks towards `position` by at most CARTESIAN_STEP per step; it runs ahead of
        the hand, which trails it by the PD drive's lag (damping / stiffness = 0.2 s)."""
        delta = np.asarray(position) - self.command
        self.command = self.command + delta * min(1.0, CARTESIAN_STEP / max(float(np.linalg.norm(delta)), 1e-9))
        q = self.ik.solve(self.robot.joint_state()[0], self.command, orientation)
        q[self.n_arm:] = self.hand_open if hand_open else self.hand_closed
        step = self.robot.speed_scale * CONTROL_DT * ACTION_SCALE
        distance = float(np.linalg.norm(np.asarray(position) - self.hand()))
        return np.clip((q - self.robot.target) / step, -1.0, 1.0), distance


DOWN = np.array([0.0, 0.0, -1.0])


class ReachController(Controller):
    """Position-only IK: goals at the edge of the workspace are out of reach with a fixed hand orientation."""

    def first_phase(self):
        return "reach"

    def phase_action(self):
        return self.move(self.task.goal, None, hand_open=True)[0]


class PickController(Controller):
    """open+hover -> descend -> close -> lift (Pick: to the goal height; Move: to the goal)."""

    def first_phase(self):
        _, orientation = self.robot.link_pose(self.robot.ee_link_id)
        self.home_opening_y = np.array(pb.getMatrixFromQuaternion(orientation)).reshape(3, 3)[1, 1] or 1.0
        return "hover"

    def grasp_orientation(self) -> list[float]:
        _, q = pb.getBasePositionAndOrientation(self.task.object, physicsClientId=self.env.client)
        # The cube face normal nearest to world y (the home pose's opening axis: no wrist turn at reset).
        yaw = (pb.getEulerFromQuaternion(q)[2] + np.pi / 4) % (np.pi / 2) - np.pi / 4
        opening = np.array([-np.sin(yaw), np.cos(yaw), 0.0]) * np.sign(self.home_opening_y)
        return frame_quaternion(DOWN, opening)

    def lift_target(self, obj: np.ndarray) -> np.ndarray:
        """Where the hand must go for the cube to reach the goal."""
        goal = self.task.goal if isinstance(self.task, Move) else np.array([obj[0], obj[1], self.task.goal_height])
        return self.hand() + (goal - obj)

    def phase_action(self):
        obj = self.task.object_position()
        if self.phase in ("hover", "descend"):
            self.orientation = self.grasp_orientation()
        if self.phase == "hover":
            action, d = self.move(obj + [0, 0, HOVER_HEIGHT], self.orientation, hand_open=True)
            if self.arrived(d):
                self.goto("descend")
        elif self.phase == "descend":
            action, d = self.move(obj, self.orientation, hand_open=True)
            if self.arrived(d):
                self.goto("close")
        elif self.phase == "close":
            action, _ = self.move(obj, self.orientation, hand_open=False)
            if self.phase_steps >= CLOSE_STEPS:
                self.goto("lift")
        else:
            # Free orientation: goals high and far from the base are out of reach with the hand pointing down.
            action, _ = self.move(self.lift_target(obj), None, hand_open=False)
            if obj[2] < self.task.object_z_init + 0.005 and self.phase_steps > 30:
                self.goto("hover")  # the cube slipped back onto the table: try again
        return action


class CabinetController(Controller):
    """hover in front of the handle -> advance -> close -> pull."""
    # Fingers straddle the horizontal handle: hand pointing at the cabinet (-x), closing vertically. The Kuka
    # comes from 45 degrees above: level, its wrist would sit so close to the shoulder that the elbow and
    # wrist joints reach their limits before the drawer is open.
    APPROACH_PITCH = {"Franka": 0.0, "Kuka": np.pi / 4}

    def first_phase(self):
        pitch = self.APPROACH_PITCH[self.robot.spec.name]
        approach = np.array([-np.cos(pitch), 0.0, -np.sin(pitch)])
        self.orientation = frame_quaternion(approach, np.array([-np.sin(pitch), 0.0, np.cos(pitch)]))
        self.approach = approach
        # The Kuka's hooked fingers hold the bar whatever the wrist does: a free orientation lets it pull further.
        self.pull_orientation = None if self.robot.spec.name == "Kuka" else self.orientation
        return "hover"

    def phase_action(self):
        handle = self.task.handle()
        if self.phase == "hover":
            action, d = self.move(handle - PRE_GRASP_DISTANCE * self.approach, self.orientation, hand_open=True)
            if self.arrived(d):
                self.goto("advance")
        elif self.phase == "advance":
            # Aim a little past the bar's centre so that the finger pads cover all of it.
            action, d = self.move(handle + GRASP_OVERSHOOT * self.approach, self.orientation, hand_open=True)
            if self.arrived(d):
                self.goto("close")
        elif self.phase == "close":
            action, _ = self.move(handle + GRASP_OVERSHOOT * self.approach, self.orientation, hand_open=False)
            if self.phase_steps >= CLOSE_STEPS:
                self.goto("pull")
        else:
            target = handle + [min(0.05, self.task.travel + 0.02 - self.task.opening()), 0, 0]
            action, _ = self.move(target, self.pull_orientation, hand_open=False)
            if np.linalg.norm(self.hand() - handle) > LOST_GRIP_DISTANCE:
                self.goto("hover")  # the handle slipped out of the hand: grasp again
        return action


CONTROLLERS = {Reach: ReachController, Pick: PickController, Move: PickController, Cabinet: CabinetController}


class Expert:
    def __init__(self, env: LocalVecEnv):
        if not isinstance(env, LocalVecEnv):
            raise TypeError("make_expert needs an in-process env (make_vec_env(cfg, num_workers=1)), "
                            f"got {type(env).__name__}")
        self.controllers = [CONTROLLERS[type(e.task)](e) for e in env.envs]

    def act(self, obs: Observation) -> np.ndarray:
        """Actions (N, A) float32 for the envs' current states (obs is accepted for the policy-like API)."""
        return np.stack([c.act() for c in self.controllers]).astype(np.float32)

    def close(self) -> None:
        """Frees the controllers' private IK worlds."""
        for c in self.controllers:
            c.ik.close()
        self.controllers = []


def make_expert(env: LocalVecEnv) -> Expert:
    return Expert(env)
