"""Updates/s of each algorithm at its default batch on one core: the package's loop (batches
sampled on-device from TorchTransitions, bf16 autocast, fused Adam, the algorithm's
``compiled`` losses through torch.compile, as ``train(precision="bf16", compile=True)``)
against a plain eager reference written as CORL would (numpy batches converted per step,
float32, torch's default Adam), same networks, same update code and batch.

    taskset -c 0 python benchmarks/bench_agents.py [--algorithms recoil bc] [--updates 40]

Measured on a small hopper-random+expert variant built from a throwaway zoo in a temporary
Minari root (the data's content does not change the cost of an update). Interleaved rounds
(reference, then ours); the rates are medians over rounds and the ratio is the median of the
rounds' ours / reference, so that drifts of the machine's speed cancel within a round.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from agents import ALGORITHMS
from agents.data import prepare, transform
from agents.loop import compile_losses, make_config


def small_dataset():
    from imitate_data import DatasetSizes, load_dataset

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from conftest import make_zoo

    root = Path(tempfile.mkdtemp())
    make_zoo(root / "zoo")
    os.environ.update(IMITATE_DATA_ZOO=str(root / "zoo"), MINARI_DATASETS_PATH=str(root / "minari"))
    sizes = DatasetSizes(offline_steps=20_000, expert_trajectories=20, few_expert_trajectories=10,
                         expert_split_steps=1000, reference_episodes=2)
    return load_dataset("hopper-random+expert", sizes=sizes, progress=False)


def ours(algorithm, data, updates: int, generator) -> float:
    start = time.perf_counter()
    for _ in range(updates):
        batch = data.sample(algorithm.batch_sizes, generator, algorithm.batch_keys)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            algorithm.update(batch)
    return updates / (time.perf_counter() - start)


def as_corl(algorithm) -> None:
    """CORL's optimiser: torch.optim.Adam with its default (unfused) kernels."""
    for module in algorithm.modules.values():
        if isinstance(module, torch.optim.Adam):
            for group in module.param_groups:
                group["fused"] = False


def corl_reference(algorithm, expert, offline, updates: int, rng) -> float:
    """CORL style: sample numpy indices, build float32 tensors from numpy each step, fp32,
    unfused Adam."""
    sources = {"expert": expert, "offline": offline}
    start = time.perf_counter()
    for _ in range(updates):
        batch = {}
        for key, n in algorithm.batch_sizes.items():
            if key in sources:
                batch[key] = {k: torch.tensor(v) for k, v in sources[key].sample(n, rng).items()}
            else:  # d0 batches
                split = offline if key == "initial" else expert
                batch[key] = torch.tensor(split.sample_initial_observations(n, rng))
        algorithm.update(batch)
    return updates / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algorithms", nargs="*", default=list(ALGORITHMS))
    parser.add_argument("--updates", type=int, default=40)
    parser.add_argument("--rounds", type=int, default=9)
    args = parser.parse_args()
    torch.set_num_threads(1)
    dataset = small_dataset()
    print(f"{'algorithm':18s} {'batch':>16s} {'reference/s':>12s} {'ours/s':>8s} {'ratio':>6s}")
    for name in args.algorithms:
        cls = ALGORITHMS[name]
        # Discriminator-based methods: time the agent's update, not the pretraining phase.
        cfg = make_config(cls, {"disc_steps": 0} if "disc_steps" in cls.Config.__dataclass_fields__ else {})
        flags = getattr(cfg, "standardize", False), getattr(cfg, "absorbing", False)
        data = prepare(dataset, *flags)
        expert, offline, _, _ = transform(dataset, *flags)  # the same splits, as numpy
        torch.manual_seed(0)
        reference_algorithm, algorithm = (cls(data.obs_dim, data.act_dim, cfg, 10 * args.updates) for _ in range(2))
        as_corl(reference_algorithm)
        compile_losses(algorithm)
        generator, rng = torch.Generator().manual_seed(0), np.random.default_rng(0)
        ours(algorithm, data, 3, generator)  # compilation, not timed
        ref, fast = [], []
        for _ in range(args.rounds):
            ref.append(corl_reference(reference_algorithm, expert, offline, args.updates, rng))
            fast.append(ours(algorithm, data, args.updates, generator))
        batch = "+".join(f"{v}" for v in algorithm.batch_sizes.values())
        ratio = statistics.median(f / r for f, r in zip(fast, ref))
        print(f"{name:18s} {batch:>16s} {statistics.median(ref):12.1f} {statistics.median(fast):8.1f} {ratio:6.2f}x")


if __name__ == "__main__":
    main()
