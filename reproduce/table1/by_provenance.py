"""Where a run's learned signal falls on the mixture: on its expert or non-expert transitions.

ReCOIL's and SMODICE's policies are weighted BC on the mixture, so they can imitate the expert
only as far as the weights single out the expert's transitions inside it; ORIL's and RCE's are
TD3+BC on a critic (built on a discriminator's reward for ORIL, a classifier of reaching expert
states for RCE), so they can only as far as that critic does:

- recoil: the AWR weights ``w = min(exp(3 (min Q' - V)), 100)`` (``ReCOIL.advantage_weights``),
  and their parts: ``min Q'`` at the data's action, ``V(s)``, and the fixed target ``-2 +
  gamma V(s')`` that Q regresses onto on a mixture pair (``ReCOIL.mixture_q_target``; Q is
  regressed onto 200 on the expert split's pairs);
- smodice: the importance weights ``w = exp(e)``, ``e = r + gamma V(s') - V(s)`` with the frozen
  discriminator's reward ``r`` (``SMODICE.importance_weights``), uncapped; that reward is split
  by provenance too, since it is what tells the two kinds of state apart;
- oril: the frozen discriminator's reward, the first critic's ``Q(s, a)`` at the data's action,
  and the actor's squared error to that action (per action dimension, as TD3+BC's BC term
  averages it): low on the expert's transitions where the policy imitates the expert;
- rce: the same without a reward, ``Q`` being the first classifier's probability ``C(s, a)``
  that the future reaches an expert state.

This reads a run's checkpoint (a finished or running sweep run), recomputes these on every
mixture transition as the run sees it (its precision, standardisation and absorbing state) and
splits them by provenance (``is_expert``, read here for analysis only, never by a method). For
weights: mean and median weight, the fraction at the cap (recoil), and the expert transitions'
share of the total weight against their share of the data; then the median and fraction capped
by the transitions' step within their episode (the first 50 steps are where random and expert
states overlap: a random hopper episode lasts about 22 steps), and the two groups' histograms
of ``log w``. For the other quantities (recoil's parts of its weights, oril's and rce's
columns): their mean and median by provenance; for oril and rce, the histograms of ``Q``.

    python reproduce/table1/by_provenance.py --run runs/sweep/recoil/halfcheetah-random+expert/seed0-100000-bf16-compiled

Writes ``<out>/<dataset>-<run>.{json,png}`` (default ``results/by_provenance/<algorithm>``), with
``-at<step>`` after ``<run>`` for a run's checkpoint before its last step.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from agents.campaign.runs import Run, restore
from agents.loop import Learner
from imitate_data.files import atomic_file

RESULTS = Path(__file__).resolve().parents[2] / "results"
EPISODE_STEP_BANDS = ((0, 50), (50, 200), (200, 1000))  # the start, where random and expert states overlap
CHUNK_KEYS = ("observations", "actions", "next_observations", "terminals")


def recoil_weights(learner: Learner, chunk: dict) -> dict[str, torch.Tensor]:
    recoil, obs = learner.algorithm, chunk["observations"]
    q = recoil.target_q(obs, chunk["actions"])
    v, weights = recoil.advantage_weights(obs, q, len(obs))
    td_target = recoil.mixture_q_target(recoil.value(chunk["next_observations"]), chunk["terminals"])
    return {"weight": weights, "q": q, "v": v, "td_target": td_target}


def smodice_weights(learner: Learner, chunk: dict) -> dict[str, torch.Tensor]:
    return {"weight": learner.algorithm.importance_weights(chunk),
            "reward": learner.algorithm.discriminator.reward(chunk)}


def td3bc_values(learner: Learner, chunk: dict) -> dict[str, torch.Tensor]:
    td3bc, obs, actions = learner.algorithm.td3bc, chunk["observations"], chunk["actions"]
    return {"q": td3bc.q_value(td3bc.critic(obs, actions)[0]), "action_error": (td3bc.actor(obs) - actions).pow(2).mean(-1)}


def oril_values(learner: Learner, chunk: dict) -> dict[str, torch.Tensor]:
    return {"reward": learner.algorithm.discriminator.reward(chunk), **td3bc_values(learner, chunk)}


COLUMNS = {"recoil": recoil_weights, "smodice": smodice_weights, "oril": oril_values, "rce": td3bc_values}
# what the TD3+BC methods' "q" column is
VALUE_LABELS = {"oril": "Q(s, a) of the first critic at the data's action",
                "rce": "C(s, a) of the first critic (classifier) at the data's action"}


@torch.no_grad()
def mixture_columns(run: Path, chunk: int = 65_536) -> tuple[dict, dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """The run's spec, its columns (``COLUMNS``) on every mixture transition, the transitions'
    provenance and their step within their episode."""
    sweep_run = Run.from_folder(run)
    if sweep_run.algorithm not in COLUMNS:
        raise SystemExit(f"{run} is a {sweep_run.algorithm} run; this reads runs of {', '.join(COLUMNS)}")
    state, learner = restore(sweep_run)
    spec, dataset = sweep_run.spec(), learner.dataset
    # The mixture's own transitions lead the prepared split; the absorbing loops come after them.
    n = len(dataset.offline.rewards)
    offline = learner.data.offline
    columns: dict[str, list[np.ndarray]] = {}
    with learner.autocast:
        for start in tqdm(range(0, n, chunk), desc=f"{spec['algorithm']} at step {state['step']}"):
            rows = {key: getattr(offline, key)[start:min(start + chunk, n)] for key in CHUNK_KEYS}
            for key, value in COLUMNS[spec["algorithm"]](learner, rows).items():
                columns.setdefault(key, []).append(value.float().numpy())
    cap = getattr(learner.config, "awr_max_weight", None)
    steps = episode_steps(np.asarray(dataset.offline.episode_starts), n)
    return (spec | {"checkpoint_step": state["step"], "cap": cap}, {k: np.concatenate(v) for k, v in columns.items()},
            np.asarray(dataset.offline.is_expert), steps)


def by_provenance(values: np.ndarray, is_expert: np.ndarray) -> dict[str, np.ndarray]:
    return {"expert": values[is_expert], "non_expert": values[~is_expert]}


def _groups(weights: np.ndarray, is_expert: np.ndarray, cap: float | None) -> dict:
    groups = by_provenance(weights, is_expert)
    out = {"transitions": {k: int(len(v)) for k, v in groups.items()},
           "median_weight": {k: float(np.median(v)) if len(v) else None for k, v in groups.items()}}
    if cap is not None:
        out["fraction_capped"] = {k: float((v >= cap).mean()) if len(v) else None for k, v in groups.items()}
    return out


def summary(weights: np.ndarray, is_expert: np.ndarray, episode_step: np.ndarray, cap: float | None) -> dict:
    """By provenance: over the whole mixture, then by the transitions' step within their episode."""
    bands = {f"{lo}-{hi}": _groups(weights[m], is_expert[m], cap) for lo, hi in EPISODE_STEP_BANDS
             if (m := (episode_step >= lo) & (episode_step < hi)).any()}
    return {"expert_share_of_data": float(is_expert.mean()),
            "expert_share_of_weight": float(weights[is_expert].sum() / weights.sum()),
            "mean_weight": {"expert": float(weights[is_expert].mean()), "non_expert": float(weights[~is_expert].mean())},
            **_groups(weights, is_expert, cap), "by_episode_step": bands}


def _mean_median(values: np.ndarray) -> dict:
    return {"mean": float(values.mean()), "median": float(np.median(values))}


def mean_median(values: np.ndarray, is_expert: np.ndarray) -> dict:
    return {group: _mean_median(v) for group, v in by_provenance(values, is_expert).items()}


def reward_summary(reward: np.ndarray, is_expert: np.ndarray) -> dict:
    """The discriminator's reward (its logit, about log d^E/d^O) by provenance."""
    return {group: _mean_median(r) | {"fraction_positive": float((r > 0).mean())}
            for group, r in by_provenance(reward, is_expert).items()}


def episode_steps(starts: np.ndarray, n: int) -> np.ndarray:
    """Each transition's step within its episode, from the episodes' first rows."""
    return np.arange(n) - np.repeat(starts, np.diff(np.append(starts, n)))


def plot(values: np.ndarray, is_expert: np.ndarray, low: float, xlabel: str, title: str, path: Path) -> None:
    """The two groups' histograms of ``values``, those below ``low`` drawn in its bin."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bins = np.linspace(max(values.min(), low), values.max() + 1e-6, 80)
    fig, ax = plt.subplots(figsize=(6, 3.4))
    for mask, name in ((is_expert, "expert provenance"), (~is_expert, "non-expert")):
        ax.hist(np.clip(values[mask], bins[0], None), bins=bins, density=True, alpha=0.5, label=f"{name} (n={mask.sum()})")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("density")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, nargs="+", required=True,
                        help=f"sweep run folders (runs/sweep/<algorithm>/...) of {', '.join(COLUMNS)}")
    parser.add_argument("--out", type=Path, default=None, help="default results/by_provenance/<algorithm>")
    args = parser.parse_args()
    torch.set_num_threads(1)
    for run in args.run:
        spec, columns, is_expert, steps = mixture_columns(run)
        report = {"run": str(run), "algorithm": spec["algorithm"], "dataset": spec["dataset"], "seed": spec["seed"],
                  "steps": spec["steps"], "checkpoint_step": spec["checkpoint_step"]}
        if "weight" in columns:
            report |= summary(columns["weight"], is_expert, steps, spec["cap"])
        if "reward" in columns:
            report["discriminator_reward"] = reward_summary(columns["reward"], is_expert)
        for key in ("q", "v", "td_target", "action_error"):
            if key in columns:
                report[key] = mean_median(columns[key], is_expert)
        out = args.out or RESULTS / "by_provenance" / spec["algorithm"]
        # a running run's reading keeps its step, so that the finished run's does not replace it
        at_step = "" if spec["checkpoint_step"] == spec["steps"] else f"-at{spec['checkpoint_step']}"
        stem = f"{spec['dataset']}-{run.name}{at_step}"
        with atomic_file(out / f"{stem}.json") as tmp:
            tmp.write_text(json.dumps(report, indent=1) + "\n")
        if "weight" in columns:
            cap = spec["cap"]
            values, low = np.log(np.maximum(columns["weight"], 1e-30)), -30.0
            xlabel = "log w" + (f" (cap at log {cap:g} = {np.log(cap):.1f})" if cap is not None else " (uncapped)")
        else:
            values, low, xlabel = columns["q"], -np.inf, VALUE_LABELS[spec["algorithm"]]
        plot(values, is_expert, low, xlabel,
             f"{spec['algorithm']} on {spec['dataset']}, seed {spec['seed']}, step {spec['checkpoint_step']}",
             out / f"{stem}.png")
        print(json.dumps(report))


if __name__ == "__main__":
    main()
