"""Build full-size datasets, measure them, and write the cards of datasets.md.

    python scripts/datasets_card.py hopper-random+expert hopper-medium+expert ...
    python scripts/datasets_card.py --cards-only        # re-render datasets.md

For each name: wall-clock build time (sources built for an earlier name are reused and their
time is not counted again), disk use of every Minari dataset and cache it needs, reference
scores, counts and returns, and for the goal-conditioned tasks success rates. Results go to
results/datasets/<name>.json (committed); the cards in datasets.md are rendered from those files
and say "pending" where none exists.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from imitate_data import build_dataset, experts, goals, list_datasets, load_dataset, policies, storage
from imitate_data.registry import COMPOSITIONS, D4RL_REF_SCORES, GOAL_TASKS, TASKS, DatasetSizes
from imitate_data.storage import dataset_path
from imitate_data.zoo.ship import SHIP_MINIMUM
from imitate_data.zoo.train import SACConfig

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results" / "datasets"


def disk_mb(dataset_id: str) -> float:
    folder = dataset_path(dataset_id)
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 1e6


def episode_returns(transitions) -> np.ndarray:
    starts = np.asarray(transitions.episode_starts)
    return np.add.reduceat(np.asarray(transitions.rewards, dtype=np.float64), starts)


def success_rate(flags: list[bool]) -> float | None:
    return float(np.mean(flags)) if flags else None


def goal_measures(ds) -> dict:
    """Success rates of a goal-conditioned composition: the reference policies', its sources' and
    its mixture's trajectories' (those the environment ended: the cut last one has none)."""
    attrs = storage.episode_attrs(ds.minari_ids["offline"])
    known = [(a["source"] == "expert", flag) for a in attrs if (flag := storage.recorded_success(a)) is not None]
    sources = ds.composition.source_ids(DatasetSizes())
    return {
        "ref_success_rates": [ds.metadata["ref_min_success_rate"], ds.metadata["ref_max_success_rate"]],
        "source_success_rates": {level: storage.read_metadata(sid)["imitate_data"]["success_rate"]
                                 for level, sid in sources.items()},
        "success_expert_trajectories": success_rate([s for expert, s in known if expert]),
        "success_offline_trajectories": success_rate([s for expert, s in known if not expert]),
        "observation_layout": ds.observation_layout,
    }


def measure(name: str) -> dict:
    start, cpu_start = time.perf_counter(), time.process_time()
    build_dataset(name)
    build_s, build_cpu_s = time.perf_counter() - start, time.process_time() - cpu_start
    ds = load_dataset(name, build=False)
    comp = ds.composition
    sizes = DatasetSizes()
    ids = {**{f"source:{k}": v for k, v in comp.source_ids(sizes).items()}, **{f"split:{k}": v for k, v in ds.minari_ids.items()}}
    offline_returns = episode_returns(ds.offline)
    expert_mask = np.asarray(ds.offline.is_expert)[np.asarray(ds.offline.episode_starts)]
    return {
        "name": name, "build_seconds": round(build_s, 1),
        # CPU time does not grow with the load of other jobs on the machine, wall time does
        "build_cpu_seconds": round(build_cpu_s, 1), "minari_ids": ids,
        "disk_mb": {key: round(disk_mb(sid), 1) for key, sid in ids.items()},
        "offline_transitions": len(ds.offline), "offline_episodes": ds.offline.num_episodes,
        "expert_transitions_in_offline": int(np.count_nonzero(ds.offline.is_expert)),
        "expert_trajectories_in_offline": int(expert_mask.sum()),
        "expert_split_transitions": len(ds.expert),
        "terminals": int(np.count_nonzero(ds.offline.terminals)), "timeouts": int(np.count_nonzero(ds.offline.timeouts)),
        "return_expert_trajectories": [float(offline_returns[expert_mask].mean()), float(offline_returns[expert_mask].std())],
        "return_offline_trajectories": [float(offline_returns[~expert_mask].mean()), float(offline_returns[~expert_mask].std())],
        "ref_min_score": ds.ref_min_score, "ref_max_score": ds.ref_max_score,
        "d4rl_ref_scores": [ds.metadata["d4rl_ref_min_score"], ds.metadata["d4rl_ref_max_score"]],
        "content_sha256": ds.metadata["content_sha256"], "zoo": ds.metadata["imitate_data"]["zoo"],
        "software": ds.metadata["imitate_data"].get("software"),  # None: built before it was recorded
        **(goal_measures(ds) if goals.is_goal_task(comp.task) else {}),
    }


def measured_lines(name: str, r: dict) -> list[str]:
    """The card lines every measured composition shares: build, counts, disk, checksum."""
    disk = ", ".join(f"{k} {v} MB" for k, v in r["disk_mb"].items())
    return [
        f"- Measured (`python scripts/datasets_card.py {name}`): build {r['build_seconds']} s"
        + (f" ({r['build_cpu_seconds']} s of CPU)" if "build_cpu_seconds" in r else "") + "; "
        f"{r['offline_transitions']} offline transitions in {r['offline_episodes']} episodes "
        f"({r['expert_transitions_in_offline']} expert transitions in {r['expert_trajectories_in_offline']} trajectories), "
        f"{r['terminals']} terminations, {r['timeouts']} truncations.",
        f"- Disk: {disk}.", f"- content_sha256 `{r['content_sha256'][:16]}...`; "
        + ("recorded with " + ", ".join(f"{k} {v}" for k, v in r["software"].items()) if r.get("software")
           else "its software stack was not recorded then") + ".",
    ]


def goal_card(name: str) -> str:
    comp = COMPOSITIONS[name]
    sizes = DatasetSizes()
    ids = comp.source_ids(sizes)
    env = goals.make_env(comp.task)
    layout = " | ".join(f"{key} {start}:{stop}" for key, (start, stop) in goals.layout(env).items())
    offline = ("uniform random actions" if comp.offline_level == "random" else
               f"the scripted expert with each action replaced by a uniform random one with probability "
               f"{experts.MEDIUM_EPSILON[comp.task]}")
    lines = [f"### {name}", "",
             f"- Environment: `{GOAL_TASKS[comp.task]}` (gymnasium-robotics, default kwargs, "
             f"{env.spec.max_episode_steps}-step limit); flat state [{layout}] in `Transitions` and `make_env()`, "
             "the Dict in the Minari data.",
             f"- Offline split `{comp.split_id('offline', sizes)}`: the first {sizes.n_expert(comp.task, comp.expert_level)} "
             f"trajectories of `{ids['expert']}`, then all {sizes.offline_steps_of(comp.task):,} transitions of "
             f"`{ids[comp.offline_level]}` ({offline}).",
             f"- Expert split `{comp.split_id('expert', sizes)}`: the first 1000 expert transitions (also inside the mixture)."]
    result_file = RESULTS / f"{name}.json"
    if not result_file.exists():
        return "\n".join(lines + ["- Full-size numbers: pending (not yet built and measured here)."])
    r = json.loads(result_file.read_text())
    rate = lambda x: "n/a" if x is None else f"{x:.2f}"  # noqa: E731
    lines += measured_lines(name, r)[:1] + [
        f"- ref_min_score {r['ref_min_score']:.2f}, ref_max_score {r['ref_max_score']:.2f} (100 seeded episodes; "
        f"success rates {rate(r['ref_success_rates'][0])} and {rate(r['ref_success_rates'][1])}); expert trajectories' "
        f"return {r['return_expert_trajectories'][0]:.2f} ± {r['return_expert_trajectories'][1]:.2f} (success "
        f"{rate(r['success_expert_trajectories'])}), offline trajectories' {r['return_offline_trajectories'][0]:.2f} ± "
        f"{r['return_offline_trajectories'][1]:.2f} (success {rate(r['success_offline_trajectories'])}, of the episodes "
        "the environment ended).",
    ] + measured_lines(name, r)[1:]
    return "\n".join(lines)


def card(name: str) -> str:
    comp = COMPOSITIONS[name]
    sizes = DatasetSizes()
    n_expert = sizes.n_expert(comp.task, comp.expert_level)
    offline_level = comp.offline_level
    lines = [f"### {name}", "",
             f"- Environment: `{TASKS[comp.task]}` (Gymnasium MuJoCo v5, default kwargs, 1000-step limit).",
             f"- Offline split `{comp.split_id('offline', sizes)}`: the first {n_expert} trajectories of "
             f"`{comp.source_ids(sizes)['expert']}`, then all 1,000,000 transitions of `{comp.source_ids(sizes)[offline_level]}`"
             + (" (uniform random actions)." if offline_level == "random" else " (the zoo's medium policy, sampled actions)."),
             f"- Expert split `{comp.split_id('expert', sizes)}`: the first 1000 expert transitions (also inside the mixture).",
             "- Metadata: `ref_min_score` / `ref_max_score` (random and expert policy, 100 seeded episodes), D4RL's "
             f"reference scores ({D4RL_REF_SCORES[comp.task][0]} / {D4RL_REF_SCORES[comp.task][1]}), zoo hashes, recipe, "
             "`content_sha256`."]
    result_file = RESULTS / f"{name}.json"
    if result_file.exists():
        r = json.loads(result_file.read_text())
        measured = measured_lines(name, r)
        lines += measured[:1] + [
            f"- ref_min_score {r['ref_min_score']:.1f}, ref_max_score {r['ref_max_score']:.1f}; expert trajectories' return "
            f"{r['return_expert_trajectories'][0]:.1f} ± {r['return_expert_trajectories'][1]:.1f}, "
            f"offline trajectories' {r['return_offline_trajectories'][0]:.1f} ± {r['return_offline_trajectories'][1]:.1f}.",
        ] + measured[1:]
    else:
        zoo = policies.zoo_manifest().get(comp.task, {})
        missing = [lvl for lvl in ("expert", "medium" if offline_level == "medium" else None) if lvl and lvl not in zoo]
        lines.append("- Full-size numbers: pending"
                     + (f" (the zoo has no {comp.task} {' / '.join(missing)} policy yet)." if missing else
                        " (not yet built and measured here)."))
    return "\n".join(lines)


def _train_command(task: str, config: dict) -> str:
    """The trainer's command line: the seed, then every option that differs from SACConfig's."""
    defaults = dataclasses.asdict(SACConfig())
    options = [f"--seed {config['seed']}"]
    for name, value in config.items():
        if name in defaults and name not in ("task", "seed") and value != defaults[name]:
            flag = f"--{name.replace('_', '-')}"
            options.append(flag if isinstance(value, bool) else f"{flag} {value}")
    return f"`python -m imitate_data.zoo.train --task {task} {' '.join(options)}`"


def zoo_table() -> str:
    manifest = policies.zoo_manifest()
    rows = ["| task | expert return (deterministic) | expert (sampled) | medium (deterministic) | medium / expert | D4RL expert reference | minimum to ship | expert / medium snapshot (env steps) | run length when shipped |",
            "|---|---|---|---|---|---|---|---|---|"]
    commands, curves = [], []
    for task in TASKS:
        entry = manifest.get(task)
        if entry is None:
            rows.append(f"| {task} | not trained yet | | | | {D4RL_REF_SCORES[task][1]} | {SHIP_MINIMUM[task]:.0f} | | |")
            continue
        e, m = entry["expert"], entry["medium"]
        shortfall = SHIP_MINIMUM[task] - e["return_deterministic"]["mean"]
        minimum = f"{SHIP_MINIMUM[task]:.0f}" + (f" (short by {shortfall:.0f})" if shortfall > 0 else "")
        rows.append(f"| {task} | {e['return_deterministic']['mean']:.0f} ± {e['return_deterministic']['std']:.0f} | "
                    f"{e['return_sampled']['mean']:.0f} ± {e['return_sampled']['std']:.0f} | "
                    f"{m['return_deterministic']['mean']:.0f} ± {m['return_deterministic']['std']:.0f} | "
                    f"{m['fraction_of_expert']:.2f} | {D4RL_REF_SCORES[task][1]} | {minimum} | {e['step']} / {m['step']} | "
                    f"{entry['training']['env_steps_trained']} |")
        commands.append(f"- {task}: {_train_command(task, entry['training']['config'])}")
        if (ROOT / "results" / "zoo" / f"{task}.png").exists():
            curves.append(f"![SAC {task}](results/zoo/{task}.png)")
    return "\n".join(rows) + (
        "\n\nReturns measured by `python -m imitate_data.zoo.ship --task TASK --episodes 100 --candidates 3` "
        "(ant: `--candidates 5`; the expert of its first try, chosen among the 3 best training evaluations, "
        "measured 3443, below the minimum, and training went on) "
        "over 100 seeded episodes and recorded in `imitate_data/zoo/zoo.json`; ship also copies the run's "
        "evaluation log to `results/zoo/TASK-log.csv` and draws the curves below. Trained by:\n\n"
        + "\n".join(commands) + "\n\n" + "\n".join(curves))


HEADER = """# datasets.md: the imitate-data benchmark datasets

The 12 compositions of the ReCOIL/SMODICE protocol, built locally from the package's policy zoo
and stored as Minari datasets. Protocol (SMODICE's, reused by ReCOIL): offline mixture = all of the
`random` (or `medium`) source, 1M transitions, plus the first N expert trajectories (N = 200,
walker2d 100, 30 for `random+few-expert`), expert trajectories first as in SMODICE; expert split =
the first 1000 expert transitions, also inside the mixture. Terminations and truncations are kept
apart and no transition is dropped (every transition has its true next observation; a source's
last episode is cut by the 1M budget and marked truncated). The Minari data keep Gymnasium's flags as
recorded, so a step can be both terminated and truncated (an episode that terminates on its last
allowed step: one in hopper-random+expert's offline split); the D4RL-layout outputs (`as_d4rl()`,
`imitate-data export --format d4rl`, `to_d3rlpy()`) follow D4RL's convention instead, where
`timeouts` is never true where `terminals` is (terminal wins). Observation and action spaces are
declared float32, the stored dtype (datasets built before this keep MuJoCo's float64 declaration).

Differences from the references: Gymnasium MuJoCo v5 instead of gym/mujoco-py v2 (physics and
observations differ, so D4RL-normalised scores are for orientation only); our own SAC policies
instead of D4RL's; `ref_max_score` is the mean return of our expert with sampled actions (how it
recorded the data) over 100 seeded episodes, `ref_min_score` that of uniform random actions.

Numbers are written by `python scripts/datasets_card.py NAME...` from results/datasets/*.json.
A seed fixes a dataset's bytes for one software stack (MuJoCo above all, then gymnasium, numpy and
torch, recorded in each dataset's provenance): another MuJoCo release changes the physics slightly
and the same seeds roll out other episodes, with other checksums and reference scores
(docs/guarantees.md). A build's time is its wall clock, then the CPU time of the build process, which
other jobs on the machine do not inflate; a name whose sources an earlier name built counts only
its own composition.

## Policy zoo

{zoo}

"""


GOAL_HEADER = """## Goal-conditioned datasets: PointMaze and Fetch

Fifteen more compositions of the same three forms, recorded here from scripted policies
(`imitate_data/experts.py`: code, no weights, no download), with gymnasium-robotics'
`PointMaze_UMaze-v3`, `PointMaze_Medium-v3`, `PointMaze_Large-v3`, `FetchReach-v4` and `FetchPush-v4`
at their defaults (mazes: a continuing task whose goal stays put, reward 1 on each step within 0.45
of the goal, time limits 300 / 600 / 800 steps, never terminated; Fetch: reward -1 on each step
farther than 5 cm from the goal, 50 steps). `list_datasets("goal-conditioned")` names them (the
default `list_datasets()` stays the 12 above).

- Levels. random: uniform actions. expert: PointMaze, breadth-first search over the maze's cells
  and a PD controller to the centre of the next cell of the path (D4RL maze2d's gains, 10 and 1),
  to the goal in its own cell; FetchReach, the gripper driven to the goal; FetchPush, the gripper
  behind the block, down, and pushing it to the goal. medium: the expert with each action replaced
  by a uniform random one with probability epsilon (below), set per task to about a third of the
  way from random to expert, as D4RL's medium policies score about a third of their expert.
  The experts act deterministically.
- Sizes. Each random and medium source holds 500,000 transitions (PointMaze) or 100,000 (Fetch),
  so that a build of one task takes a few minutes of one core (`PROTOCOL_OFFLINE_STEPS`); the
  expert source holds 200 trajectories. Mixtures as above: the first 200 expert trajectories (30
  for `random+few-expert`), then all of the random or medium source; expert split = the first 1000
  expert transitions.
- Observations. The Minari data keep the Dict (`observation`, `achieved_goal`, `desired_goal`) as
  the environment gives it; `Transitions` and `make_env()` hold its flat state, the entries side by
  side in the Dict's key order, as Gymnasium's `FlattenObservation` gives it
  (`ImitationDataset.observation_layout`, `observation_layout` in the provenance).
- Success, beside return and score: each episode that the environment ended carries `success` (its
  last step's flag) among its Minari episode metadata; each source records its `success_rate`;
  every dataset records `ref_min_success_rate` and `ref_max_success_rate` (the random and expert
  policies over the 100 reference episodes); `NormalizedScore` adds `episode_success`.
- Reference scores are measured at build time as for locomotion. No D4RL data exist for these
  environments, so `d4rl_ref_min_score` / `d4rl_ref_max_score` repeat ours.
- Fetch with mujoco 4: gymnasium-robotics 1.4 fails an assertion on every joint while it makes a
  Fetch environment; `make_env()` (and every environment this package makes) mends it
  (`envs._mend_robotics`). Minari's own `recover_environment()` in a process that has not made one
  through this package meets the failure.

Measured by `python scripts/datasets_card.py TASK-random+expert TASK-medium+expert
TASK-random+few-expert` (in that order, so the first builds the random and expert sources and the
reference scores, the second the medium source), one process, at nice 10, on this machine's AMD
EPYC (2 cores, both busy with other jobs: a load average of about 8 while Fetch was built, hence its
wall times far above its CPU times, the figure to plan with):

{table}

"""


def goal_table() -> str:
    rows = ["| task | epsilon (medium) | random: return, success | medium: return (normalised), success | expert: "
            "return, success (100 episodes) | expert source: success (200 trajectories) | build of the task: wall / CPU |",
            "|---|---|---|---|---|---|---|"]
    for task in GOAL_TASKS:
        names = [n for n in list_datasets("goal-conditioned") if COMPOSITIONS[n].task == task]
        results = {n: json.loads((RESULTS / f"{n}.json").read_text()) for n in names if (RESULTS / f"{n}.json").exists()}
        if len(results) < len(names):
            rows.append(f"| {task} | {experts.MEDIUM_EPSILON[task]} | pending | | | | |")
            continue
        r = results[f"{task}-random+expert"]
        medium = results[f"{task}-medium+expert"]
        low, high = r["ref_min_score"], r["ref_max_score"]
        medium_return = medium["return_offline_trajectories"][0]
        wall = sum(x["build_seconds"] for x in results.values())
        cpu = sum(x["build_cpu_seconds"] for x in results.values())
        rows.append(f"| {task} | {experts.MEDIUM_EPSILON[task]} | {low:.2f}, {r['ref_success_rates'][0]:.2f} | "
                    f"{medium_return:.2f} ({100 * (medium_return - low) / (high - low):.0f}), "
                    f"{medium['source_success_rates']['medium']:.2f} | {high:.2f}, {r['ref_success_rates'][1]:.2f} | "
                    f"{r['source_success_rates']['expert']:.2f} | {wall:.0f} s / {cpu:.0f} s |")
    return "\n".join(rows) + (
        "\n\nThe medium's return is the mean over its source's episodes (the last one cut by the budget), its "
        "success rate over those the environment ended; normalised on the task's reference scores.")


def total_disk(names: list[str], budget: str) -> str:
    results = [json.loads((RESULTS / f"{n}.json").read_text()) for n in names if (RESULTS / f"{n}.json").exists()]
    if not results:
        return ""
    by_id = {}
    for r in results:
        by_id.update({r["minari_ids"][k]: v for k, v in r["disk_mb"].items()})
    return (f"\nDisk use of everything measured so far: {sum(by_id.values()):.0f} MB for "
            f"{len(by_id)} Minari datasets with their caches ({budget}).\n")


def render() -> None:
    locomotion, goal = list_datasets(), list_datasets("goal-conditioned")
    text = HEADER.format(zoo=zoo_table()) + "## Cards\n\n" + "\n\n".join(card(n) for n in locomotion) + "\n"
    text += total_disk(locomotion, "budget: 10 GB for all 12")
    text += "\n" + GOAL_HEADER.format(table=goal_table()) + "\n\n".join(goal_card(n) for n in goal) + "\n"
    text += total_disk(goal, "the fifteen goal-conditioned compositions")
    (ROOT / "datasets.md").write_text(text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("names", nargs="*")
    parser.add_argument("--cards-only", action="store_true")
    args = parser.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    if not args.cards_only:
        for name in args.names:
            result = measure(name)
            (RESULTS / f"{name}.json").write_text(json.dumps(result, indent=1))
            print(json.dumps(result, indent=1))
    render()


if __name__ == "__main__":
    main()
