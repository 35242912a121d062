"""Choose a training run's expert and medium policies and ship them into the package zoo.

    python -m imitate_data.zoo.ship --task hopper [--run-dir runs/zoo/hopper-seed0]

Expert: of the ``--candidates`` snapshots with the best training evaluations, the one with
the best mean return over ``--episodes`` seeded episodes (deterministic actions). Medium:
D4RL's rule, the snapshot of the same run whose return is closest to a third of the
expert's, re-measured the same way and required to lie within 25-45% of it. Both are then
also measured with sampled actions (how they record data). Writes ``<task>/expert.pt``,
``<task>/medium.pt`` (float32 actor state dicts) and their ``zoo.json`` entries.
"""
from __future__ import annotations

import argparse
import csv
import json
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from imitate_data.collect import base_seed, collect
from imitate_data.files import atomic_torch_save, atomic_write_text, sha256_file
from imitate_data.policies import SHIPPED_ZOO, ZooPolicy
from imitate_data.registry import D4RL_REF_SCORES, env_id
from imitate_data.zoo.train import SACConfig, default_run_dir

MEDIUM_RANGE = (0.25, 0.45)
# The zoo's target: minimum expert returns (deterministic, Gymnasium v5) within 1M env steps. A run
# that ends below its minimum at 1M steps ships its best snapshot; datasets.md states the gap.
SHIP_MINIMUM = {"hopper": 2500.0, "walker2d": 3800.0, "halfcheetah": 9000.0, "ant": 3500.0}


def measure(state: dict, task: str, episodes: int, deterministic: bool) -> dict:
    env = gym.make(env_id(task))
    policy = ZooPolicy(state, "candidate", deterministic=deterministic)
    returns = np.array([e.episode_return for e in collect(
        env, policy, base_seed(task, "zoo-evaluation"), episodes=episodes, progress=True,
        desc=f"{task} {'deterministic' if deterministic else 'sampled'}")])
    return {"mean": float(returns.mean()), "std": float(returns.std()), "episodes": episodes}


def _snapshot(run_dir: Path, step: int) -> dict:
    return torch.load(run_dir / "snapshots" / f"step_{step:07d}.pt", map_location="cpu", weights_only=True)


def evaluated_steps(run_dir: Path) -> list[int]:
    with open(run_dir / "log.csv") as f:
        return [int(r["step"]) for r in csv.DictReader(f)]


def choose(run_dir: Path, task: str, episodes: int, candidates: int) -> dict[str, dict]:
    with open(run_dir / "log.csv") as f:
        history = [{"step": int(r["step"]), "eval": float(r["eval_return_mean"])} for r in csv.DictReader(f)]
    if not history:
        raise SystemExit(f"{run_dir}/log.csv has no evaluations yet")
    best = sorted(history, key=lambda r: -r["eval"])[:candidates]
    measured = [(r["step"], measure(_snapshot(run_dir, r["step"]), task, episodes, True)) for r in best]
    expert_step, expert_det = max(measured, key=lambda m: m[1]["mean"])
    target = expert_det["mean"] / 3
    closest = sorted(history, key=lambda r: abs(r["eval"] - target))[:candidates]
    medium = [(r["step"], measure(_snapshot(run_dir, r["step"]), task, episodes, True)) for r in closest]
    medium_step, medium_det = min(medium, key=lambda m: abs(m[1]["mean"] - target))
    fraction = medium_det["mean"] / expert_det["mean"]
    chosen = {"expert": (expert_step, expert_det), "medium": (medium_step, medium_det)}
    out = {}
    for level, (step, det) in chosen.items():
        out[level] = {"step": step, "return_deterministic": det,
                      "return_sampled": measure(_snapshot(run_dir, step), task, episodes, False)}
    out["medium"]["fraction_of_expert"] = fraction
    if not MEDIUM_RANGE[0] <= fraction <= MEDIUM_RANGE[1]:
        out["medium"]["note"] = f"outside the {MEDIUM_RANGE} target range of the expert's return"
    return out


def plot_curve(log_csv: Path, task: str, entry: dict, path: Path) -> None:
    """The run's evaluation curve (means +- std of the trainer's evaluations) with the shipped
    snapshots marked and their ``ship``-measured returns."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(log_csv) as f:
        rows = list(csv.DictReader(f))
    steps = np.array([int(r["step"]) for r in rows])
    mean = np.array([float(r["eval_return_mean"]) for r in rows])
    std = np.array([float(r["eval_return_std"]) for r in rows])
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(steps, mean, label=f"evaluation ({entry['training']['config']['eval_episodes']} episodes)")
    ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
    for level, marker in (("expert", "*"), ("medium", "o")):
        e = entry[level]
        ax.plot(e["step"], e["return_deterministic"]["mean"], marker, markersize=10,
                label=f"{level}: {e['return_deterministic']['mean']:.0f} ({e['return_deterministic']['episodes']} episodes)")
    ax.axhline(D4RL_REF_SCORES[task][1], color="gray", linestyle="--", linewidth=1, label="D4RL expert reference")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("return")
    ax.set_title(f"SAC {task}, seed {entry['training']['seed']}", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def ship(task: str, run_dir: Path, episodes: int = 100, candidates: int = 3, zoo: Path = SHIPPED_ZOO) -> dict:
    checkpoint = torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=True)
    cfg = SACConfig(**checkpoint["config"])
    last_evaluation = evaluated_steps(run_dir)[-1]  # the run's progress the choice was made from
    chosen = choose(run_dir, task, episodes, candidates)
    manifest_path = zoo / "zoo.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {}
    entry = {}
    for level in ("expert", "medium"):
        state = {k: v.to(torch.float32).contiguous() for k, v in _snapshot(run_dir, chosen[level]["step"]).items()}
        path = zoo / task / f"{level}.pt"
        atomic_torch_save(state, path)
        entry[level] = {"file": f"{task}/{level}.pt", "sha256": sha256_file(path), **chosen[level]}
    entry["training"] = {"algorithm": "SAC (imitate_data.zoo.train)", "seed": cfg.seed,
                         "env_steps_trained": last_evaluation, "config": checkpoint["config"],
                         "d4rl_expert_reference": D4RL_REF_SCORES[task][1]}
    manifest[task] = entry
    atomic_write_text(manifest_path, json.dumps(manifest, indent=2, sort_keys=True))
    return entry


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--run-dir", type=Path, default=None)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--candidates", type=int, default=3)
    parser.add_argument("--results", type=Path, default=Path("results") / "zoo",
                        help="where the run's log (<task>-log.csv) and learning curve (<task>.png) go")
    parser.add_argument("--curve-only", action="store_true",
                        help="only redraw the curve of the shipped entry from <results>/<task>-log.csv")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    log_csv = args.results / f"{args.task}-log.csv"
    if args.curve_only:
        entry = json.loads((SHIPPED_ZOO / "zoo.json").read_text())[args.task]
    else:
        run_dir = args.run_dir or default_run_dir(args.task, args.seed)
        entry = ship(args.task, run_dir, args.episodes, args.candidates)
        print(json.dumps(entry, indent=2))
        expert_return = entry["expert"]["return_deterministic"]["mean"]
        if expert_return < SHIP_MINIMUM[args.task]:
            print(f"note: the expert's {expert_return:.0f} is below {args.task}'s minimum to ship "
                  f"({SHIP_MINIMUM[args.task]:.0f}); keep training unless the run reached 1M steps.")
        args.results.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(run_dir / "log.csv", log_csv)
    plot_curve(log_csv, args.task, entry, args.results / f"{args.task}.png")


if __name__ == "__main__":
    main()
