"""imitate-train ALGORITHM --dataset NAME [--steps N] [--seed S] [--set key=value ...]"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from agents import ALGORITHMS, train
from agents.checkpoint import check_flags
from agents.campaign.cells import cell_comparison
from agents.campaign.protocol import PROTOCOL_STEPS
from agents.options import options_of
from agents.precision import PRECISIONS, resolve_precision
from imitate_data import DatasetError, DatasetSizes, EnvironmentUnavailable, load_dataset
from imitate_data.cli import parse_arguments
from imitate_data.files import machine_cores


# The committed Table 1 results of a clone of the repository (absent from an installed wheel).
TABLE1_RESULTS = Path(__file__).resolve().parents[1] / "results" / "runs"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="imitate-train", description=__doc__)
    parser.add_argument("algorithm", help=f"one of {', '.join(ALGORITHMS)}")
    parser.add_argument("--dataset", default="hopper-random+expert")
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-every", type=int, default=5000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--out", type=Path, default=None, help="log.csv, curve.png, checkpoint.pt")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out (same dataset and options)")
    parser.add_argument("--overwrite", action="store_true", help="replace the run already in --out")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of the updates")
    parser.add_argument("--jobs", type=int, default=1,
                        help="processes that record the dataset if it is not built yet (the bytes are the same whatever the number)")
    parser.add_argument("--precision", default="fp32", choices=list(PRECISIONS),
                        help="bf16 autocast of the updates (fast with AMX or AVX-512-BF16; see "
                             "benchmarks/bench_precision.py); "
                             "auto: bf16 where the CPU has native bf16 matmuls, else fp32")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the algorithm's losses (recoil, bc, bc-all, iqlearn, smodice; see benchmarks/bench_agents.py)")
    parser.add_argument("--log", default="csv", choices=["csv", "tensorboard"],
                        help="tensorboard: also write every logged scalar as TensorBoard events in --out/tensorboard "
                             "(extra tensorboard); log.csv and curve.png are written either way")
    parser.add_argument("--sizes", default=None, help="a non-canonical dataset variant (see imitate-data)")
    parser.add_argument("--set", dest="options", action="append", default=[], metavar="KEY=VALUE",
                        help="algorithm option, e.g. --set beta=0.5 --set divergence=reverse_kl")
    args = parse_arguments(parser, argv)
    if not 1 <= args.threads <= machine_cores():  # more threads than cores only take turns on them
        parser.error(f"--threads must be in [1, {machine_cores()}] (the cores this process may use), got {args.threads}")
    if not 1 <= args.jobs <= machine_cores():  # each recording process wants a core of its own
        parser.error(f"--jobs must be in [1, {machine_cores()}] (the cores this process may use), got {args.jobs}")
    torch.set_num_threads(args.threads)
    if args.precision == "auto":
        args.precision = resolve_precision("auto")
        print(f"imitate-train: precision auto -> {args.precision} (native bf16 matmuls on this CPU: "
              f"{'yes' if args.precision == 'bf16' else 'no'})")
    try:
        options = options_of(args.options)  # the user's own mistakes, before minutes of building
        check_flags(args.resume, args.overwrite)
        dataset = load_dataset(args.dataset, sizes=DatasetSizes.parse(args.sizes), jobs=args.jobs)
        out = args.out or Path("runs") / "agents" / f"{args.algorithm}-{dataset.name}-seed{args.seed}"
        history = train(args.algorithm, dataset, steps=args.steps, seed=args.seed, eval_every=args.eval_every,
                        eval_episodes=args.eval_episodes, out_dir=out, resume=args.resume, overwrite=args.overwrite,
                        precision=args.precision, compile=args.compile, log=args.log, **options)
    except (ValueError, DatasetError, FileNotFoundError, EnvironmentUnavailable, ImportError) as e:
        print(f"imitate-train: error: {e}", file=sys.stderr)
        return 2
    if history:
        last = history[-1]
        print(f"{args.algorithm} on {dataset.name}, seed {args.seed}, {last['step']} steps: normalized score "
              f"{last['normalized_score']:.1f} (D4RL scale {last['d4rl_normalized_score']:.1f}); log in {out}")
        if dataset.sizes.is_canonical:
            print_comparison(dataset.name, last, args.eval_episodes, options)
    return 0


def print_comparison(dataset: str, last: dict, episodes: int, options: dict) -> None:
    """This run's score beside Table 1's cell (the committed results of a clone, else the paper's),
    and how this run differs from the table's protocol."""
    lines = cell_comparison(TABLE1_RESULTS, dataset)
    if not lines:
        return
    print(f"\nTable 1, {dataset}, final scores at {PROTOCOL_STEPS} steps, mean ± std over n seeds, normalized (ours; D4RL's "
          f"scale in brackets):")
    for line in lines:
        print(f"  {line}")
    print(f"This run: {last['normalized_score']:.1f} (D4RL {last['d4rl_normalized_score']:.1f}) at step {last['step']}, "
          f"its last periodic evaluation over {episodes} episodes; Table 1's runs: {PROTOCOL_STEPS} steps, then 50 "
          f"seeded episodes (imitate-sweep, docs/reproduce-table1.md)"
          + (f"; this run's --set {', '.join(f'{k}={v}' for k, v in options.items())} differs from their settings."
             if options else "."))


if __name__ == "__main__":
    sys.exit(main())
