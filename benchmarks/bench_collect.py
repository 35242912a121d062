"""Collection throughput of the builder, measured side by side in one run against
(a) the plain Gymnasium step loop with the same policy (the physical limit here) and
(b) ``minari.DataCollector`` (needs jax: ``pip install "minari[create]"``).

    taskset -c 0 python benchmarks/bench_collect.py --task hopper --steps 30000 [--policy expert]
    taskset -c 0,1 python benchmarks/bench_collect.py --task hopper --steps 50000 --jobs 2

Each loop runs ``--rounds`` times, interleaved, and the median is reported. Writing the
Minari files is timed separately (``write``), for the builder and for DataCollector.

``--jobs N`` (N > 1) also times the builder with ``collect(pool=WorkerPool(N))``, as
``imitate-data build --jobs N`` records: the pool is started (and each worker has made its
environment) before the timing, as a build starts it once for all its sources. Its ratio is to
the one-core plain loop; give the process N cores (``taskset -c 0,1``).

What dominated a build on two cores: the whole recording ran in one process, so the second core
idled; the step loop itself was already at the plain loop's speed (0.97x). What removed it:
episode ``k`` depends only on ``(seed, k)``, so chunks of consecutive episodes go to the workers
(about ``collect.CHUNK_STEPS`` steps each, at most two per worker in flight) and the parent merges
them in order, cutting the last episode as a one-process rollout would: the same bytes
(tests/test_datasets.py). What is left: pickling the episodes back (about 60 bytes a step), the
parent's merge, and the chunks still running when enough steps are in (cancelled, discarded).
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import gymnasium as gym
import numpy as np

from imitate_data import minari_writer, policies
from imitate_data.collect import WorkerPool, collect
from imitate_data.registry import env_id


def step_loop(env: gym.Env, policy, steps: int) -> float:
    """The plain Gymnasium loop: seconds for ``steps`` steps, resetting at episode ends."""
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(policy(obs, rng))
        if terminated or truncated:
            obs, _ = env.reset()
    return time.perf_counter() - start


def builder(task: str, policy, steps: int) -> tuple[float, float]:
    env = gym.make(env_id(task))
    start = time.perf_counter()
    episodes = collect(env, policy, 0, steps=steps, progress=False)
    collect_s = time.perf_counter() - start
    with tempfile.TemporaryDirectory() as root:
        os.environ["MINARI_DATASETS_PATH"] = root
        start = time.perf_counter()
        minari_writer.write_minari_dataset("bench/ours-v0", env, {}, episodes=episodes, sources=["x"] * len(episodes))
        return collect_s, time.perf_counter() - start


def pooled(task: str, policy, steps: int, pool: WorkerPool) -> float:
    env = gym.make(env_id(task))
    start = time.perf_counter()
    collect(env, policy, 0, steps=steps, progress=False, pool=pool)
    return time.perf_counter() - start


def data_collector(task: str, policy, steps: int) -> tuple[float, float] | None:
    try:
        import jax  # noqa: F401  (DataCollector's EpisodeBuffer needs it)
    except ImportError:
        return None
    from minari import DataCollector

    with tempfile.TemporaryDirectory() as root:
        os.environ["MINARI_DATASETS_PATH"] = root
        env = DataCollector(gym.make(env_id(task)))
        collect_s = step_loop(env, policy, steps)
        start = time.perf_counter()
        env.create_dataset("bench/collector-v0", algorithm_name="bench", author="bench",
                           author_email="bench", code_permalink="bench", description="bench")
        return collect_s, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="hopper")
    parser.add_argument("--steps", type=int, default=30_000)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--policy", default="random", choices=["random", "medium", "expert"])
    parser.add_argument("--jobs", type=int, default=1, help="also time the builder in this many processes")
    args = parser.parse_args()
    env = gym.make(env_id(args.task))
    policy = policies.load_policy(args.task, args.policy, env.action_space)
    times: dict[str, list[float]] = {"plain": [], "builder": [], "builder_write": [], "pooled": [],
                                     "collector": [], "collector_write": []}
    pool = WorkerPool(args.jobs) if args.jobs > 1 else None
    if pool is not None:  # started, each worker's environment made: not timed
        collect(env, policy, 1, steps=args.jobs * 2 * 1000, progress=False, pool=pool)
    for _ in range(args.rounds):
        if pool is not None:
            times["pooled"].append(pooled(args.task, policy, args.steps, pool))
        times["plain"].append(step_loop(gym.make(env_id(args.task)), policy, args.steps))
        collect_s, write_s = builder(args.task, policy, args.steps)
        times["builder"].append(collect_s)
        times["builder_write"].append(write_s)
        result = data_collector(args.task, policy, args.steps)
        if result is not None:
            times["collector"].append(result[0])
            times["collector_write"].append(result[1])
    rate = {k: args.steps / statistics.median(v) for k, v in times.items() if v}
    print(f"{args.task}, {args.policy} policy, {args.steps} steps, median of {args.rounds} rounds (steps/s):")
    print(f"  plain gymnasium loop   {rate['plain']:9.0f}")
    print(f"  imitate-data builder   {rate['builder']:9.0f}   ratio to plain {rate['builder'] / rate['plain']:.2f}x"
          f"   (+ Minari write {rate['builder_write']:.0f} steps/s)")
    if "pooled" in rate:
        print(f"  builder, {args.jobs} processes   {rate['pooled']:9.0f}   ratio to plain {rate['pooled'] / rate['plain']:.2f}x"
              f"   (ratio to the one-process builder {rate['pooled'] / rate['builder']:.2f}x)")
    if "collector" in rate:
        print(f"  minari.DataCollector   {rate['collector']:9.0f}   ratio to plain {rate['collector'] / rate['plain']:.2f}x"
              f"   (+ create_dataset {rate['collector_write']:.0f} steps/s)")
    else:
        print("  minari.DataCollector   skipped: jax is not installed (pip install 'minari[create]')")
    if pool is not None:
        pool.shutdown()


if __name__ == "__main__":
    main()
