"""Train algorithms over seeds on one dataset and write the results table and curves.

    python benchmarks/train_results.py --dataset hopper-random+expert --algorithms recoil recoil-released \
        --seeds 0 1 2 --steps 20000 --eval-every 5000 --precision bf16

Each run keeps its log, curve and checkpoint under runs/agents/ (resumable: rerunning the same
command continues unfinished runs), and the summary goes to results/agents/<dataset>.md with
the final normalized score (mean ± std over seeds) and the curves, named
results/agents/<dataset>-<steps>-<precision>.{md,json,png}.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from agents import train
from imitate_data import load_dataset

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="hopper-random+expert")
    parser.add_argument("--algorithms", nargs="+", default=["recoil", "recoil-released"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--eval-every", type=int, default=5000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    parser.add_argument("--compile", action="store_true", help="train(compile=True): the algorithms' compiled losses")
    args = parser.parse_args()
    torch.set_num_threads(1)
    compiled = "-compiled" if args.compile else ""  # compiled runs resume and report apart
    dataset = load_dataset(args.dataset)
    out = ROOT / "results" / "agents"
    out.mkdir(parents=True, exist_ok=True)
    curves: dict[str, list[list[dict]]] = {}
    for name in args.algorithms:
        for seed in args.seeds:
            run = ROOT / "runs" / "agents" / f"{name}-{args.dataset}-seed{seed}-{args.steps}-{args.precision}{compiled}"
            resume = (run / "checkpoint.pt").exists()
            history = train(name, dataset, steps=args.steps, seed=seed, eval_every=args.eval_every,
                            eval_episodes=args.eval_episodes, out_dir=run, resume=resume, precision=args.precision,
                            compile=args.compile)
            curves.setdefault(name, []).append(history)
    lines = [f"# {args.dataset}: {args.steps} gradient steps, seeds {args.seeds}, {args.precision}", "",
             f"Command: `python benchmarks/train_results.py --dataset {args.dataset} --algorithms "
             f"{' '.join(args.algorithms)} --seeds {' '.join(map(str, args.seeds))} --steps {args.steps} "
             f"--eval-every {args.eval_every} --eval-episodes {args.eval_episodes} --precision {args.precision}"
             f"{' --compile' if args.compile else ''}`", "",
             "| algorithm | normalized score (ours) | D4RL-normalized | per seed |", "|---|---|---|---|"]
    for name, runs in curves.items():
        final = np.array([h[-1]["normalized_score"] for h in runs])
        d4rl = np.array([h[-1]["d4rl_normalized_score"] for h in runs])
        lines.append(f"| {name} | {final.mean():.1f} ± {final.std():.1f} | {d4rl.mean():.1f} ± {d4rl.std():.1f} | "
                     f"{', '.join(f'{x:.1f}' for x in final)} |")
    stem = f"{args.dataset}-{args.steps}-{args.precision}{compiled}"
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    (out / f"{stem}.json").write_text(json.dumps(curves, indent=1))
    print("\n".join(lines))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    for name, runs in curves.items():
        steps = [row["step"] for row in runs[0]]
        scores = np.array([[row["normalized_score"] for row in h] for h in runs])
        ax.plot(steps, scores.mean(0), marker="o", label=name)
        ax.fill_between(steps, scores.min(0), scores.max(0), alpha=0.2)
    ax.set_xlabel("gradient steps")
    ax.set_ylabel("normalized score")
    ax.set_title(f"{args.dataset} ({len(args.seeds)} seeds, min-max band)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / f"{stem}.png", dpi=100)


if __name__ == "__main__":
    main()
