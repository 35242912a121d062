"""Updates/s of each algorithm at its default batch on one core: the package's loop (batches
sampled on-device from TorchTransitions, bf16 autocast, fused Adam, the algorithm's
``compiled`` losses through torch.compile, as ``train(precision="bf16", compile=True)``)
against a plain eager reference written as CORL would (numpy batches converted per step,
float32, torch's default Adam), same networks, same update code and batch.

    taskset -c 0 python benchmarks/bench_agents.py [--algorithms recoil bc] [--updates 40] [--no-d3rlpy]

Where d3rlpy is installed it first times d3rlpy's BC and TD3PlusBC beside ours (``bc``, and
``oril``, whose core is TD3+BC) on the same split and batch size (``d3rlpy_peers``).

The last four columns: the update's useful matmul FLOPs (``FlopCounterMode``, forward and
backward, from the layer shapes), the rate ours achieves on them, a bf16 ``[2048, 256] @ [256,
256]`` matmul measured in the same rounds on the same core, and the fraction of that rate.

What dominates (``torch.profiler``, 10 compiled bf16 recoil updates on hopper, one core, the
other busy; per-op self time): the matmul kernels, about half of the update (baddbmm 16%, mm
12%, addmm 12%, bmm 9%), run at about 130 GFLOP/s on 3.9 GFLOP while a plain bf16 matmul does
550-700 at the same moment; inductor's pointwise kernels about 25%; casts (``aten::copy_``)
6%; the three Adam steps 6%; dynamo guards and AOT wrappers 5%. The matmuls are slow for their
shapes, measured one by one: the input layers have K = obs + act (14 on hopper) and run at 65-80
GFLOP/s; the twin critics' float32 N = 1 head through ``baddbmm`` takes about 1.4 ms per call
against about 0.1 ms per member through ``addmm``; ``baddbmm``'s bias costs 1.4x a ``bmm``; and
the ensemble's weight gradient (``bmm`` on a transposed input) runs at half a plain matmul's
rate. Tried and reverted (quiet core): one compiled graph per loss with its backward
(``fused_backward``) 0.92x; the narrow float32 heads as product-and-sum 1.00x; float32 input
layers 0.33x; the twin head as ``addmm`` per member 0.97x (compiled, 7 interleaved rounds in one
process against the current code). No change that alters the updates' numbers was kept once the Table 1 campaign
started (its runs resume from checkpoints and must stay one curve).

Measured on a small hopper-random+expert variant built from a throwaway zoo in a temporary
Minari root (the data's content does not change the cost of an update). Interleaved rounds
(reference, then ours); the rates are medians over rounds and the ratio is the median of the
rounds' ours / reference, so that drifts of the machine's speed cancel within a round.
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from agents import ALGORITHMS
from agents.data import transform
from agents.loop import Learner


def small_dataset():
    from imitate_data import DatasetSizes, load_dataset

    from imitate_data.testing import make_zoo

    root = Path(tempfile.mkdtemp())
    make_zoo(root / "zoo")
    os.environ.update(IMITATE_DATA_ZOO=str(root / "zoo"), MINARI_DATASETS_PATH=str(root / "minari"))
    sizes = DatasetSizes(offline_steps=20_000, expert_trajectories=20, few_expert_trajectories=10,
                         expert_split_steps=1000, reference_episodes=2)
    return load_dataset("hopper-random+expert", sizes=sizes, progress=False)


def ours(learner: Learner, updates: int) -> float:
    start = time.perf_counter()
    learner.update(updates)
    return updates / (time.perf_counter() - start)


def useful_flops(learner: Learner) -> int:
    """Matmul FLOPs of one update, forward and backward, counted by ``FlopCounterMode`` from the
    shapes of the mm/addmm/bmm/baddbmm calls it makes (2 m n k each); pointwise work is not
    counted. Measured on an eager update (the counts do not depend on precision or compilation)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        learner.update()
    return counter.get_total_flops()


def bf16_matmul_rate(seconds: float = 0.3, rows: int = 2048, width: int = 256) -> float:
    """FLOP/s of a bf16 ``[rows, width] @ [width, width]`` matmul on this thread and core: the
    AMX rate that the updates' useful work is measured against."""
    a = torch.randn(rows, width, dtype=torch.bfloat16)
    b = torch.randn(width, width, dtype=torch.bfloat16)
    for _ in range(10):
        a @ b
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for _ in range(20):
            a @ b
        n += 20
    return 2 * rows * width * width * n / (time.perf_counter() - start)


def build_learner(name: str, dataset, steps: int) -> Learner:
    """``name`` as ``train(precision="bf16")`` builds it, uncompiled; a discriminator-based method
    without its pretraining phase, so that the agent's update is what is timed."""
    options = {"disc_steps": 0} if "disc_steps" in ALGORITHMS[name].Config.__dataclass_fields__ else {}
    return Learner.build(name, dataset, steps=steps, precision="bf16", **options)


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


# d3rlpy's peers of ours: (our algorithm, d3rlpy's config, the split both train on).
D3RLPY_PEERS = (("bc", "BCConfig", "expert"), ("oril", "TD3PlusBCConfig", "offline"))


def d3rlpy_rates(algo, dataset, batch_size: int, updates: int) -> tuple[float, float]:
    """d3rlpy's updates/s on one pre-sampled batch (the update alone: its own conversion to
    tensors and its step) and with its sampler (``sample_transition_batch`` each step, as ``fit``)."""
    batch = dataset.sample_transition_batch(batch_size)
    start = time.perf_counter()
    for _ in range(updates):
        algo.update(batch)
    alone = updates / (time.perf_counter() - start)
    start = time.perf_counter()
    for _ in range(updates):
        algo.update(dataset.sample_transition_batch(batch_size))
    return alone, updates / (time.perf_counter() - start)


def d3rlpy_peers(dataset, updates: int, rounds: int) -> None:
    """d3rlpy's BC and TD3PlusBC beside ours (``bc``, and ``oril``, whose core is TD3+BC) on the
    same split, batch size, thread and core: updates/s and ours / d3rlpy, eager fp32 and as
    ``train(precision="bf16", compile=True)``."""
    import d3rlpy

    print(f"\n{'vs d3rlpy ' + d3rlpy.__version__:18s} {'batch':>6s} {'d3rlpy/s':>9s} {'+sampler':>9s} "
          f"{'ours fp32':>10s} {'ours bf16+c':>11s} {'fp32 ratio':>10s} {'bf16+c ratio':>12s}")
    for name, config_name, split in D3RLPY_PEERS:
        fast = build_learner(name, dataset, 10 * updates)
        eager = fast.twin(precision="fp32")
        fast.compile()
        batch_size = fast.config.batch_size
        peer_data = getattr(dataset, split).to_d3rlpy()
        peer = getattr(d3rlpy.algos, config_name)(batch_size=batch_size).create(device="cpu:0")
        peer.build_with_dataset(peer_data)
        ours(fast, 3)  # compilation, not timed
        d3rlpy_rates(peer, peer_data, batch_size, 3)
        alone, sampled, fp32, bf16 = [], [], [], []
        for _ in range(rounds):
            a, b = d3rlpy_rates(peer, peer_data, batch_size, updates)
            alone.append(a)
            sampled.append(b)
            fp32.append(ours(eager, updates))
            bf16.append(ours(fast, updates))
        med = statistics.median
        print(f"{name + ' / ' + config_name[:-6]:18s} {batch_size:6d} {med(alone):9.1f} {med(sampled):9.1f} "
              f"{med(fp32):10.1f} {med(bf16):11.1f} {med(f / a for f, a in zip(fp32, alone)):9.2f}x "
              f"{med(f / a for f, a in zip(bf16, alone)):11.2f}x")
    print("ratios: ours / d3rlpy's update alone (one pre-sampled batch); +sampler: d3rlpy sampling each batch itself")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algorithms", nargs="*", default=list(ALGORITHMS))
    parser.add_argument("--updates", type=int, default=40)
    parser.add_argument("--rounds", type=int, default=9)
    parser.add_argument("--no-d3rlpy", action="store_true", help="skip the d3rlpy peers (run where d3rlpy is installed)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    dataset = small_dataset()
    if not args.no_d3rlpy and importlib.util.find_spec("d3rlpy") is not None:
        d3rlpy_peers(dataset, args.updates, args.rounds)
    elif not args.no_d3rlpy:
        print("d3rlpy is not installed: no peer ratios (pip install 'imitate-data[d3rlpy]' in its own environment, "
              "see docs/interop.md)")
    print(f"{'algorithm':18s} {'batch':>16s} {'reference/s':>12s} {'ours/s':>8s} {'ratio':>6s} "
          f"{'GFLOP/upd':>9s} {'GFLOP/s':>8s} {'bf16 mm GFLOP/s':>15s} {'of bf16':>7s}")
    for name in args.algorithms:
        learner = build_learner(name, dataset, 10 * args.updates)
        reference = learner.twin(precision="fp32")
        as_corl(reference.algorithm)
        learner.compile()
        cfg = learner.config
        # the same splits, as numpy
        expert, offline, _, _ = transform(dataset, getattr(cfg, "standardize", False), getattr(cfg, "absorbing", False))
        rng = np.random.default_rng(0)
        ours(learner, 3)  # compilation, not timed
        flops = useful_flops(reference)
        ref, fast, matmul = [], [], []
        for _ in range(args.rounds):
            ref.append(corl_reference(reference.algorithm, expert, offline, args.updates, rng))
            fast.append(ours(learner, args.updates))
            matmul.append(bf16_matmul_rate())
        batch = "+".join(f"{v}" for v in learner.algorithm.batch_sizes.values())
        med = statistics.median
        ratio = med(f / r for f, r in zip(fast, ref))
        fraction = med(f * flops / m for f, m in zip(fast, matmul))  # per round: the core's speed cancels
        print(f"{name:18s} {batch:>16s} {med(ref):12.1f} {med(fast):8.1f} {ratio:6.2f}x "
              f"{flops / 1e9:9.2f} {med(fast) * flops / 1e9:8.1f} {med(matmul) / 1e9:15.0f} {fraction:6.1%}")


if __name__ == "__main__":
    main()
