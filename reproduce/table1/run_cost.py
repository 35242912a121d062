"""What one Table 1 run of each method costs, measured before the campaign runs it, so that its
budget is written first.

For each task, on its ``random+expert`` cell with the campaign's settings
(``train(precision="bf16", compile=True)``, the task's defaults), it builds every algorithm and
times the parts of a run the loop does:

* the discriminator pretraining of the methods that have one (``disc_steps`` updates, its
  compilation included, as a run pays it once);
* the agent's updates: ``--warmup`` updates (compilation) untimed, then ``--rounds`` rounds of
  ``--updates`` updates;
* evaluation: ``--eval-steps`` environment steps of the algorithm's deterministic policy through
  the same wrappers as ``agents.loop.evaluate``; a run's evaluations are costed as if every
  episode lasted the full 1000 steps (the worst case: 10 x 10 periodic + 50 final episodes).

projected run = pretraining + (steps - disc_steps) x seconds per update + 150000 x seconds per
environment step, per round. The campaign's two runs share the machine while this measures, and
their load varies, so every round also times the anchor, ``recoil`` on hopper, whose committed
100k runs (``results/runs/recoil/hopper-*``) give its real cost. A method's cost is that wall
time times the median over rounds of its projection over the anchor's in the same round.

    python reproduce/table1/run_cost.py [--algorithms recoil smodice oril rce bc ivlearn] [--tasks hopper ...]

It writes ``results/run_cost.json``, which ``imitate-sweep table`` shows in its budget for the
algorithms that have no timed 100k run yet. Measurements of the algorithms and tasks not named
stay in the file as they were, each with the command and anchor that measured it.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from pathlib import Path

import torch
from tqdm import tqdm

from agents.campaign.results import load_results
from agents.loop import Learner, policy_action
from imitate_data import load_dataset
from imitate_data.files import atomic_file

RESULTS = Path(__file__).resolve().parents[2] / "results"
EVALUATION_EPISODES = 10 * 10 + 50  # ten periodic evaluations of 10 episodes, one final of 50
EPISODE_STEPS = 1000
ANCHOR = ("recoil", "hopper")


class Subject:
    """One algorithm on one task, built and stepped as ``train(precision="bf16", compile=True)`` does."""

    def __init__(self, name: str, dataset, steps: int):
        self.learner = Learner.build(name, dataset, steps=steps, seed=0, precision="bf16")
        self.learner.compile()
        self.disc_steps = getattr(self.learner.config, "disc_steps", 0)
        self.pretraining_s = self.time_updates(self.disc_steps)
        self.env_step_s = 0.0
        self.update_s: list[float] = []

    def time_updates(self, count: int) -> float:
        start = time.perf_counter()
        self.learner.update(count)
        return time.perf_counter() - start

    def time_env_steps(self, count: int, seed: int = 0) -> float:
        """Seconds per environment step of deterministic actions, as ``agents.loop.evaluate`` acts."""
        learner = self.learner
        act = policy_action(learner.algorithm)
        with learner.data.wrap_env(learner.dataset.make_env()) as env:
            obs, _ = env.reset(seed=seed)
            start = time.perf_counter()
            for _ in range(count):
                obs, _, terminated, truncated, _ = env.step(act(obs))
                if terminated or truncated:
                    obs, _ = env.reset()
            return (time.perf_counter() - start) / count

    def projected_s(self, update_s: float) -> float:
        return (self.pretraining_s + (self.learner.steps - self.disc_steps) * update_s
                + EVALUATION_EPISODES * EPISODE_STEPS * self.env_step_s)

    def record(self) -> dict:
        learner = self.learner
        return {"algorithm": learner.name, "task": learner.dataset.composition.task, "dataset": learner.dataset.name,
                "config": dataclasses.asdict(learner.config), "disc_steps": self.disc_steps,
                "pretraining_s": self.pretraining_s, "update_s": self.update_s, "env_step_s": self.env_step_s,
                "projected_s": self.projected_s(statistics.median(self.update_s))}


def anchor_wall_s(results_root: Path, steps: int) -> float:
    """Median wall time of the anchor's committed runs at ``steps`` that did not resume."""
    walls = [r["wall_time_s"] for r in load_results(results_root)
             if (r["algorithm"], r["dataset"].split("-")[0], r["steps"], r["precision"]) == (*ANCHOR, steps, "bf16")
             and r.get("compile") and not r.get("resumed_from_step")]
    if not walls:
        raise SystemExit(f"no finished {ANCHOR[0]} run on {ANCHOR[1]} at {steps} steps under {results_root}: "
                         "the projections have nothing to be scaled by")
    return statistics.median(walls)


def merged(path: Path, steps: int, rows: list[dict], anchors: dict[str, dict]) -> tuple[list[dict], dict[str, dict]]:
    """``rows`` in place of the measurements of the same (algorithm, task) in the report at
    ``path``, the others kept with the command that measured them, and the anchors of the
    commands left: a method is measured again, after a change of its speed, without timing every
    other one."""
    try:
        previous = json.loads(path.read_text())
    except FileNotFoundError:
        return rows, anchors
    if previous["steps"] != steps:
        raise SystemExit(f"{path} projects runs of {previous['steps']} steps, not {steps}: pass another --out")
    by_key = {(r["algorithm"], r["task"]): r for r in previous["measurements"]}
    by_key.update({(r["algorithm"], r["task"]): r for r in rows})
    rows = list(by_key.values())
    commands = dict.fromkeys(r["command"] for r in rows)
    return rows, {c: anchors[c] if c in anchors else previous["anchors"][c] for c in commands}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algorithms", nargs="*", default=["recoil", "smodice", "oril", "rce", "bc", "ivlearn"])
    parser.add_argument("--tasks", nargs="*", default=["hopper", "halfcheetah", "walker2d", "ant"])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--warmup", type=int, default=50)
    parser.add_argument("--updates", type=int, default=60)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--eval-steps", type=int, default=2000)
    parser.add_argument("--out", type=Path, default=RESULTS / "run_cost.json")
    args = parser.parse_args()
    torch.set_num_threads(1)
    wall = anchor_wall_s(RESULTS / "runs", args.steps)
    anchor = Subject(ANCHOR[0], load_dataset(f"{ANCHOR[1]}-random+expert"), args.steps)
    anchor.time_updates(args.warmup)
    anchor.env_step_s = anchor.time_env_steps(args.eval_steps)
    rows = []
    with tqdm(total=len(args.algorithms) * len(args.tasks), desc="run cost") as bar:
        for task in args.tasks:
            dataset = load_dataset(f"{task}-random+expert")
            group = []
            for name in args.algorithms:
                bar.set_postfix_str(f"{name} on {task}")
                subject = Subject(name, dataset, args.steps)
                subject.time_updates(args.warmup)
                subject.env_step_s = subject.time_env_steps(args.eval_steps)
                group.append(subject)
                bar.update(1)
            ratios: dict[int, list[float]] = {id(s): [] for s in group}
            for _ in range(args.rounds):
                anchor_s = anchor.time_updates(args.updates) / args.updates
                anchor.update_s.append(anchor_s)
                for subject in group:
                    subject.update_s.append(subject.time_updates(args.updates) / args.updates)
                    ratios[id(subject)].append(subject.projected_s(subject.update_s[-1]) / anchor.projected_s(anchor_s))
            for subject in group:
                # records only: the subjects (their data and networks) go with the task
                rows.append(subject.record() | {"core_hours": wall * statistics.median(ratios[id(subject)]) / 3600})
            del group, dataset  # one task's datasets in memory at a time
    print(f"anchor: {ANCHOR[0]} on {ANCHOR[1]}, committed 100k wall time {wall / 3600:.2f} h")
    print(f"{'algorithm':10s} {'task':12s} {'update ms':>9s} {'pretrain s':>10s} {'env step ms':>11s} {'core-hours':>10s}")
    for row in rows:
        print(f"{row['algorithm']:10s} {row['task']:12s} {1e3 * statistics.median(row['update_s']):9.2f} "
              f"{row['pretraining_s']:10.1f} {1e3 * row['env_step_s']:11.3f} {row['core_hours']:10.2f}")
    command = "python reproduce/table1/run_cost.py " + " ".join(
        f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}"
        for k, v in vars(args).items() if k != "out")
    rows, anchors = merged(args.out, args.steps, [row | {"command": command} for row in rows], {command: {
        "algorithm": ANCHOR[0], "task": ANCHOR[1], "wall_s": wall, "update_s": anchor.update_s}})
    summary = {}
    for name in dict.fromkeys(r["algorithm"] for r in rows):
        per_task = {r["task"]: r["core_hours"] for r in rows if r["algorithm"] == name}
        # 36 runs = 3 cells x 3 seeds on each of the four tasks
        total = 9 * sum(per_task.values()) if len(per_task) == 4 else None
        summary[name] = {"core_hours_per_run": per_task, "core_hours_36_runs": total,
                         "commands": list(dict.fromkeys(r["command"] for r in rows if r["algorithm"] == name))}
        print(f"{name}: core-hours per run " + ", ".join(f"{t} {h:.2f}" for t, h in per_task.items())
              + (f"; 36 runs {total:.0f}" if total is not None else ""))
    report = {"steps": args.steps, "torch_version": torch.__version__, "measurements": rows, "summary": summary,
              "anchors": anchors}
    with atomic_file(args.out) as tmp:
        Path(tmp).write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
