"""2D point navigation through one of two slits (paper Section 5.1.2), with its scripted demonstrator."""

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

ARENA_HALF_SIZE = 1.0
# The wall is the band |x| <= WALL_HALF_THICKNESS, solid except for the slits.
WALL_HALF_THICKNESS = 0.025
SLIT_CENTERS_Y = (0.5, -0.5)
# Narrow enough that the noisy demonstrator (ACTION_NOISE_STD in sb3_coql.datasets.navigation) clips the
# wall in 25-35% of its episodes, mostly at a slit's edge, wide enough that the noiseless one never does.
SLIT_WIDTH = 0.15
START_POSITION = (-0.7, 0.0)
GOAL_POSITION = (0.7, 0.0)
# Largest change of each coordinate in one step (the action box is [-1, 1]^2): an optimal episode takes 26 steps.
MAX_SPEED = 0.05
# Version 0 (``sb3_coql/Navigation-v0``): the goal disc's nearest point is exactly 26 full-speed steps from the
# start, so a policy one hair inside the action bound on any step needs a 27th (every success of the v1 datasets'
# tables, benchmarks/results/navigation/goal_slack.md).
GOAL_RADIUS = 0.1
# Version 1 (``sb3_coql/Navigation-v1``) widens the disc by half a step: the optimum stays 26 steps (return -25)
# and a policy that loses less than half a step of progress over its episode still ends at it.
GOAL_SLACK_STEPS = 0.5
GOAL_RADIUS_V1 = GOAL_RADIUS + GOAL_SLACK_STEPS * MAX_SPEED
# The demonstrator slowed to speed 0.2 needs 165 steps without noise and up to about 290 with it, so the
# time limit leaves room for even the slowest noisy demonstrations to reach the goal.
MAX_EPISODE_STEPS = 300

STEP_REWARD = -1.0
GOAL_REWARD = 0.0
COLLISION_REWARD = -100.0

RENDER_SIZE = 256
AGENT_RENDER_RADIUS = 0.03
_BACKGROUND_COLOR = (245, 245, 245)
_WALL_COLOR = (40, 40, 40)
_GOAL_COLOR = (60, 180, 75)
_START_COLOR = (150, 150, 220)
_AGENT_COLOR = (220, 40, 40)


def _slit_containing(y: float) -> int | None:
    """Index of the slit whose open interval contains ``y``, or ``None`` when ``y`` is in front of solid wall."""
    for index, center in enumerate(SLIT_CENTERS_Y):
        if abs(y - center) < SLIT_WIDTH / 2:
            return index
    return None


def first_contact(start: np.ndarray, end: np.ndarray) -> float | None:
    """
    Fraction of the move ``start -> end`` at which it first touches the arena boundary or the solid wall.

    The whole segment is checked, not only its end, so that a fast step cannot tunnel through the wall.

    :param start: position before the move, inside the free space
    :param end: position the move would reach without obstacles
    :return: ``t`` in ``[0, 1]`` of the first contact, or ``None`` when the move is free
    """
    delta = end - start
    contacts = []

    # The arena is convex and ``start`` is inside it, so the segment leaves it only by crossing a side.
    for axis in range(2):
        if abs(end[axis]) > ARENA_HALF_SIZE:
            bound = np.sign(end[axis]) * ARENA_HALF_SIZE
            contacts.append((bound - start[axis]) / delta[axis])

    # Part of the move inside the wall band |x| <= h, as an interval [t_in, t_out] of the segment.
    if delta[0] != 0.0:
        t_a = (-WALL_HALF_THICKNESS - start[0]) / delta[0]
        t_b = (WALL_HALF_THICKNESS - start[0]) / delta[0]
        t_in, t_out = max(min(t_a, t_b), 0.0), min(max(t_a, t_b), 1.0)
    elif abs(start[0]) <= WALL_HALF_THICKNESS:
        t_in, t_out = 0.0, 1.0
    else:
        t_in, t_out = 1.0, 0.0  # never in the band
    if t_in <= t_out:
        y_in = start[1] + t_in * delta[1]
        slit = _slit_containing(y_in)
        if slit is None:
            contacts.append(t_in)
        elif delta[1] != 0.0:
            # Slits are separated by solid wall, so leaving the slit's y-range inside the band is a collision.
            edge = SLIT_CENTERS_Y[slit] + np.sign(delta[1]) * SLIT_WIDTH / 2
            t_edge = (edge - start[1]) / delta[1]
            if t_edge <= t_out:
                contacts.append(t_edge)

    return float(min(contacts)) if contacts else None


class NavigationEnv(gym.Env):
    """
    A point agent moves from a fixed start to a fixed goal disc through one of two slits in a wall.

    Observation: the agent's position ``(x, y)`` in ``[-1, 1]^2``.
    Action: a velocity command in ``[-1, 1]^2``; a step moves the agent by ``MAX_SPEED * action``.
    Reward: ``-1`` every step that ends outside the goal, ``0`` on the step reaching it (which terminates),
    ``-100`` on touching the arena boundary or the wall outside a slit (which also terminates, the agent
    stopping at the contact point). The time limit (``MAX_EPISODE_STEPS``) comes from the registration.

    ``info`` always holds ``is_success`` (the goal was reached) and ``collision`` (this step hit an obstacle),
    the same keys on reset and every step, as Minari's ``DataCollector`` requires.

    :param render_mode: ``None`` or ``"rgb_array"``
    :param goal_radius: radius of the goal disc: ``GOAL_RADIUS`` in version 0, ``GOAL_RADIUS_V1`` in version 1
        (the registered ids pass it)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, render_mode: str | None = None, goal_radius: float = GOAL_RADIUS) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        # The disc must lie in free space right of the wall, or the start-to-goal geometry (and the optimum) breaks.
        largest = GOAL_POSITION[0] - WALL_HALF_THICKNESS
        if not 0.0 < goal_radius < largest:
            raise ValueError(
                f"goal_radius must be in (0, {largest}) so that the goal disc clears the wall, got {goal_radius}"
            )
        self.render_mode = render_mode
        self.goal_radius = float(goal_radius)
        self.observation_space = spaces.Box(-ARENA_HALF_SIZE, ARENA_HALF_SIZE, shape=(2,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._position = np.array(START_POSITION, dtype=np.float64)

    @property
    def position(self) -> np.ndarray:
        """Current position of the agent (a copy)."""
        return self._position.copy()

    def _observation(self) -> np.ndarray:
        return self._position.astype(np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """
        Put the agent back at the fixed start.

        :param seed: seeds ``self.np_random`` (the start itself is deterministic)
        :param options: ``{"position": (x, y)}`` starts from that free position instead, e.g. for tests
        :return: the observation and ``info``
        """
        super().reset(seed=seed)
        position = START_POSITION if options is None else options.get("position", START_POSITION)
        self._position = np.array(position, dtype=np.float64)
        return self._observation(), {"is_success": False, "collision": False}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """
        Move by ``MAX_SPEED * clip(action, -1, 1)``, stopping at the first obstacle touched.

        :param action: velocity command, shape ``(2,)``
        :return: observation, reward, terminated, truncated (always False here), info
        """
        velocity = np.clip(np.asarray(action, dtype=np.float64).reshape(2), -1.0, 1.0)
        target = self._position + MAX_SPEED * velocity
        contact = first_contact(self._position, target)
        collision = contact is not None
        if collision:
            self._position = self._position + contact * (target - self._position)
            # Keep the observation inside its Box despite float rounding at the contact point.
            self._position = np.clip(self._position, -ARENA_HALF_SIZE, ARENA_HALF_SIZE)
        else:
            self._position = target
        success = not collision and bool(np.linalg.norm(self._position - GOAL_POSITION) <= self.goal_radius)

        if collision:
            reward = COLLISION_REWARD
        elif success:
            reward = GOAL_REWARD
        else:
            reward = STEP_REWARD
        info = {"is_success": success, "collision": collision}
        return self._observation(), reward, collision or success, False, info

    def render(self) -> np.ndarray | None:
        """Top-down RGB image of the arena, wall, slits, start, goal and agent (numpy only)."""
        if self.render_mode != "rgb_array":
            return None
        # Pixel centres in world coordinates; image rows go from top (y = +1) to bottom (y = -1).
        coords = (np.arange(RENDER_SIZE) + 0.5) / RENDER_SIZE * 2 * ARENA_HALF_SIZE - ARENA_HALF_SIZE
        xs, ys = np.meshgrid(coords, coords[::-1])
        image = np.empty((RENDER_SIZE, RENDER_SIZE, 3), dtype=np.uint8)
        image[:] = _BACKGROUND_COLOR

        in_slit = np.zeros_like(xs, dtype=bool)
        for center in SLIT_CENTERS_Y:
            in_slit |= np.abs(ys - center) < SLIT_WIDTH / 2
        # At least one pixel wide so the wall stays visible at small render sizes.
        half_thickness = max(WALL_HALF_THICKNESS, ARENA_HALF_SIZE / RENDER_SIZE)
        image[(np.abs(xs) <= half_thickness) & ~in_slit] = _WALL_COLOR

        def disc(center: tuple[float, float] | np.ndarray, radius: float) -> np.ndarray:
            return (xs - center[0]) ** 2 + (ys - center[1]) ** 2 <= radius**2

        image[disc(GOAL_POSITION, self.goal_radius)] = _GOAL_COLOR
        image[disc(START_POSITION, AGENT_RENDER_RADIUS)] = _START_COLOR
        image[disc(self._position, AGENT_RENDER_RADIUS)] = _AGENT_COLOR
        return image


def _full_speed_steps_to_goal_edge(goal_radius: float) -> float:
    """The x distance from the start to the goal disc's nearest point, in full-speed steps (26.0 for v0's radius)."""
    return ((GOAL_POSITION[0] - goal_radius) - START_POSITION[0]) / MAX_SPEED


def minimum_steps_to_goal(goal_radius: float = GOAL_RADIUS) -> int:
    """
    A lower bound on the length of any episode that reaches the goal from the start, walls ignored.

    Every point of the goal disc has ``x >= GOAL_POSITION[0] - goal_radius``, and one step changes ``x`` by at most
    ``MAX_SPEED`` (the action box bounds each component by 1), so no action sequence gets there in fewer steps.
    The demonstrator reaches the goal in exactly this many steps through either slit, so its episodes are optimal.

    :param goal_radius: the env's goal radius (26 steps for both versions' radii)
    """
    # Rounded before the ceiling: 1.3 / 0.05 is 26.000000000000004 in floating point.
    return int(np.ceil(round(_full_speed_steps_to_goal_edge(goal_radius), 9)))


def goal_slack_steps(goal_radius: float = GOAL_RADIUS) -> float:
    """
    How many steps of x-progress a policy may lose over an episode and still reach the goal in the optimum's
    number of steps: the fewest steps' worth of distance minus the distance itself (0 for version 0, 0.5 for 1).

    :param goal_radius: the env's goal radius
    """
    return round(minimum_steps_to_goal(goal_radius) - _full_speed_steps_to_goal_edge(goal_radius), 9)


def optimal_return(goal_radius: float = GOAL_RADIUS) -> float:
    """
    Return of a shortest episode: ``STEP_REWARD`` on every step but the last, which reaches the goal.

    :param goal_radius: the env's goal radius (-25 for both versions' radii)
    """
    return (minimum_steps_to_goal(goal_radius) - 1) * STEP_REWARD + GOAL_REWARD


class NavigationDemonstrator:
    """
    Scripted demonstrator for :class:`NavigationEnv`: picks one of the two slits at random per episode and moves at
    the action box's full speed, ``x`` always at +1 (towards the goal) and ``y`` at up to +-1: towards the slit's
    centre line until the wall is passed, then towards the goal's.

    Moving in ``x`` at the box's limit on every step makes the episodes as short as any can be
    (:func:`minimum_steps_to_goal`): 26 steps, return -25. (Version 0 of the datasets took unit-length steps
    towards waypoints, 33 steps, which a policy using the box's diagonals could beat.) The slit's centre line is
    reached after 10 steps, long before the wall, so the crossing itself is straight.

    Call :meth:`reset` at the start of every episode, then ``demonstrator(observation)`` each step.

    :param seed: seed of the slit choices
    """

    def __init__(self, seed: int | np.random.SeedSequence | None = None) -> None:
        self._rng = np.random.default_rng(seed)
        self.slit = 0
        self.reset()

    def reset(self, slit: int | None = None) -> int:
        """
        Start a new episode.

        :param slit: index into ``SLIT_CENTERS_Y`` to go through; drawn uniformly at random when ``None``
        :return: the slit chosen
        """
        self.slit = int(self._rng.integers(len(SLIT_CENTERS_Y))) if slit is None else slit
        return self.slit

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        """
        Full-speed action towards the goal, through the episode's slit.

        :param observation: the agent's position
        :return: action in the box, shape ``(2,)``, float32
        """
        x, y = np.asarray(observation, dtype=np.float64)
        # Until the agent is past the wall (noise can carry it back), it lines up with its slit.
        target_y = SLIT_CENTERS_Y[self.slit] if x <= WALL_HALF_THICKNESS else GOAL_POSITION[1]
        # Proportional in the last step before a target, so the agent lands on it instead of oscillating around it.
        command = np.array([GOAL_POSITION[0] - x, target_y - y]) / MAX_SPEED
        return np.clip(command, -1.0, 1.0).astype(np.float32)
