"""Oracle check of a dataset and its evaluation: BC on the expert trajectories inside the
offline mixture (found by their ``is_expert`` provenance, which no method may train on) next to
BC on the 1000-transition expert split that the methods get.

    python reproduce/table1/investigations/oracle_bc.py --dataset halfcheetah-random+expert --steps 20000

If the oracle reaches the expert's score, the data, the observation pipeline and the evaluation
are sound, and a low score of a method is about the method or its training length.
"""
from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import torch

from agents import train
from imitate_data import Transitions, load_dataset


def expert_prefix(offline: Transitions) -> Transitions:
    """The mixture's expert trajectories: they come first in the offline split (SMODICE's order)."""
    n = int(np.count_nonzero(offline.is_expert))
    if not np.asarray(offline.is_expert[:n]).all():
        raise ValueError("the expert trajectories are not a prefix of the offline split")
    starts = np.asarray(offline.episode_starts)
    episodes = int(np.count_nonzero(starts < n))
    cut = {f.name: np.asarray(getattr(offline, f.name))[:n] for f in dataclasses.fields(offline)
           if f.name not in ("episode_starts", "initial_observations")}
    return Transitions(**cut, episode_starts=starts[:episodes],
                       initial_observations=np.asarray(offline.initial_observations)[:episodes])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="halfcheetah-random+expert")
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--eval-every", type=int, default=5000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    dataset = load_dataset(args.dataset, build=False)
    oracle = dataclasses.replace(dataset, expert=expert_prefix(dataset.offline))
    kwargs = dict(steps=args.steps, seed=args.seed, eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                  precision="bf16", compile=True)
    rows = {f"bc on the mixture's {oracle.expert.num_episodes} expert trajectories ({len(oracle.expert)} transitions, oracle)":
            train("bc", oracle, **kwargs),
            f"bc on the expert split ({len(dataset.expert)} transitions)": train("bc", dataset, **kwargs)}
    print(f"\n{args.dataset}, seed {args.seed}, normalized score at each evaluation "
          f"({args.eval_episodes} episodes, steps {args.eval_every}..{args.steps}):")
    for name, history in rows.items():
        scores = ", ".join(f"{row['normalized_score']:.1f}" for row in history)
        print(f"- {name}: {scores}")


if __name__ == "__main__":
    main()
