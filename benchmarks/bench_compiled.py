"""What each compiled method of an algorithm buys: updates of ``train(precision="bf16",
compile=True)`` against the same with one of the algorithm's ``compiled`` methods left eager,
side by side in one process, interleaved rounds (the ratio is the median of the rounds' ratios,
so drifts of the machine's speed cancel within a round).

    python benchmarks/bench_compiled.py --algorithms oril rce smodice [--rounds 11] [--updates 60]

Measured on hopper-random+expert with the task's defaults, after each method's discriminator
pretraining and a warm-up of 40 updates.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from agents import ALGORITHMS
from agents.compile import compile_losses
from agents.data import prepare
from agents.loop import make_config, update_precision
from imitate_data import load_dataset


def build(name: str, data, cfg, compiled: tuple[str, ...]):
    torch.manual_seed(0)
    algorithm = ALGORITHMS[name](data.obs_dim, data.act_dim, cfg, 100_000)
    algorithm.compiled = compiled
    compile_losses(algorithm)
    return algorithm, torch.Generator().manual_seed(0)


def time_updates(algorithm, generator, data, count: int) -> float:
    autocast = update_precision("cpu", "bf16")
    start = time.perf_counter()
    for _ in range(count):
        batch = data.sample(algorithm.batch_sizes, generator, algorithm.batch_keys)
        with autocast:
            algorithm.update(batch)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algorithms", nargs="+", default=["oril", "rce", "smodice"])
    parser.add_argument("--dataset", default="hopper-random+expert")
    parser.add_argument("--rounds", type=int, default=11)
    parser.add_argument("--updates", type=int, default=60)
    args = parser.parse_args()
    torch.set_num_threads(1)
    dataset = load_dataset(args.dataset)
    for name in args.algorithms:
        cls = ALGORITHMS[name]
        cfg = make_config(cls, cls.task_defaults(dataset.composition.task))
        data = prepare(dataset, getattr(cfg, "standardize", False), getattr(cfg, "absorbing", False))
        variants = {"all compiled": cls.compiled} | {
            f"{method} eager": tuple(m for m in cls.compiled if m != method) for method in cls.compiled}
        runs = {label: build(name, data, cfg, compiled) for label, compiled in variants.items()}
        for algorithm, generator in runs.values():
            time_updates(algorithm, generator, data, getattr(cfg, "disc_steps", 0) + 40)
        seconds: dict[str, list[float]] = {label: [] for label in runs}
        for _ in range(args.rounds):
            for label, (algorithm, generator) in runs.items():
                seconds[label].append(time_updates(algorithm, generator, data, args.updates) / args.updates)
        print(f"{name}: all compiled {1e3 * statistics.median(seconds['all compiled']):.2f} ms per update")
        for label in list(runs)[1:]:
            ratio = statistics.median(e / c for e, c in zip(seconds[label], seconds["all compiled"]))
            print(f"  {label}: {1e3 * statistics.median(seconds[label]):.2f} ms, all compiled is {ratio:.3f}x faster")


if __name__ == "__main__":
    main()
