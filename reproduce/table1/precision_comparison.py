"""Scores of bf16 (float32 value heads) against fp32 over seeds, from the sweep's results.

    imitate-sweep run --algorithms recoil --datasets hopper-random+expert --seeds 0 1 2 --steps 20000 \
        --eval-every 5000 --precision bf16 --compile        # and again with --precision fp32
    python reproduce/table1/precision_comparison.py --algorithm recoil --datasets hopper-random+expert \
        --seeds 0 1 2 --steps 20000 --eval-every 5000 --compile

Reads results/runs/ only (no training). Writes results/precision/<algorithm>-<steps>.md: per
dataset and evaluation step, each seed's score and the mean ± std in both precisions, the final
evaluation, and Welch's t-test on the final scores. One seed gives different curves in the two
precisions (rounding changes every later batch's outcome), so the comparison is over seeds.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy import stats

from agents.campaign.cli import plan

ROOT = Path(__file__).resolve().parents[2]


def _scores(runs) -> dict | None:
    results = [json.loads(run.result_path.read_text()) if run.result_path.exists() else None for run in runs]
    if any(r is None for r in results):
        return None
    steps = [e["step"] for e in results[0]["evaluations"]]
    per_step = {s: [next(e["normalized_score"] for e in r["evaluations"] if e["step"] == s) for r in results]
                for s in steps}
    return {"per_step": per_step, "final": [r["final_evaluation"]["normalized_score"] for r in results],
            "final_episodes": results[0]["final_episodes"], "wall_s": [r["wall_time_s"] for r in results]}


def _cell(values: list[float]) -> str:
    return f"{np.mean(values):.1f} ± {np.std(values, ddof=1) if len(values) > 1 else 0:.1f} ({', '.join(f'{v:.1f}' for v in values)})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algorithm", default="recoil")
    parser.add_argument("--datasets", nargs="+", default=["hopper-random+expert"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--eval-every", type=int, default=5000)
    parser.add_argument("--compile", action="store_true")
    args = parser.parse_args()
    lines = [f"# {args.algorithm}: bf16 (float32 value heads) against fp32, {args.steps} steps, seeds {args.seeds}", "",
             "Command: `python reproduce/table1/precision_comparison.py --algorithm " + args.algorithm + " --datasets "
             + " ".join(args.datasets) + f" --seeds {' '.join(map(str, args.seeds))} --steps {args.steps} "
             f"--eval-every {args.eval_every}{' --compile' if args.compile else ''}` (after the two sweeps in its docstring). "
             "Normalized score (ours: 0 random, 100 expert); mean ± std over seeds (sample std), each seed in brackets.", ""]
    for dataset in args.datasets:
        scores = {}
        for precision in ("bf16", "fp32"):
            runs = plan([args.algorithm], [dataset], args.seeds, args.steps, eval_every=args.eval_every,
                        precision=precision, compile=args.compile)
            scores[precision] = _scores(runs)
        lines += [f"## {dataset}", ""]
        if None in scores.values():
            missing = [p for p, s in scores.items() if s is None]
            lines += [f"missing: runs of {', '.join(missing)} not all finished", ""]
            continue
        bf16, fp32 = scores["bf16"], scores["fp32"]
        lines += ["| evaluation | bf16 | fp32 |", "|---|---|---|"]
        for step in bf16["per_step"]:
            lines.append(f"| step {step} (10 episodes) | {_cell(bf16['per_step'][step])} | {_cell(fp32['per_step'][step])} |")
        lines.append(f"| final ({bf16['final_episodes']} seeded episodes) | {_cell(bf16['final'])} | {_cell(fp32['final'])} |")
        test = stats.ttest_ind(bf16["final"], fp32["final"], equal_var=False)
        lines += ["", f"Welch's t-test on the final scores: t = {test.statistic:.2f}, p = {test.pvalue:.2f}. "
                  f"Wall time per run: bf16 {np.mean(bf16['wall_s']) / 60:.1f} min, fp32 {np.mean(fp32['wall_s']) / 60:.1f} min "
                  "(as measured, with whatever else the machine ran).", ""]
    out = ROOT / "results" / "precision" / f"{args.algorithm}-{args.steps}.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    print(out.read_text())


if __name__ == "__main__":
    main()
