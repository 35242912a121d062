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

from agents.loop import Learner
from imitate_data import load_dataset


def time_updates(learner: Learner, count: int) -> float:
    start = time.perf_counter()
    learner.update(count)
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
        base = Learner.build(name, dataset, steps=100_000, seed=0, precision="bf16")
        compiled = type(base.algorithm).compiled
        variants = {"all compiled": compiled} | {
            f"{method} eager": tuple(m for m in compiled if m != method) for method in compiled} | {"all eager": ()}
        runs = {}
        for label, methods in variants.items():
            learner = base.twin()  # the same prepared data, networks drawn afresh from the seed
            learner.algorithm.compiled = methods
            learner.compile()
            runs[label] = learner
        for learner in runs.values():
            time_updates(learner, getattr(base.config, "disc_steps", 0) + 40)
        seconds: dict[str, list[float]] = {label: [] for label in runs}
        for _ in range(args.rounds):
            for label, learner in runs.items():
                seconds[label].append(time_updates(learner, args.updates) / args.updates)
        print(f"{name}: all compiled {1e3 * statistics.median(seconds['all compiled']):.2f} ms per update")
        for label in list(runs)[1:]:
            ratio = statistics.median(e / c for e, c in zip(seconds[label], seconds["all compiled"]))
            print(f"  {label}: {1e3 * statistics.median(seconds[label]):.2f} ms, all compiled is {ratio:.3f}x faster")


if __name__ == "__main__":
    main()
