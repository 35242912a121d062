"""What bf16 autocast costs or buys on this CPU: compiled updates of ``train(precision="bf16",
compile=True)`` against ``precision="fp32"``, side by side in one process, interleaved rounds
(the ratio is the median of the rounds' ratios, so drifts of the machine's speed cancel).

    python benchmarks/bench_precision.py [--algorithms recoil smodice] [--rounds 5] [--updates 20]

It prints what ``agents.precision.native_bf16`` says of the CPU, the rule ``precision="auto"``
follows: with AMX (Sapphire Rapids) bf16 was the faster (benchmarks/README.md). On an
AVX2-only CPU bf16 runs emulated products (``agents.bf16``), where autocast's own kernels, the
reference ones, took 14-19x fp32's time.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from agents.loop import Learner
from agents.precision import native_bf16
from imitate_data import load_dataset


def seconds_per_update(learner: Learner, count: int) -> float:
    start = time.perf_counter()
    learner.update(count)
    return (time.perf_counter() - start) / count


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algorithms", nargs="+", default=["recoil", "smodice"])
    parser.add_argument("--dataset", default="hopper-random+expert")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--updates", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"CPU capability {torch.backends.cpu.get_cpu_capability()}, native bf16: {native_bf16()}")
    dataset = load_dataset(args.dataset)
    for name in args.algorithms:
        fp32 = Learner.build(name, dataset, steps=100_000, seed=0, precision="fp32")
        learners = {"fp32": fp32, "bf16": fp32.twin(precision="bf16")}
        for learner in learners.values():
            learner.compile()
            learner.update(getattr(fp32.config, "disc_steps", 0) + 10)  # compilation and warm-up
        seconds: dict[str, list[float]] = {label: [] for label in learners}
        for _ in range(args.rounds):
            for label, learner in learners.items():
                seconds[label].append(seconds_per_update(learner, args.updates))
        ratio = statistics.median(b / f for b, f in zip(seconds["bf16"], seconds["fp32"]))
        print(f"{name}: fp32 {1e3 * statistics.median(seconds['fp32']):.1f} ms, "
              f"bf16 {1e3 * statistics.median(seconds['bf16']):.1f} ms per update: bf16 takes {ratio:.2f}x fp32's time")


if __name__ == "__main__":
    main()
