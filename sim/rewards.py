"""PixMC's dense rewards and success conditions as plain functions of one env's state (numpy, metres).

Scales are PixMC's (configs/ppo/task/*.yaml of the MVP code); `action_penalty` is 0.01 * sum(a^2) everywhere.
"""
import numpy as np

ACTION_PENALTY_SCALE = 0.01
SUCCESS_STEPS = 10
"""Consecutive steps the success condition must hold for the episode to count as a success."""


def action_penalty(action: np.ndarray) -> float:
    return ACTION_PENALTY_SCALE * float(np.sum(np.square(action)))


def update_success_count(count: int, condition: bool) -> int:
    """PixMC's counter: +1 while the condition holds; a break before SUCCESS_STEPS resets it; once it has
    reached SUCCESS_STEPS it stays (the episode has succeeded)."""
    if condition:
        return count + 1
    return count if count >= SUCCESS_STEPS else 0


def reach_reward(hand_to_goal: float, action: np.ndarray) -> float:
    """0.08 / (0.04 + d) + 0.4 * 0.5 [d <= 0.04] - action penalty; d = hand-goal distance."""
    return 0.08 / (0.04 + hand_to_goal) + 0.4 * 0.5 * (hand_to_goal <= 0.04) - action_penalty(action)


def reach_success(hand_to_goal: float) -> bool:
    return hand_to_goal <= 0.04


def fingers_to_point(left_tip: np.ndarray, right_tip: np.ndarray, point: np.ndarray) -> tuple[float, float]:
    return float(np.linalg.norm(point - left_tip)), float(np.linalg.norm(point - right_tip))


def cabinet_reward(left_tip: np.ndarray, right_tip: np.ndarray, handle: np.ndarray, opening: float,
                   action: np.ndarray, travel: float = 0.4) -> float:
    """PixMC FrankaCabinet: finger-handle distances, fingers straddling the handle (one above, one below),
    opened > 0.01 m bonus, 6 x opening, 3 x 2 x opening while straddling and holding, 2 x 0.5 within 0.1 m
    of full travel."""
    left_d, right_d = fingers_to_point(left_tip, right_tip, handle)
    handle_dist = 1.0 / (0.016 + max(left_d, 0.008)) + 1.0 / (0.016 + max(right_d, 0.008))
    around = 0.5 * ((left_tip[2] - handle[2]) * (handle[2] - right_tip[2]) > 0)
    opened = 0.5 * (opening > 0.01)
    holding = left_d < 0.04 and right_d < 0.04
    open_pose = around * holding * opening * 2.0
    near_goal = 0.5 * (travel - opening <= 0.1)
    return (0.06 * handle_dist + 1.0 * around + 2.0 * opened + 6.0 * opening + 3.0 * open_pose
            + 2.0 * near_goal - action_penalty(action))


def cabinet_success(left_tip: np.ndarray, right_tip: np.ndarray, handle: np.ndarray, opening: float,
                    travel: float = 0.4) -> bool:
    """Drawer open >= 80% of its travel with both fingers within 0.04 m of the handle."""
    left_d, right_d = fingers_to_point(left_tip, right_tip, handle)
    return left_d < 0.04 and right_d < 0.04 and opening >= 0.8 * travel


def lift_reward(left_tip: np.ndarray, right_tip: np.ndarray, obj: np.ndarray, object_z_init: float,
                to_goal: float, action: np.ndarray) -> float:
    """PixMC FrankaPick / FrankaMove: 0.08 x finger-object terms, 4 x 0.5 once lifted > 0.015 m,
    1.28 / (0.04 + h) once lifted, 4 x 0.5 [h <= 0.04]; h = distance to the goal (height for Pick)."""
    left_d, right_d = fingers_to_point(left_tip, right_tip, obj)
    object_dist = 1.0 / (0.04 + max(left_d, 0.02)) + 1.0 / (0.04 + max(right_d, 0.02))
    lifted = obj[2] - object_z_init > 0.015
    return (0.08 * object_dist + 4.0 * 0.5 * lifted + 1.28 * lifted / (0.04 + to_goal)
            + 4.0 * 0.5 * (to_goal <= 0.04) - action_penalty(action))


def pick_success(to_goal_height: float, lift_height: float = 0.4) -> bool:
    """PixMC: within a quarter of the table-to-goal height (0.25 x 0.4 = 0.1 m) of the goal height."""
    return to_goal_height <= 0.25 * lift_height


def move_success(to_goal: float, threshold: float = 0.04) -> bool:
    return to_goal <= threshold


def object_dropped(object_z: float, object_z_init: float) -> bool:
    """Early reset: the object fell more than 0.04 m below its resting height (off the table)."""
    return object_z_init - object_z > 0.04
