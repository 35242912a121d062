"""Build full-size datasets, measure them, and write the cards of datasets.md.

    python scripts/datasets_card.py hopper-random+expert hopper-medium+expert ...
    python scripts/datasets_card.py --cards-only        # re-render datasets.md

For each name: wall-clock build time (sources built for an earlier name are reused and their
time is not counted again), disk use of every Minari dataset and cache it needs, reference
scores, counts and returns. Results go to results/datasets/<name>.json (committed); the
cards in datasets.md are rendered from those files and say "pending" where none exists.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from imitate_data import build_dataset, load_dataset, policies
from imitate_data.registry import COMPOSITIONS, D4RL_REF_SCORES, TASKS, DatasetSizes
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
        "d4rl_ref_scores": list(D4RL_REF_SCORES[comp.task]),
        "content_sha256": ds.metadata["content_sha256"], "zoo": ds.metadata["imitate_data"]["zoo"],
        "software": ds.metadata["imitate_data"].get("software"),  # None: built before it was recorded
    }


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
        disk = ", ".join(f"{k} {v} MB" for k, v in r["disk_mb"].items())
        lines += [
            f"- Measured (`python scripts/datasets_card.py {name}`): build {r['build_seconds']} s"
            + (f" ({r['build_cpu_seconds']} s of CPU)" if "build_cpu_seconds" in r else "") + "; "
            f"{r['offline_transitions']} offline transitions in {r['offline_episodes']} episodes "
            f"({r['expert_transitions_in_offline']} expert transitions in {r['expert_trajectories_in_offline']} trajectories), "
            f"{r['terminals']} terminations, {r['timeouts']} truncations.",
            f"- ref_min_score {r['ref_min_score']:.1f}, ref_max_score {r['ref_max_score']:.1f}; expert trajectories' return "
            f"{r['return_expert_trajectories'][0]:.1f} ± {r['return_expert_trajectories'][1]:.1f}, "
            f"offline trajectories' {r['return_offline_trajectories'][0]:.1f} ± {r['return_offline_trajectories'][1]:.1f}.",
            f"- Disk: {disk}.", f"- content_sha256 `{r['content_sha256'][:16]}...`; "
            + ("recorded with " + ", ".join(f"{k} {v}" for k, v in r["software"].items()) if r.get("software")
               else "its software stack was not recorded then") + ".",
        ]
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


def render() -> None:
    text = HEADER.format(zoo=zoo_table()) + "## Cards\n\n" + "\n\n".join(card(n) for n in COMPOSITIONS) + "\n"
    total = [json.loads(p.read_text()) for p in RESULTS.glob("*.json")]
    if total:
        by_id = {}
        for r in total:
            by_id.update({r["minari_ids"][k]: v for k, v in r["disk_mb"].items()})
        text += (f"\nDisk use of everything measured so far: {sum(by_id.values()):.0f} MB for "
                 f"{len(by_id)} Minari datasets with their caches (budget: 10 GB for all 12).\n")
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
