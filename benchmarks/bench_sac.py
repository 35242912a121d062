"""Steps/s of the zoo's SAC trainer (environment step, action, one update), float32 with
torch's default Adam (how hopper was trained) against bf16 autocast with fused Adam
(``--bf16 --fused-adam``), side by side on one core.

    taskset -c 0 python benchmarks/bench_sac.py --task halfcheetah --steps 2000 --rounds 3

Each configuration trains a fresh agent for ``--steps`` steps after a 256-step warm-up (no
evaluation, no checkpoint); rounds are interleaved and the median is reported.
"""
from __future__ import annotations

import argparse
import dataclasses
import statistics
import tempfile
import time
from pathlib import Path

import torch

from imitate_data.zoo.train import SACConfig, Trainer

CONFIGS = {"fp32": {}, "bf16 + fused Adam": {"bf16": True, "fused_adam": True}}


def steps_per_second(task: str, steps: int, options: dict) -> float:
    warmup = 256  # random actions until one batch is in the buffer
    cfg = SACConfig(task=task, total_steps=warmup, warmup_steps=warmup, eval_every=10**9,
                    checkpoint_minutes=10**6, **options)
    with tempfile.TemporaryDirectory() as run_dir:
        trainer = Trainer(cfg, Path(run_dir))
        trainer.run()
        trainer.cfg = dataclasses.replace(cfg, total_steps=warmup + steps)
        start = time.perf_counter()
        trainer.run()
        return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="halfcheetah")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    rates: dict[str, list[float]] = {name: [] for name in CONFIGS}
    for _ in range(args.rounds):
        for name, options in CONFIGS.items():
            rates[name].append(steps_per_second(args.task, args.steps, options))
    base = statistics.median(rates["fp32"])
    for name, values in rates.items():
        print(f"{args.task:12s} {name:18s} {statistics.median(values):7.1f} steps/s  "
              f"{statistics.median(values) / base:.2f}x")


if __name__ == "__main__":
    main()
