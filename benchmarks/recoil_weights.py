"""Where a ReCOIL run's advantage weights fall: on the mixture's expert or non-expert transitions.

ReCOIL's policy is advantage-weighted BC on the mixture, ``w = min(exp(3 (min Q' - V)), 100)``
(``agents.recoil.ReCOIL.advantage_weights``): it can imitate the expert only as far as ``w``
singles out the expert's transitions inside the mixture. This reads a run's checkpoint (a finished
or running sweep run), recomputes ``w`` on every mixture transition under the run's precision,
and splits it by provenance (``is_expert``, read here for analysis only, never by the method):
mean and median weight, the fraction at the cap, and the expert transitions' share of the total
weight against their share of the data; then median and fraction capped by the transitions' step
within their episode (the first 50 steps are where random and expert states overlap: a random
hopper episode lasts about 22 steps). It draws the two groups' histograms of ``log w``.

    python benchmarks/recoil_weights.py --run runs/sweep/recoil/halfcheetah-random+expert/seed0-100000-bf16-compiled

Writes ``<out>/<dataset>-<run>.{json,png}`` (default ``results/recoil_weights``).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from agents import checkpoint as checkpoints
from agents.loop import Learner
from imitate_data import atomic_file, load_dataset

RESULTS = Path(__file__).resolve().parents[1] / "results" / "recoil_weights"
EPISODE_STEP_BANDS = ((0, 50), (50, 200), (200, 1000))  # the start, where random and expert states overlap


@torch.no_grad()
def mixture_weights(run: Path, chunk: int = 65_536) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray]:
    """The run's spec, ``w`` on every mixture transition, the transitions' provenance and their
    step within their episode."""
    spec = json.loads((run / "run.json").read_text())
    if spec["algorithm"] != "recoil":
        raise SystemExit(f"{run} is a {spec['algorithm']} run; this reads recoil's advantage weights")
    dataset = load_dataset(spec["dataset"])
    state = checkpoints.load(run / "checkpoint.pt")
    checkpoints.check_dataset(run / "checkpoint.pt", state, dataset)
    learner = Learner.build("recoil", dataset, steps=spec["steps"], precision=state["precision"], **state["config"])
    algorithm = learner.algorithm
    algorithm.load_state_dict(state["algorithm"])
    offline = dataset.offline
    weights = []
    with learner.autocast:
        for start in tqdm(range(0, len(offline.rewards), chunk), desc=f"weights at step {state['step']}"):
            obs = torch.as_tensor(np.array(offline.observations[start:start + chunk]))
            actions = torch.as_tensor(np.array(offline.actions[start:start + chunk]))
            q = algorithm.target_q(obs, actions)
            _, w = algorithm.advantage_weights(obs, q, len(obs))
            weights.append(w.float().numpy())
    steps = episode_steps(np.asarray(offline.episode_starts), len(offline.rewards))
    return (spec | {"checkpoint_step": state["step"], "cap": learner.config.awr_max_weight}, np.concatenate(weights),
            np.asarray(offline.is_expert), steps)


def _groups(weights: np.ndarray, is_expert: np.ndarray, cap: float) -> dict:
    groups = {"expert": weights[is_expert], "non_expert": weights[~is_expert]}
    return {"transitions": {k: int(len(v)) for k, v in groups.items()},
            "median_weight": {k: float(np.median(v)) if len(v) else None for k, v in groups.items()},
            "fraction_capped": {k: float((v >= cap).mean()) if len(v) else None for k, v in groups.items()}}


def summary(weights: np.ndarray, is_expert: np.ndarray, episode_step: np.ndarray, cap: float) -> dict:
    """By provenance: over the whole mixture, then by the transitions' step within their episode."""
    bands = {f"{lo}-{hi}": _groups(weights[m], is_expert[m], cap) for lo, hi in EPISODE_STEP_BANDS
             if (m := (episode_step >= lo) & (episode_step < hi)).any()}
    return {"expert_share_of_data": float(is_expert.mean()),
            "expert_share_of_weight": float(weights[is_expert].sum() / weights.sum()),
            "mean_weight": {"expert": float(weights[is_expert].mean()), "non_expert": float(weights[~is_expert].mean())},
            **_groups(weights, is_expert, cap), "by_episode_step": bands}


def episode_steps(starts: np.ndarray, n: int) -> np.ndarray:
    """Each transition's step within its episode, from the episodes' first rows."""
    return np.arange(n) - np.repeat(starts, np.diff(np.append(starts, n)))


def plot(weights: np.ndarray, is_expert: np.ndarray, title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log_w = np.log(np.maximum(weights, 1e-30))
    bins = np.linspace(max(log_w.min(), -30.0), log_w.max() + 1e-6, 80)
    fig, ax = plt.subplots(figsize=(6, 3.4))
    for mask, name in ((is_expert, "expert provenance"), (~is_expert, "non-expert")):
        ax.hist(np.clip(log_w[mask], bins[0], None), bins=bins, density=True, alpha=0.5, label=f"{name} (n={mask.sum()})")
    ax.set_xlabel("log w (AWR weight, cap at log 100 = 4.6)")
    ax.set_ylabel("density")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, nargs="+", required=True, help="sweep run folders (runs/sweep/recoil/...)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    for run in args.run:
        spec, weights, is_expert, steps = mixture_weights(run)
        report = {"run": str(run), "dataset": spec["dataset"], "seed": spec["seed"], "steps": spec["steps"],
                  "checkpoint_step": spec["checkpoint_step"],
                  **summary(weights, is_expert, steps, spec["cap"])}
        stem = f"{spec['dataset']}-{run.name}"
        with atomic_file(args.out / f"{stem}.json") as tmp:
            tmp.write_text(json.dumps(report, indent=1) + "\n")
        plot(weights, is_expert, f"recoil on {spec['dataset']}, seed {spec['seed']}, step {spec['checkpoint_step']}",
             args.out / f"{stem}.png")
        print(json.dumps(report))


if __name__ == "__main__":
    main()
