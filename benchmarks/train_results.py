"""Train algorithms over seeds on one dataset and write its results table and curves: a thin
call of the sweep (``agents/sweep.py``: each run one Ray task, ``pip install -e ".[sweep]"``).

    python benchmarks/train_results.py --dataset hopper-random+expert --algorithms recoil bc \
        --seeds 0 1 2 --steps 20000 --eval-every 5000 --precision bf16

The runs are the sweep's: checkpoints under runs/sweep/ (rerunning the same command resumes
unfinished runs and skips finished ones), one JSON per run under results/runs/. The summary
goes to results/agents/<dataset>-<steps>-<precision>[-compiled].{md,json,png}: the last
periodic evaluation (mean ± std over seeds) as before, and the final evaluation over
--final-episodes seeded episodes.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from agents.sweep import plan, run_sweep

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="hopper-random+expert")
    parser.add_argument("--algorithms", nargs="+", required=True)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--eval-every", type=int, default=5000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--final-episodes", type=int, default=50)
    parser.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    parser.add_argument("--compile", action="store_true", help="train(compile=True): the algorithms' compiled losses")
    parser.add_argument("--address", default=None, help="a Ray cluster to join (see imitate-sweep run --help)")
    args = parser.parse_args()
    runs = plan(args.algorithms, [args.dataset], args.seeds, args.steps, eval_every=args.eval_every,
                eval_episodes=args.eval_episodes, final_episodes=args.final_episodes, precision=args.precision,
                compile=args.compile, runs_root=ROOT / "runs" / "sweep", results_root=ROOT / "results" / "runs")
    try:
        _, failed = run_sweep(runs, address=args.address)
    except ImportError as e:  # no Ray: the one line naming the extra
        sys.exit(str(e))
    if failed:
        sys.exit("\n".join(f"{run.label} failed: {error}" for run, error in failed))
    results: dict[str, list[dict]] = {}
    for run in runs:
        results.setdefault(run.algorithm, []).append(json.loads(run.result_path.read_text()))

    compiled = "-compiled" if args.compile else ""
    out = ROOT / "results" / "agents"
    out.mkdir(parents=True, exist_ok=True)
    lines = [f"# {args.dataset}: {args.steps} gradient steps, seeds {args.seeds}, {args.precision}", "",
             f"Command: `python benchmarks/train_results.py --dataset {args.dataset} --algorithms "
             f"{' '.join(args.algorithms)} --seeds {' '.join(map(str, args.seeds))} --steps {args.steps} "
             f"--eval-every {args.eval_every} --eval-episodes {args.eval_episodes} --final-episodes "
             f"{args.final_episodes} --precision {args.precision}{' --compile' if args.compile else ''}`", "",
             f"| algorithm | normalized score (ours) | D4RL-normalized | per seed | final, {args.final_episodes} "
             f"episodes (ours) | final, D4RL-normalized |", "|---|---|---|---|---|---|"]
    for name, group in results.items():
        last = np.array([r["last_evaluation"]["normalized_score"] for r in group])
        d4rl = np.array([r["last_evaluation"]["d4rl_normalized_score"] for r in group])
        line = (f"| {name} | {last.mean():.1f} ± {last.std():.1f} | {d4rl.mean():.1f} ± {d4rl.std():.1f} | "
                f"{', '.join(f'{x:.1f}' for x in last)} |")
        if args.final_episodes:
            final = np.array([r["final_evaluation"]["normalized_score"] for r in group])
            final_d4rl = np.array([r["final_evaluation"]["d4rl_normalized_score"] for r in group])
            line += f" {final.mean():.1f} ± {final.std():.1f} | {final_d4rl.mean():.1f} ± {final_d4rl.std():.1f} |"
        else:
            line += " | |"
        lines.append(line)
    stem = f"{args.dataset}-{args.steps}-{args.precision}{compiled}"
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    (out / f"{stem}.json").write_text(json.dumps({name: [r["evaluations"] for r in group]
                                                  for name, group in results.items()}, indent=1))
    print("\n".join(lines))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    for name, group in results.items():
        steps = [row["step"] for row in group[0]["evaluations"]]
        scores = np.array([[row["normalized_score"] for row in r["evaluations"]] for r in group])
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
