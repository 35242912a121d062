"""Our own data, recorded from the shipped policy zoo (``source="zoo"``, the default).

Sources (``imitate/<task>/{random,medium,expert}-v0``) are recorded from the zoo's policies and
are the authority: one whose zoo policy changed is stale and must be re-recorded (``--force``).
Splits (``imitate/<task>/<offline>-<expert>/{offline,expert}-v0``) and their caches follow from
them (``compose``). Everything of one task is built under one file lock.

The goal-conditioned tasks (``registry.GOAL_TASKS``) are recorded the same way, from the scripted
policies of ``experts`` (the sha256 of their code stands for a checkpoint's), in the flat
environment of ``goals``; their Minari data keep the Dict observations, and their reference
entries add the random and expert policies' success rates.
"""
from __future__ import annotations

import contextlib
import shutil
import sys
from dataclasses import asdict

import gymnasium as gym

from imitate_data import compose, experts, goals, minari_writer, policies, storage
from imitate_data.collect import Outcome, WorkerPool, base_seed, collect, evaluate
from imitate_data.compose import SplitRecipe
from imitate_data.errors import DatasetError
from imitate_data.registry import (D4RL_REF_SCORES, MAX_EPISODE_STEPS, Composition, DatasetSizes, env_id,
                                   list_datasets, parse_name, sizes_argument, source_id)
from imitate_data.sources.base import (Inputs, Plan, checked_scores, package_version, random_policy_outcome,
                                       software_versions, source_problem)
from imitate_data.minari_writer import EnvLike

FORMAT = 0
LEVEL_ALGORITHMS = {
    "random": "uniform random actions (D4RL's random-level generator)",
    "medium": "SAC actor stopped at about 1/3 of the expert's return (imitate-data zoo), sampled actions",
    "expert": "SAC actor, best evaluation (imitate-data zoo), sampled actions",
}


SUCCESS_RATES = ("ref_min_success_rate", "ref_max_success_rate")  # beside ref_min_score / ref_max_score


def _env(task: str) -> gym.Env:
    """The environment that records ``task`` (and that ``make_env`` gives): flat observations for a
    goal-conditioned task."""
    return goals.make_env(task) if goals.is_goal_task(task) else gym.make(env_id(task))


def _spaces(task: str, env: gym.Env) -> EnvLike:
    """What the Minari data of ``task`` recorded in ``env`` declare (a goal-conditioned task's: Dict observations)."""
    return goals.data_spaces(env) if goals.is_goal_task(task) else env


def _algorithm(task: str, level: str) -> str:
    return experts.summary(task, level) if goals.is_goal_task(task) and level != "random" else LEVEL_ALGORITHMS[level]


def recipe(comp: Composition, sizes: DatasetSizes) -> SplitRecipe:
    """The recipe of one of our own compositions (sources recorded from the zoo)."""
    ids = comp.source_ids(sizes)
    return SplitRecipe(comp.name, ids[comp.offline_level], ids["expert"], sizes.n_expert(comp.task, comp.expert_level),
                       sizes.expert_split_steps, {split: comp.split_id(split, sizes) for split in ("offline", "expert")})


def rebuild_hint(name: str, sizes: DatasetSizes) -> str:
    return f"`imitate-data build {name} --force{sizes_argument(sizes)}`"


def _zoo_hashes(task: str) -> dict[str, str | None]:
    return {level: policies.policy_hash(task, level) for level in ("medium", "expert")}


def source_status(task: str, level: str, sizes: DatasetSizes) -> str | None:
    """None if the source exists and was recorded by the shipped zoo, else why not."""
    sid = source_id(task, level, sizes)

    def recorded_by_the_zoo(recorded: dict) -> str | None:
        shipped = _zoo_hashes(task)
        for used in ("expert", level) if level != "random" else ("expert",):
            if shipped[used] is not None and recorded.get("zoo", {}).get(used) != shipped[used]:
                return f"{sid} was recorded by another {used} policy than the shipped zoo's"
        return None

    return source_problem(sid, FORMAT, "is not built", ("format", "reads format"), recorded_by_the_zoo)


def status(comp: Composition, sizes: DatasetSizes) -> list[str]:
    """What stands between ``comp`` and a ready-to-load dataset (empty: ready)."""
    problems = [p for level in (comp.offline_level, "expert")
                if (p := source_status(comp.task, level, sizes)) is not None]
    if problems:  # a split copied without its sources: say so, not only that a source is not built
        problems += [storage.missing_sources_message(sid, missing) for sid in recipe(comp, sizes).split_ids.values()
                     if storage.exists(sid) and (missing := storage.missing_sources(sid))]
    return problems or compose.splits_status(recipe(comp, sizes), check_sources=False)


def build(comp: Composition, sizes: DatasetSizes = DatasetSizes(), *, progress: bool = True,
          force: bool = False, jobs: int = 1) -> None:
    """Build what ``comp`` needs that is missing or stale; ``force`` re-records its sources.
    ``jobs`` > 1: record in that many processes (the same bytes; see ``collect.collect``)."""
    WorkerPool.check_jobs(jobs)
    folder = storage.minari_root() / sizes.namespace / comp.task
    with storage.building(folder):
        needed = ["expert"] + (["medium"] if comp.offline_level == "medium" else [])
        zoo = {level: policies.load_policy(comp.task, level) for level in needed}  # fails at once
        if force:
            for sid in [comp.split_id(s, sizes) for s in ("offline", "expert")] + list(comp.source_ids(sizes).values()):
                shutil.rmtree(storage.dataset_path(sid), ignore_errors=True)
        if status(comp, sizes):  # something to write: is there room for it? (before hours of recording)
            storage.check_room(folder, bytes_needed(comp, sizes))
        missing = []
        for level in (comp.offline_level, "expert"):
            problem = source_status(comp.task, level, sizes)
            if problem is None:
                continue
            sid = source_id(comp.task, level, sizes)
            if storage.exists(sid):
                raise DatasetError(f"{problem}. Re-record it with {rebuild_hint(comp.name, sizes)}.")
            linked = [split for split in recipe(comp, sizes).split_ids.values()
                      if storage.exists(split) and sid in storage.missing_sources(split)]
            if linked and progress:  # minutes of recording that the user did not ask for: say why
                from tqdm import tqdm

                tqdm.write(f"{sid} is missing, but {linked[0]} links to its episodes (a split copied without its "
                           "sources?): re-recording it from the shipped zoo (deterministic, so the split stays "
                           "valid). Copy the sources with the splits, or use `imitate-data export --format minari`, "
                           "to skip this.", file=sys.stderr)
            missing.append((level, "re-record missing source" if linked else "record"))
        if missing:
            with WorkerPool(jobs) if jobs > 1 else contextlib.nullcontext() as pool:
                for level, verb in missing:
                    _record_source(comp.task, level, sizes, zoo, progress, pool, verb)
        rec = recipe(comp, sizes)
        ref = _reference_entries(storage.read_metadata(rec.offline_source), rec.offline_source)
        spaces = _spaces(comp.task, _env(comp.task))
        compose.compose_splits(rec, spaces,
                               {**_common_metadata(comp.task, sizes, ref),
                                "algorithm_name": "composition of imitate-data sources"},
                               _provenance(comp.task, sizes, spaces), progress,
                               f"Rebuild with {rebuild_hint(comp.name, sizes)}.")


def bytes_needed(comp: Composition, sizes: DatasetSizes) -> int:
    """About the disk a build of ``comp`` still needs (an upper bound: expert episodes counted at
    their time limit): sources not yet recorded, then both splits' transition caches."""
    env = _env(comp.task)
    obs, act = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    source_row, cache_row = (obs + act + 1) * 4 + 2, (2 * obs + act + 1) * 4 + 3  # float32 fields, bool flags
    expert_steps = sizes.expert_source_trajectories(comp.task) * MAX_EPISODE_STEPS
    offline_steps = sizes.offline_steps_of(comp.task)
    need = sum(steps * source_row for level, steps in ((comp.offline_level, offline_steps), ("expert", expert_steps))
               if not storage.exists(source_id(comp.task, level, sizes)))
    mixture = offline_steps + sizes.n_expert(comp.task, comp.expert_level) * MAX_EPISODE_STEPS
    need += mixture * cache_row + sizes.expert_split_steps * (source_row + cache_row)
    return int(need * 1.1) + (1 << 20)


def reference(task: str, sizes: DatasetSizes, expert: policies.Policy,
              progress: bool, pool: WorkerPool | None = None) -> dict[str, float]:
    """The reference entries of every dataset of ``task``: ref_min_score and ref_max_score, the mean
    returns of the random and of the expert policy (the zoo's with sampled actions, as it recorded
    the data) over ``sizes.reference_episodes`` seeded episodes, and where the environment reports
    success, the two policies' success rates (``SUCCESS_RATES``). Measured once per task and zoo,
    then read back from the sources' metadata."""
    for level in ("random", "medium", "expert"):
        sid = source_id(task, level, sizes)
        if storage.exists(sid) and source_status(task, level, sizes) is None:
            return _reference_entries(storage.read_metadata(sid), sid)
    env = _env(task)
    low = random_policy_outcome(env, task, sizes, progress, pool)
    high = evaluate(env, expert, base_seed(task, "reference", "expert", sizes.seed),
                    sizes.reference_episodes, progress, desc=f"{task} ref_max_score (expert)", pool=pool)
    scores = checked_scores(low.mean_return, high.mean_return, f"{task} reference scores",
                            f"The expert policy of the zoo ({policies.zoo_dir()}) scores no better than uniform random "
                            "actions: it cannot define normalised scores.")
    entries = {"ref_min_score": scores[0], "ref_max_score": scores[1]}
    if high.success_rate is not None:
        entries.update(zip(SUCCESS_RATES, (low.success_rate, high.success_rate)))
    return entries


def _reference_entries(metadata: dict, sid: str) -> dict[str, float]:
    """The reference entries (``reference``) recorded in a dataset's metadata, the scores checked."""
    low, high = storage.reference_scores(metadata, sid)
    return {"ref_min_score": low, "ref_max_score": high, **{key: metadata[key] for key in SUCCESS_RATES if key in metadata}}


def _common_metadata(task: str, sizes: DatasetSizes, ref: dict[str, float]) -> dict:
    # A goal-conditioned task has no D4RL counterpart: its D4RL-scale scores are ours.
    d4rl = D4RL_REF_SCORES.get(task, (ref["ref_min_score"], ref["ref_max_score"]))
    return {
        "author": {"imitate-data"},
        **ref,
        "num_episodes_average_score": sizes.reference_episodes,
        "d4rl_ref_min_score": d4rl[0], "d4rl_ref_max_score": d4rl[1],
    }


def _provenance(task: str, sizes: DatasetSizes, spaces: EnvLike, **extra) -> dict:
    layout = minari_writer.observation_layout(spaces.observation_space)
    return {"format": FORMAT, "package_version": package_version(), "software": software_versions(), "task": task,
            "env_id": env_id(task), "sizes": asdict(sizes), "zoo": _zoo_hashes(task),
            **({"observation_layout": layout} if layout is not None else {}), **extra}


def _record_source(task: str, level: str, sizes: DatasetSizes, zoo: dict[str, policies.Policy],
                   progress: bool, pool: WorkerPool | None, verb: str = "record") -> None:
    env = _env(task)
    ref = reference(task, sizes, zoo["expert"], progress, pool)
    policy = policies.load_policy(task, "random", env.action_space) if level == "random" else zoo[level]
    seed = base_seed(task, level, sizes.seed)
    sid = source_id(task, level, sizes)
    if level == "expert":
        episodes = collect(env, policy, seed, episodes=sizes.expert_source_trajectories(task),
                           min_steps=sizes.expert_split_steps, progress=progress, desc=f"{verb} {sid}", pool=pool)
    else:
        episodes = collect(env, policy, seed, steps=sizes.offline_steps_of(task), progress=progress,
                           desc=f"{verb} {sid}", pool=pool)
    spaces = _spaces(task, env)
    success = Outcome.of(episodes).success_rate  # of the episodes the environment ended
    metadata = {
        **_common_metadata(task, sizes, ref),
        "algorithm_name": _algorithm(task, level),
        "description": f"{env_id(task)}, {level} level: {sum(map(len, episodes))} transitions in "
                       f"{len(episodes)} episodes, recorded by imitate-data from its "
                       f"{'scripted policies' if goals.is_goal_task(task) else 'policy zoo'}.",
        "imitate_data": _provenance(task, sizes, spaces, kind="source", level=level, base_seed=seed,
                                    policy_sha256=policies.policy_hash(task, level),
                                    **({"success_rate": success} if success is not None else {})),
    }
    minari_writer.write_minari_dataset(sid, spaces, metadata, episodes=episodes, sources=[level] * len(episodes))


class ZooSource:
    """``source="zoo"``: the protocol of ``sources.base.Source`` over the functions above."""

    name = "zoo"
    imported = False
    compositions: dict[str, Composition] = {}
    compositions_note = ""
    build_verb = "building"

    def plan(self, comp: Composition, sizes: DatasetSizes, inputs: Inputs) -> Plan:
        if inputs.given:
            raise ValueError("files=, folder= and download= are for imported data: pass source='d4rl' or 'minari'.")
        return Plan(comp, sizes, recipe(comp, sizes))

    def recorded(self, comp: Composition, sizes: DatasetSizes) -> Plan:
        return Plan(comp, sizes, recipe(comp, sizes))  # the name and sizes fix every id

    def status(self, plan: Plan) -> list[str]:
        return status(plan.composition, plan.sizes)

    def build(self, plan: Plan, *, progress: bool = True, force: bool = False, jobs: int = 1) -> None:
        build(plan.composition, plan.sizes, progress=progress, force=force, jobs=jobs)

    def describe(self, comp: Composition) -> str:
        return comp.name

    def build_hint(self, plan: Plan) -> str:
        comp, sizes = plan.composition, plan.sizes
        damaged = [source_id(comp.task, level, sizes) for level in (comp.offline_level, "expert")
                   if storage.exists(source_id(comp.task, level, sizes))
                   and source_status(comp.task, level, sizes) is not None]
        return f"Make it ready with {self.repair(comp, sizes, plan, damaged)}, or load_dataset(..., build=True)."

    def repair(self, comp: Composition, sizes: DatasetSizes, plan: Plan | None, damaged: list[str | None]) -> str:
        if damaged:
            return (f"{rebuild_hint(comp.name, sizes)} (re-records the sources: {', '.join(map(str, damaged))} is "
                    "damaged or stale)")
        return (f"`imitate-data build {comp.name}{sizes_argument(sizes)}` (records what is missing and composes the "
                "splits and their caches again)")

    def listed(self, sizes: DatasetSizes, broken: list[str], suite: str = "locomotion") -> list[str]:
        lines = []
        for name in list_datasets(suite):
            try:
                problems = status(parse_name(name), sizes)
            except (DatasetError, ValueError) as e:
                broken.append(f"{name}: {e} (`imitate-data verify {name}{sizes_argument(sizes)}` names its repair)")
                lines.append(f"{name:32s} broken (below)")
                continue
            lines.append(f"{name:32s} {'ready' if not problems else 'not built'}")
        return lines

    def info(self, comp: Composition, metadata: dict) -> dict:
        return {"zoo": metadata["imitate_data"]["zoo"]}

    def make_env(self, comp: Composition, metadata: dict, **kwargs) -> gym.Env:
        if goals.is_goal_task(comp.task):
            return goals.make_env(comp.task, **kwargs)
        return gym.make(env_id(comp.task), **kwargs)

    def expected_env(self, plan: Plan) -> str:
        return env_id(plan.composition.task)

    def evaluation_note(self, comp: Composition, metadata: dict) -> str:
        if goals.is_goal_task(comp.task):
            return (f"Recorded by imitate-data from scripted policies in {env_id(comp.task)}, whose flat observations "
                    "(the Dict's entries side by side, observation_layout in the metadata) make_env() gives; no D4RL "
                    "data exist for it, so both scales normalise on the reference scores measured here.")
        return (f"Recorded by imitate-data in {env_id(comp.task)}, which make_env() gives; the papers used D4RL's "
                "gym v2 data, so their numbers compare only approximately.")
