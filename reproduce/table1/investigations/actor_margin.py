"""How far a run's final actor is from a different behaviour: its score under small random
perturbations of the policy's weights.

A curve that swings between the expert's level and a fall from one evaluation to the next (ReCOIL
on hopper-random+few-expert) fits an actor near the edge between two behaviours; then a small
perturbation of a working actor's weights should often break it, and one of a broken actor's
should sometimes mend it. This reads a sweep run's checkpoint, adds to each weight tensor of the
policy ``scale * std(tensor) * N(0, 1)`` (``draws`` draws per scale, each from its own seed) and
evaluates each perturbed policy as the run's final evaluation does (deterministic actions, the
final evaluation's episode seeds, the first ``episodes`` of them). Scale 0 is the checkpoint
itself; for a finished run its returns must equal the first ``episodes`` of the run's final
evaluation, which the script checks against the run's result file before it writes anything.

    python reproduce/table1/investigations/actor_margin.py --run runs/sweep/recoil/hopper-random+few-expert/seed2-300000-bf16-compiled

Writes ``<out>/<dataset>-<run>-margin.json`` (default ``results/actor_margin/<algorithm>``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from agents.campaign.runs import FINAL_SEED_BASE, Run, restore
from imitate_data.files import atomic_write_text

RESULTS = Path(__file__).resolve().parents[3] / "results"
SCALES = (0.0, 0.003, 0.01, 0.03, 0.1)


def acting_network(algorithm) -> torch.nn.Module:
    """The network whose output is the action: the TD3+BC core's actor (oril, rce), else the policy."""
    return algorithm.td3bc.actor if hasattr(algorithm, "td3bc") else algorithm.policy


def perturbed_returns(run: Path, scales: tuple[float, ...], draws: int, episodes: int) -> dict:
    sweep_run = dataclasses.replace(Run.from_folder(run), results_root=RESULTS / "runs")
    state, learner = restore(sweep_run)
    spec, result_path = sweep_run.spec(), sweep_run.result_path
    policy = acting_network(learner.algorithm)
    trained = {name: p.detach().clone() for name, p in policy.named_parameters()}
    rows = []
    for scale in tqdm(scales, desc=f"{spec['algorithm']} {spec['dataset']} seed {spec['seed']}"):
        for draw in range(1 if scale == 0 else draws):
            generator = torch.Generator().manual_seed(draw)
            with torch.no_grad():
                for name, p in policy.named_parameters():
                    noise = torch.randn(p.shape, generator=generator, dtype=p.dtype)
                    # a one-element tensor has no spread to scale by; it stays as trained
                    p.copy_(trained[name] + scale * trained[name].std() * noise if p.numel() > 1 else trained[name])
            returns = learner.evaluate(episodes, seed_base=FINAL_SEED_BASE).returns
            rows.append({"scale": scale, "draw": draw, "returns": returns.tolist(),
                         "d4rl_normalized_score": float(learner.dataset.d4rl_normalize_score(returns.mean()))})
    if result_path.exists() and state["step"] == spec["steps"]:
        final = json.loads(result_path.read_text())["final_evaluation"]["returns"][:episodes]
        if not np.allclose(rows[0]["returns"], final, rtol=0, atol=1e-6):
            raise SystemExit(f"{run}: the unperturbed actor returns {rows[0]['returns']}, not the final "
                             f"evaluation's {final} ({result_path}); this script does not rebuild the run as it ran")
    return {"run": str(run), "algorithm": spec["algorithm"], "dataset": spec["dataset"], "seed": spec["seed"],
            "checkpoint_step": state["step"], "episodes": episodes, "draws": draws, "rows": rows,
            "summary": {str(scale): summarize([r for r in rows if r["scale"] == scale]) for scale in scales}}


def summarize(rows: list[dict]) -> dict:
    scores = np.array([r["d4rl_normalized_score"] for r in rows])
    return {"mean": float(scores.mean()), "min": float(scores.min()), "max": float(scores.max()),
            "scores": scores.round(1).tolist()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True, help="a sweep run's folder (runs/sweep/<alg>/<dataset>/<run>)")
    parser.add_argument("--scales", type=float, nargs="+", default=list(SCALES))
    parser.add_argument("--draws", type=int, default=8)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if 0.0 not in args.scales:
        args.scales = [0.0] + args.scales  # the unperturbed actor is the check
    report = perturbed_returns(args.run, tuple(sorted(args.scales)), args.draws, args.episodes)
    out = args.out or RESULTS / "actor_margin" / report["algorithm"]
    path = out / f"{args.run.parent.name}-{args.run.name}-margin.json"
    atomic_write_text(path, json.dumps(report, indent=1) + "\n")
    for scale, row in report["summary"].items():
        print(f"scale {scale}: D4RL {row['mean']:.1f} (min {row['min']:.1f}, max {row['max']:.1f}) over {len(row['scores'])} draws")
    print(f"written {path}")


if __name__ == "__main__":
    main()
