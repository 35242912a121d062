"""Does a ReCOIL actor leave the expert's gait because its values move, or on its own?

From a checkpoint of a run taken before its curve collapsed, training goes on two ways on the
same batches (the checkpoint's batch generator) and the same cosine schedule: ``full``, the run's
own update (it must retrace the run's logged evaluations, which the script checks where the run's
result file has them), and ``frozen``, the actor's step alone (``ReCOIL.policy_step``) on the AWR
weights of the checkpoint's V and target Q, which no longer change. If the frozen actor keeps the
expert's level where the run's collapses, what drives the collapse is the value learners' motion;
if it collapses as well, the actor's own steps on those weights do. Evaluations as the run's
(every ``--eval-every`` steps, the run's number of episodes and seeds, deterministic actions).

The sweep keeps a run's last checkpoint only: an earlier one comes from a rerun of the run with
each checkpoint copied as it is written (a seed fixes a run's curve on a machine: the rerun's
evaluations equal the run's to the bit, which this script's ``full`` mode checks again).

    python reproduce/table1/investigations/frozen_values.py --run runs/sweep/recoil/hopper-random+few-expert/seed0-300000-bf16-compiled \\
        --checkpoint snapshots/step-220000.pt --steps 40000

Writes ``<out>/<dataset>-<run>-from<step>-<mode>.json`` (default ``results/frozen_values/recoil``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import torch
from tqdm import tqdm

from agents.campaign.runs import Run, trained_learner, trained_state
from agents.loop import Learner
from imitate_data import load_dataset
from imitate_data.files import atomic_write_text

RESULTS = Path(__file__).resolve().parents[3] / "results"
MODES = ("full", "frozen")


def frozen_values_update(learner: Learner) -> None:
    """``ReCOIL.update`` with its V and Q steps and the Polyak average left out: the weights come
    from the values as they are."""
    recoil = learner.algorithm
    batch = learner.data.sample(recoil.batch_sizes, learner.generator, recoil.batch_keys)
    mix, n = batch["offline"], len(batch["offline"]["observations"])
    with learner.autocast:
        obs = torch.cat([mix["observations"], batch["expert"]["observations"]])
        actions = torch.cat([mix["actions"], batch["expert"]["actions"]])
        _, weights = recoil.advantage_weights(obs, recoil.target_q(obs, actions), n)
        recoil.policy_step(obs[:n], actions[:n], weights)


def go_on(run: Run, checkpoint: Path, steps: int, eval_every: int, mode: str) -> tuple[int, list[dict]]:
    """The checkpoint's step and the evaluations of ``steps`` more updates from it in ``mode``."""
    dataset = load_dataset(run.dataset, sizes=run.sizes, build=False, progress=False)
    state = trained_state(run, dataset, checkpoint)
    if state["name"] != "recoil" or state["seed"] != run.seed:
        raise SystemExit(f"{checkpoint} is a {state['name']} checkpoint of seed {state['seed']}, "
                         f"not of {run.label}")
    learner = trained_learner(run, dataset, state)
    learner.generator.set_state(state["generator"])
    torch.set_rng_state(state["torch_rng"])
    if state.get("compile", False):  # compiled kernels round as the run's did
        learner.compile()
    evaluations = []
    for step in tqdm(range(state["step"] + 1, state["step"] + steps + 1), desc=f"{mode} from {state['step']}"):
        if mode == "full":
            learner.update()
        else:
            frozen_values_update(learner)
        if step % eval_every == 0:
            returns = learner.evaluate(run.eval_episodes).returns
            evaluations.append({"step": step, "return_mean": float(returns.mean()),
                                "d4rl_normalized_score": float(dataset.d4rl_normalize_score(returns.mean()))})
            tqdm.write(f"{mode} at {step}: D4RL {evaluations[-1]['d4rl_normalized_score']:.1f}")
    return state["step"], evaluations


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=Path, required=True, help="the recoil sweep run's folder (its run.json)")
    parser.add_argument("--checkpoint", type=Path, required=True, help="a checkpoint of that run before its last step")
    parser.add_argument("--steps", type=int, default=40_000)
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES))
    parser.add_argument("--eval-every", type=int, default=None, help="default: the run's")
    parser.add_argument("--out", type=Path, default=RESULTS / "frozen_values" / "recoil")
    args = parser.parse_args()
    torch.set_num_threads(1)
    run = dataclasses.replace(Run.from_folder(args.run), results_root=RESULTS / "runs")
    if run.algorithm != "recoil":
        raise SystemExit(f"{args.run} is a {run.algorithm} run; this continues recoil runs")
    logged = ({e["step"]: e for e in json.loads(run.result_path.read_text())["evaluations"]}
              if run.result_path.exists() else {})
    eval_every = args.eval_every or run.eval_every
    for mode in args.modes:
        from_step, evaluations = go_on(run, args.checkpoint, args.steps, eval_every, mode)
        for row in evaluations:
            if row["step"] in logged:
                row["run_d4rl_normalized_score"] = logged[row["step"]]["d4rl_normalized_score"]
        unequal = [row["step"] for row in evaluations
                   if row["step"] in logged and row["return_mean"] != logged[row["step"]]["return_mean"]]
        if mode == "full" and unequal:
            raise SystemExit(f"full mode does not retrace the run at steps {unequal}: the checkpoint is not "
                             f"this run's, or this machine rounds otherwise; nothing written")
        print(mode, " ".join(f"{row['step']}: {row['d4rl_normalized_score']:.1f}" for row in evaluations))
        report = {"run": str(args.run), "dataset": run.dataset, "seed": run.seed, "steps": run.steps,
                  "mode": mode, "from_step": from_step, "evaluations": evaluations}
        atomic_write_text(args.out / f"{run.dataset}-{args.run.name}-from{from_step}-{mode}.json",
                          json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
