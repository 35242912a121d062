"""The scripted experts of the goal-conditioned tasks: the maze planner, each expert's success, the
medium's noise rule, and the policies' identity."""
from __future__ import annotations

from collections import deque
from itertools import product

import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")

from imitate_data import experts, goals, policies  # noqa: E402
from imitate_data.collect import base_seed, episode_returns, evaluate, roll_out  # noqa: E402
from imitate_data.files import sha256_file  # noqa: E402
from imitate_data.registry import GOAL_TASKS  # noqa: E402


def free_cells(expert: experts.MazeExpert) -> list[tuple[int, int]]:
    return [tuple(int(i) for i in cell) for cell in zip(*np.nonzero(expert.free))]


def distances_from(expert: experts.MazeExpert, goal: tuple[int, int]) -> dict[tuple[int, int], int]:
    """Steps between free cells, counted here by a search of the test's own."""
    seen, frontier = {goal: 0}, deque([goal])
    while frontier:
        cell = frontier.popleft()
        for near in ((cell[0] + 1, cell[1]), (cell[0] - 1, cell[1]), (cell[0], cell[1] + 1), (cell[0], cell[1] - 1)):
            if expert.free[near] and near not in seen:
                seen[near] = seen[cell] + 1
                frontier.append(near)
    return seen


@pytest.mark.parametrize("task", ["pointmaze-umaze", "pointmaze-medium", "pointmaze-large"])
def test_the_planner_gives_a_shortest_path_between_every_two_free_cells(task):
    expert = experts.MazeExpert.of(goals.make_env(task))
    cells = free_cells(expert)
    for goal in cells:
        distance = distances_from(expert, goal)
        for start in cells:
            path = expert.path(start, goal)
            assert path[0] == start and path[-1] == goal and len(path) == distance[start] + 1
            for a, b in zip(path, path[1:]):
                assert expert.free[b] and abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1


def test_the_expert_reaches_the_goal_from_every_free_cell_of_umaze():
    env = goals.make_env("pointmaze-umaze")
    expert = experts.MazeExpert.of(env)
    cells = free_cells(expert)
    assert len(cells) == 7
    layout = goals.layout(env)
    position, goal_at = slice(layout["observation"][0], layout["observation"][0] + 2), slice(*layout["desired_goal"])
    rng = np.random.default_rng(0)
    for k, (start, goal) in enumerate(product(cells, cells)):
        if start == goal:
            continue
        obs, _ = env.reset(seed=k, options={"reset_cell": np.array(start), "goal_cell": np.array(goal)})
        assert expert.cell(obs[position]) == start and expert.cell(obs[goal_at]) == goal
        for _ in range(300):
            obs, _, terminated, truncated, info = env.step(expert(obs, rng))
            if terminated or truncated:
                break
        assert info["success"], (start, goal)  # still at the goal when the episode ends


@pytest.mark.parametrize("task", sorted(GOAL_TASKS))
def test_each_expert_succeeds_on_seeded_episodes(task):
    env = goals.make_env(task)
    outcome = evaluate(env, policies.load_policy(task, "expert"), base_seed(task, "test"), 10, progress=False)
    assert outcome.success_rate >= 0.9, outcome
    random = evaluate(env, policies.load_policy(task, "random", env.action_space), base_seed(task, "test"), 10,
                      progress=False)
    assert random.success_rate < 0.5 and random.mean_return < outcome.mean_return


@pytest.mark.parametrize("task", ["pointmaze-umaze", "fetch-reach"])
def test_a_roll_out_reports_whether_each_episode_ended_at_its_goal(task):
    """The agents' evaluation: the expert reaches the goal, a policy that never moves does not,
    and the returns are ``episode_returns``'s."""
    env = goals.make_env(task)
    expert, rng = policies.load_policy(task, "expert"), np.random.default_rng(0)
    reached = roll_out(env, lambda obs: expert(obs, rng), 5, seed_base=100)
    idle = roll_out(env, lambda obs: np.zeros(env.action_space.shape, env.action_space.dtype), 5, seed_base=100)
    assert reached.successes.dtype == bool and reached.successes.shape == (5,)
    assert reached.success_rate >= 0.8 and idle.success_rate <= 0.2
    assert idle.returns.tolist() == episode_returns(env, lambda obs: np.zeros(env.action_space.shape), 5, 100).tolist()


def test_a_roll_out_on_a_task_without_goals_reports_no_success():
    from imitate_data.envs import make_env
    from imitate_data.registry import env_id

    env = make_env(env_id("hopper"))
    assert roll_out(env, lambda obs: np.zeros(env.action_space.shape), 2, seed_base=0).successes is None


def test_the_medium_replaces_actions_with_uniform_ones_at_its_rate():
    env = goals.make_env("fetch-reach")
    expert = experts.policy("fetch-reach", "expert", env)
    obs, _ = env.reset(seed=0)
    never = experts.NoisyExpert(expert, 0.0, env.action_space)
    always = experts.NoisyExpert(expert, 1.0, env.action_space)
    np.testing.assert_array_equal(never(obs, np.random.default_rng(1)), expert(obs, np.random.default_rng(1)))
    rng = np.random.default_rng(1)
    rng.random()  # the draw that decides
    np.testing.assert_array_equal(always(obs, np.random.default_rng(1)),
                                  rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32))
    medium = experts.policy("fetch-reach", "medium", env)
    assert medium.epsilon == experts.MEDIUM_EPSILON["fetch-reach"]
    rng = np.random.default_rng(2)
    replaced = np.mean([not np.array_equal(medium(obs, rng), expert(obs, rng)) for _ in range(2000)])
    assert replaced == pytest.approx(medium.epsilon, abs=0.03)


def test_scripted_policies_are_named_by_the_registry_and_identified_by_their_code():
    for task in GOAL_TASKS:
        assert policies.policy_hash(task, "expert") == policies.policy_hash(task, "medium") == \
            sha256_file(experts.__file__)
        assert policies.policy_hash(task, "random") is None
        assert isinstance(policies.load_policy(task, "expert"), experts.EXPERTS[task])
        assert isinstance(policies.load_policy(task, "medium"), experts.NoisyExpert)
    with pytest.raises(ValueError, match="no scripted 'expert-ish' policy"):
        experts.policy("fetch-push", "expert-ish", goals.make_env("fetch-push"))
