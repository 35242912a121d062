"""The scripted experts of the goal-conditioned tasks and their medium level: policies written as
code, not weights, acting on the flat state of ``goals`` (entries found through its layout).

- PointMaze (``MazeExpert``): breadth-first search over the maze's free cells (4-neighbours)
  gives, for every goal cell, the next cell of a shortest path from every cell. The expert steers
  the point mass to the centre of the next cell from the one it is in (to the goal itself once in
  the goal's cell) with a PD controller, ``clip(10 (target - position) - velocity)``: the gains
  of D4RL's maze2d waypoint controller, which made the maze2d data.
- FetchReach (``ReachExpert``): the gripper driven to the goal by a proportional controller.
- FetchPush (``PushExpert``): go behind the block, on the side away from the goal (above the
  block's height where the way there passes the block), come down, and push the block to the
  goal with the gripper aimed at the point where it stands when the block is there, correcting
  the sideways offset; stop once the block is within ``PushExpert.stop`` of the goal.
- medium (``NoisyExpert``, every task): the expert with each action replaced, with probability
  ``MEDIUM_EPSILON[task]``, by a uniform random one. D4RL's medium policies score about a third
  of their expert's return; epsilon is set per task to about a third of the way from random to
  expert (datasets.md gives the measured returns and success rates).

The experts take no random draws and no state: an action depends on the observation alone (the
medium's noise on the generator it is given, ``policies.Policy``), so an episode depends only on
its seeds. The policy that records a task is chosen here, by the task's name (``policy``), never by
anything read from data. Datasets record the sha256 of this file (``code_sha256``) as their
policies' identity, so that an edit here makes their sources stale, as a replaced zoo checkpoint
does.
"""
from __future__ import annotations

from collections import deque
from functools import cache
from pathlib import Path

import gymnasium as gym
import numpy as np

from imitate_data import goals
from imitate_data.files import sha256_file

# Measured over 100 episodes each before they were set (normalised score of the medium policy): umaze
# 45 at 0.85, medium 37 at 0.85, large 37 at 0.85; reach 38 at 0.7, 31 at 0.75; push 46 at 0.2, 35 at 0.25.
MEDIUM_EPSILON = {"pointmaze-umaze": 0.88, "pointmaze-medium": 0.85, "pointmaze-large": 0.85,
                  "fetch-reach": 0.75, "fetch-push": 0.25}
_NEIGHBOURS = ((-1, 0), (1, 0), (0, -1), (0, 1))


class MazeExpert:
    """Shortest paths over the maze's cells, followed waypoint by waypoint with a PD controller."""

    name = "expert"
    summary = "breadth-first shortest path over the maze's cells, its waypoints followed by a PD controller"
    p_gain, d_gain = 10.0, 1.0

    def __init__(self, maze_map: list[list], scaling: float, layout: dict[str, list[int]]):
        self.free = np.array([[cell != 1 for cell in row] for row in maze_map])
        self.scaling = float(scaling)
        rows, cols = self.free.shape
        self.x_center, self.y_center = cols / 2 * self.scaling, rows / 2 * self.scaling
        self._position = slice(layout["observation"][0], layout["observation"][0] + 2)
        self._velocity = slice(layout["observation"][0] + 2, layout["observation"][0] + 4)
        self._goal = slice(*layout["desired_goal"])
        # next_cell[goal row, goal col, row, col]: the cell after (row, col) on a shortest path to the goal
        self.next_cell = np.full((rows, cols, rows, cols, 2), -1, np.int64)
        for goal in zip(*np.nonzero(self.free)):
            self.next_cell[goal][goal] = goal
            frontier = deque([goal])
            while frontier:
                cell = frontier.popleft()
                for dr, dc in _NEIGHBOURS:
                    near = (cell[0] + dr, cell[1] + dc)
                    if self.free[near] and self.next_cell[goal][near][0] < 0:
                        self.next_cell[goal][near] = cell
                        frontier.append(near)

    @classmethod
    def of(cls, env: gym.Env) -> MazeExpert:
        """The expert of the maze ``env`` (from ``goals.make_env``) exposes."""
        maze = env.unwrapped.maze
        return cls(maze.maze_map, maze.maze_size_scaling, goals.layout(env))

    def cell(self, xy: np.ndarray) -> tuple[int, int]:
        """The (row, col) of the cell holding the point ``xy`` (the environment's convention)."""
        return int((self.y_center - xy[1]) // self.scaling), int((xy[0] + self.x_center) // self.scaling)

    def centre(self, cell: tuple[int, int]) -> np.ndarray:
        return np.array([(cell[1] + 0.5) * self.scaling - self.x_center, self.y_center - (cell[0] + 0.5) * self.scaling])

    def path(self, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
        """The cells from ``start`` to ``goal`` that the expert's waypoints follow."""
        cells = [start]
        while cells[-1] != goal:
            cells.append(tuple(int(i) for i in self.next_cell[goal][cells[-1]]))
        return cells

    def __call__(self, observation: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        position, goal = observation[self._position], observation[self._goal]
        here, there = self.cell(position), self.cell(goal)
        target = goal if here == there else self.centre(tuple(self.next_cell[there][here]))
        action = self.p_gain * (target - position) - self.d_gain * observation[self._velocity]
        return np.clip(action, -1.0, 1.0).astype(np.float32)


class ReachExpert:
    """The gripper driven straight to the goal (Fetch moves it by at most 5 cm a step)."""

    name = "expert"
    summary = "the gripper driven to the goal by a proportional controller"
    gain = 10.0

    def __init__(self, layout: dict[str, list[int]]):
        start = layout["observation"][0]
        self._gripper, self._goal = slice(start, start + 3), slice(*layout["desired_goal"])

    @classmethod
    def of(cls, env: gym.Env) -> ReachExpert:
        return cls(goals.layout(env))

    def __call__(self, observation: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        action = np.zeros(4)
        action[:3] = self.gain * (observation[self._goal] - observation[self._gripper])
        return np.clip(action, -1.0, 1.0).astype(np.float32)


class PushExpert:
    """Behind the block, down, push (the gripper stays closed in FetchPush). Distances in metres."""

    name = "expert"
    summary = "the gripper behind the block, down, and pushing it to the goal"
    gain = 10.0
    behind = 0.055  # from the block's centre to where a push starts (the block is 5 cm wide)
    contact = 0.04  # from the block's centre to the gripper while it pushes
    aligned = 0.02  # sideways offset beyond which the gripper goes behind the block again
    lift = 0.08  # above the block's centre, to pass over it
    clear = 0.05  # the way to the start of a push passes at least this far from the block, or goes above it
    stop = 0.015  # the block is this close to the goal: stand still

    def __init__(self, layout: dict[str, list[int]]):
        start = layout["observation"][0]
        self._gripper, self._block = slice(start, start + 3), slice(start + 3, start + 6)
        self._goal = slice(*layout["desired_goal"])

    @classmethod
    def of(cls, env: gym.Env) -> PushExpert:
        return cls(goals.layout(env))

    def target(self, gripper: np.ndarray, block: np.ndarray, goal: np.ndarray) -> np.ndarray | None:
        """Where the gripper heads next (None: stay)."""
        to_goal = goal[:2] - block[:2]
        distance = np.linalg.norm(to_goal)
        if distance <= self.stop:
            return None
        direction = to_goal / distance
        offset = gripper[:2] - block[:2]
        along = offset @ direction
        sideways = offset - along * direction
        low = gripper[2] < block[2] + 0.015
        if along < -0.02 and np.linalg.norm(sideways) < self.aligned and low:
            return np.r_[goal[:2] - self.contact * direction - sideways, block[2]]
        start = block[:2] - self.behind * direction
        way = start - gripper[:2]
        length = np.linalg.norm(way)
        nearest = np.clip((block[:2] - gripper[:2]) @ way / max(length ** 2, 1e-12), 0.0, 1.0)
        passes_block = np.linalg.norm(gripper[:2] + nearest * way - block[:2]) <= self.clear
        if length < 0.01 or (low and not passes_block):
            return np.r_[start, block[2]]
        if passes_block and gripper[2] < block[2] + 0.8 * self.lift:
            return np.r_[gripper[:2], block[2] + self.lift]  # rise before crossing
        return np.r_[start, block[2] + self.lift]

    def __call__(self, observation: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        gripper = observation[self._gripper]
        target = self.target(gripper, observation[self._block], observation[self._goal])
        action = np.zeros(4)
        if target is not None:
            action[:3] = self.gain * (target - gripper)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


class NoisyExpert:
    """The medium level: the expert's action, or with probability ``epsilon`` a uniform random one."""

    name = "medium"

    def __init__(self, expert, epsilon: float, action_space: gym.spaces.Box):
        self.expert, self.epsilon = expert, float(epsilon)
        self.low, self.high = action_space.low.astype(np.float32), action_space.high.astype(np.float32)

    def __call__(self, observation: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        action = self.expert(observation, rng)
        if rng.random() < self.epsilon:
            return rng.uniform(self.low, self.high).astype(np.float32)
        return action


EXPERTS = {"pointmaze-umaze": MazeExpert, "pointmaze-medium": MazeExpert, "pointmaze-large": MazeExpert,
           "fetch-reach": ReachExpert, "fetch-push": PushExpert}


def policy(task: str, level: str, env: gym.Env):
    """The ``level`` ("expert" or "medium") policy that records ``task`` in ``env`` (``goals.make_env(task)``)."""
    expert = EXPERTS[task].of(env)
    if level == "expert":
        return expert
    if level == "medium":
        return NoisyExpert(expert, MEDIUM_EPSILON[task], env.action_space)
    raise ValueError(f"{task} has no scripted {level!r} policy (levels: expert, medium).")


def summary(task: str, level: str) -> str:
    """The ``algorithm_name`` of ``task``'s ``level`` data ("expert" or "medium")."""
    expert = f"scripted expert (imitate-data): {EXPERTS[task].summary}"
    if level == "medium":
        return f"{expert}; each action replaced by a uniform random one with probability {MEDIUM_EPSILON[task]}"
    return expert


@cache
def code_sha256() -> str:
    """The identity of every scripted policy: the sha256 of this file."""
    return sha256_file(Path(__file__))
