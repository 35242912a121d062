"""What the views for other libraries cost on a full-size split: building ``to_torchrl()`` and
``to_d3rlpy()``, and batches/s of their samplers beside ours (``Transitions.sample`` and
``TorchTransitions.sample``), one thread. Each library is timed where it is installed.

    taskset -c 0 python benchmarks/bench_interop.py [--dataset hopper-random+expert] [--batch 256]
"""
from __future__ import annotations

import argparse
import importlib.util
import statistics
import time

import numpy as np
import torch

from imitate_data import load_dataset


def rate(sample, seconds: float, rounds: int) -> float:
    """Median over ``rounds`` of calls/s of ``sample()`` over about ``seconds`` each."""
    rates = []
    for _ in range(rounds):
        n, start = 0, time.perf_counter()
        while (elapsed := time.perf_counter() - start) < seconds:
            for _ in range(20):
                sample()
            n += 20
        rates.append(n / elapsed)
    return statistics.median(rates)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="hopper-random+expert")
    parser.add_argument("--split", default="offline", choices=["offline", "expert"])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    split = getattr(load_dataset(args.dataset), args.split)
    print(f"{args.dataset} {args.split}: {len(split)} transitions, {split.num_episodes} episodes, batch {args.batch}")
    rng, generator = np.random.default_rng(0), torch.Generator().manual_seed(0)
    print(f"{'Transitions.sample (numpy)':34s} {rate(lambda: split.sample(args.batch, rng), args.seconds, args.rounds):9.0f} batches/s")
    tensors = split.to_torch()
    print(f"{'TorchTransitions.sample':34s} {rate(lambda: tensors.sample(args.batch, generator), args.seconds, args.rounds):9.0f} batches/s")
    if importlib.util.find_spec("torchrl") is not None:
        from torchrl.data import TensorDictReplayBuffer, TensorStorage  # imported before the build is timed

        start = time.perf_counter()
        buffer = split.to_torchrl(batch_size=args.batch)
        built = time.perf_counter() - start
        print(f"{'to_torchrl() + buffer.sample()':34s} {rate(buffer.sample, args.seconds, args.rounds):9.0f} batches/s "
              f"(built in {built * 1e3:.1f} ms)")
        # The same views in torchrl's own storage (one gather per field): what PackedStorage saves.
        plain = TensorDictReplayBuffer(storage=TensorStorage(buffer._storage._storage, max_size=len(split)),
                                       batch_size=args.batch)
        print(f"{'  same views, torchrl TensorStorage':34s} {rate(plain.sample, args.seconds, args.rounds):9.0f} batches/s")
    else:
        print("torchrl is not installed: pip install 'imitate-data[torchrl]'")
    if importlib.util.find_spec("d3rlpy") is not None:
        start = time.perf_counter()
        dataset = split.to_d3rlpy()
        built = time.perf_counter() - start
        print(f"{'to_d3rlpy() + sample_transition_batch':34s} "
              f"{rate(lambda: dataset.sample_transition_batch(args.batch), args.seconds, args.rounds):9.0f} batches/s "
              f"(built in {built:.1f} s)")
    else:
        print("d3rlpy is not installed: pip install 'imitate-data[d3rlpy]' (in its own environment: it pins gymnasium==1.0.0)")


if __name__ == "__main__":
    main()
