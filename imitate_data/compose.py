"""Builders: policies -> source datasets -> the splits of each composition -> caches.

Sources (``imitate/<task>/{random,medium,expert}-v0``) are recorded from the zoo and are the
authority. Splits (``imitate/<task>/<offline>-<expert>/{offline,expert}-v0``) and their
transition caches are derived from the sources: when a source changes they are rebuilt.
Everything for one task is built under one file lock. ``compose_splits`` makes the splits of
any two sources, which is how imported data (``importers``) is composed too.
"""
from __future__ import annotations

import contextlib
import shutil
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

import gymnasium as gym
from gymnasium.envs.registration import EnvSpec

from imitate_data import policies, storage
from imitate_data.collect import Episode, WorkerPool, base_seed, collect, mean_return
from imitate_data.registry import (D4RL_REF_SCORES, MAX_EPISODE_STEPS, Composition, DatasetSizes, env_id,
                                   parse_name, source_id)
from imitate_data.storage import DatasetError, EpisodeLink

FORMAT = 0
LEVEL_ALGORITHMS = {
    "random": "uniform random actions (D4RL's random-level generator)",
    "medium": "SAC actor stopped at about 1/3 of the expert's return (imitate-data zoo), sampled actions",
    "expert": "SAC actor, best evaluation (imitate-data zoo), sampled actions",
}


class EnvLike(Protocol):
    """What writing a Minari dataset needs of an environment: a ``gym.Env``, or the spaces and
    spec of one that cannot be made here (``importers.EnvSpaces``)."""

    observation_space: gym.Space
    action_space: gym.Space
    spec: EnvSpec | None


def package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("imitate-data")
    except PackageNotFoundError:
        return "0+unknown"


def task_folder(task: str, sizes: DatasetSizes) -> Path:
    return storage.minari_root() / sizes.namespace / task


def sizes_argument(sizes: DatasetSizes) -> str:
    """`` --sizes k=v,...`` for a non-canonical variant, else ''."""
    if sizes.is_canonical:
        return ""
    return " --sizes " + ",".join(f"{k}={v}" for k, v in asdict(sizes).items() if v is not None)


def rebuild_hint(name: str, sizes: DatasetSizes) -> str:
    return f"`imitate-data build {name} --force{sizes_argument(sizes)}`"


def _zoo_hashes(task: str) -> dict[str, str | None]:
    return {level: policies.policy_hash(task, level) for level in ("medium", "expert")}


def _source_is_current(task: str, level: str, sizes: DatasetSizes) -> str | None:
    """None if the source exists and was recorded by the shipped zoo, else why not."""
    sid = source_id(task, level, sizes)
    if not storage.exists(sid):
        return f"{sid} is not built"
    meta = storage.read_metadata(sid)
    recorded = meta.get("imitate_data", {})
    if recorded.get("format") != FORMAT:
        return f"{sid} has format {recorded.get('format')}, this package reads format {FORMAT}"
    if (problem := metadata_problem(sid, meta)) is not None:
        return problem
    shipped = _zoo_hashes(task)
    for used in ("expert", level) if level != "random" else ("expert",):
        if shipped[used] is not None and recorded.get("zoo", {}).get(used) != shipped[used]:
            return f"{sid} was recorded by another {used} policy than the shipped zoo's"
    return None


def status(comp: Composition, sizes: DatasetSizes) -> list[str]:
    """What stands between ``comp`` and a ready-to-load dataset (empty: ready)."""
    problems = [p for level in (comp.offline_level, "expert")
                if (p := _source_is_current(comp.task, level, sizes)) is not None]
    if problems:  # a split copied without its sources: say so, not only that a source is not built
        problems += [storage.missing_sources_message(sid, missing) for sid in recipe(comp, sizes).split_ids.values()
                     if storage.exists(sid) and (missing := storage.missing_sources(sid))]
    return problems or splits_status(recipe(comp, sizes), check_sources=False)


@dataclass(frozen=True)
class SplitRecipe:
    """Which source episodes make the two splits of a composition: the offline split is the
    first ``expert_trajectories`` episodes of the expert source followed by all of the offline
    source (SMODICE's order); the expert split is the first ``expert_split_steps`` expert
    transitions. Any two Minari sources will do: ours, or imported ones (see importers)."""

    name: str  # the composition's name, for descriptions and errors
    offline_source: str  # Minari ids
    expert_source: str
    expert_trajectories: int
    expert_split_steps: int
    split_ids: dict[str, str]  # "offline" / "expert" -> Minari id of the split

    def as_dict(self) -> dict:
        return {"offline_source": self.offline_source, "expert_source": self.expert_source,
                "expert_trajectories": self.expert_trajectories, "expert_split_steps": self.expert_split_steps,
                "order": "first expert trajectories, then all of the offline source (as SMODICE)"}


def recipe(comp: Composition, sizes: DatasetSizes) -> SplitRecipe:
    """The recipe of one of our own compositions (sources recorded from the zoo)."""
    ids = comp.source_ids(sizes)
    return SplitRecipe(comp.name, ids[comp.offline_level], ids["expert"], sizes.n_expert(comp.task, comp.expert_level),
                       sizes.expert_split_steps, {split: comp.split_id(split, sizes) for split in ("offline", "expert")})


def metadata_problem(sid: str, meta: dict) -> str | None:
    """Why ``meta`` (of dataset ``sid``) must not be used: edited or damaged (``metadata_sha256``),
    or reference scores that are missing, not finite, or max <= min. None: fine."""
    if (problem := storage.metadata_problem(sid, meta)) is not None:
        return problem
    try:
        storage.reference_scores(meta, sid)
    except DatasetError as e:
        return str(e)
    return None


def split_problem(sid: str, sources: dict[str, str], expert_source: str, expert_scores: tuple[float, float],
                  files: bool = False) -> str | None:
    """Why split ``sid`` must be composed again (it is derived data), or None. Its reference
    scores are those of its expert source (zoo sources of a task share theirs). ``files``: also
    open its HDF5 file (a build does; a load reads only the verified cache)."""
    if not storage.exists(sid):
        return f"{sid} is not built"
    try:
        meta = storage.read_metadata(sid)
    except DatasetError as e:
        return str(e)
    if meta.get("imitate_data", {}).get("sources") != sources:
        return f"{sid} was composed from other source data"
    if (problem := metadata_problem(sid, meta)) is not None:
        return problem
    if storage.reference_scores(meta, sid) != expert_scores:
        return f"{sid}: its reference scores differ from those of its source {expert_source} (metadata was edited)"
    if files and (problem := storage.structure_problem(sid, meta)) is not None:
        return problem
    return None


def _sources(rec: SplitRecipe, check: bool) -> tuple[dict[str, str], tuple[float, float], list[str]]:
    """(content checksums of the sources, the expert source's reference scores, problems of the
    sources' metadata if ``check``)."""
    metas = {sid: storage.read_metadata(sid) for sid in (rec.offline_source, rec.expert_source)}
    problems = [p for sid, meta in metas.items() if check and (p := metadata_problem(sid, meta)) is not None]
    scores = (0.0, 0.0) if problems else storage.reference_scores(metas[rec.expert_source], rec.expert_source)
    return {sid: meta["content_sha256"] for sid, meta in metas.items()}, scores, problems


def splits_status(rec: SplitRecipe, check_sources: bool = True) -> list[str]:
    """What stands between existing sources and ready splits with their caches (empty: ready).
    ``check_sources=False``: the sources' metadata was checked already (``status``)."""
    sources, scores, problems = _sources(rec, check_sources)
    if problems:
        return problems
    for sid in rec.split_ids.values():
        if (problem := split_problem(sid, sources, rec.expert_source, scores)) is not None:
            problems.append(problem)
        elif (cache := storage.cache_status(sid)) is not None:
            problems.append(f"{sid} transition cache: {cache}")
    return problems


def build(name: str, sizes: DatasetSizes = DatasetSizes(), *, progress: bool = True,
          force: bool = False, jobs: int = 1) -> Composition:
    """Build what ``name`` needs that is missing or stale; ``force`` re-records its sources.
    ``jobs`` > 1: record in that many processes (the same bytes; see ``collect.collect``)."""
    WorkerPool.check_jobs(jobs)
    comp = parse_name(name)
    folder = task_folder(comp.task, sizes)
    with storage.building(folder):  # also clears the caches' .tmp-transitions-* of every split of the task
        needed = ["expert"] + (["medium"] if comp.offline_level == "medium" else [])
        zoo = {level: policies.load_policy(comp.task, level) for level in needed}  # fails at once
        if force:
            for sid in [comp.split_id(s, sizes) for s in ("offline", "expert")] + list(comp.source_ids(sizes).values()):
                shutil.rmtree(storage.dataset_path(sid), ignore_errors=True)
        if status(comp, sizes):  # something to write: is there room for it? (before hours of recording)
            storage.check_room(folder, bytes_needed(comp, sizes))
        missing = []
        for level in (comp.offline_level, "expert"):
            problem = _source_is_current(comp.task, level, sizes)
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
        _compose(comp, sizes, progress)
    return comp


def bytes_needed(comp: Composition, sizes: DatasetSizes) -> int:
    """About the disk a build of ``comp`` still needs (an upper bound: expert episodes counted at
    their time limit): sources not yet recorded, then both splits' transition caches."""
    env = gym.make(env_id(comp.task))
    obs, act = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    source_row, cache_row = (obs + act + 1) * 4 + 2, (2 * obs + act + 1) * 4 + 3  # float32 fields, bool flags
    expert_steps = sizes.expert_source_trajectories(comp.task) * MAX_EPISODE_STEPS
    need = sum(steps * source_row for level, steps in ((comp.offline_level, sizes.offline_steps), ("expert", expert_steps))
               if not storage.exists(source_id(comp.task, level, sizes)))
    mixture = sizes.offline_steps + sizes.n_expert(comp.task, comp.expert_level) * MAX_EPISODE_STEPS
    need += mixture * cache_row + sizes.expert_split_steps * (source_row + cache_row)
    return int(need * 1.1) + (1 << 20)


def reference_scores(task: str, sizes: DatasetSizes, expert: policies.Policy,
                     progress: bool, pool: WorkerPool | None = None) -> tuple[float, float]:
    """(ref_min_score, ref_max_score): mean returns of the random and of the expert policy
    (sampled actions, as it recorded the data) over ``sizes.reference_episodes`` seeded
    episodes. Measured once per task and zoo, then read back from the sources' metadata."""
    for level in ("random", "medium", "expert"):
        sid = source_id(task, level, sizes)
        if storage.exists(sid) and _source_is_current(task, level, sizes) is None:
            return storage.reference_scores(storage.read_metadata(sid), sid)
    env = gym.make(env_id(task))
    random_policy = policies.load_policy(task, "random", env.action_space)
    low = mean_return(env, random_policy, base_seed(task, "reference", "random", sizes.seed),
                      sizes.reference_episodes, progress, desc=f"{task} ref_min_score (random)", pool=pool)
    high = mean_return(env, expert, base_seed(task, "reference", "expert", sizes.seed),
                       sizes.reference_episodes, progress, desc=f"{task} ref_max_score (expert)", pool=pool)
    return storage.reference_scores({"ref_min_score": low, "ref_max_score": high}, f"{task} reference scores",
                                    fix=f"The expert policy of the zoo ({policies.zoo_dir()}) scores no better than "
                                        "uniform random actions: it cannot define normalised scores.")


def _common_metadata(task: str, sizes: DatasetSizes, ref: tuple[float, float]) -> dict:
    return {
        "author": {"imitate-data"},
        "ref_min_score": ref[0], "ref_max_score": ref[1],
        "num_episodes_average_score": sizes.reference_episodes,
        "d4rl_ref_min_score": D4RL_REF_SCORES[task][0], "d4rl_ref_max_score": D4RL_REF_SCORES[task][1],
    }


def _provenance(task: str, sizes: DatasetSizes, **extra) -> dict:
    return {"format": FORMAT, "package_version": package_version(), "task": task, "env_id": env_id(task),
            "sizes": asdict(sizes), "zoo": _zoo_hashes(task), **extra}


def _record_source(task: str, level: str, sizes: DatasetSizes, zoo: dict[str, policies.Policy],
                   progress: bool, pool: WorkerPool | None, verb: str = "record") -> None:
    env = gym.make(env_id(task))
    ref = reference_scores(task, sizes, zoo["expert"], progress, pool)
    policy = policies.load_policy(task, "random", env.action_space) if level == "random" else zoo[level]
    seed = base_seed(task, level, sizes.seed)
    sid = source_id(task, level, sizes)
    if level == "expert":
        episodes = collect(env, policy, seed, episodes=sizes.expert_source_trajectories(task),
                           min_steps=sizes.expert_split_steps, progress=progress, desc=f"{verb} {sid}", pool=pool)
    else:
        episodes = collect(env, policy, seed, steps=sizes.offline_steps, progress=progress,
                           desc=f"{verb} {sid}", pool=pool)
    metadata = {
        **_common_metadata(task, sizes, ref),
        "algorithm_name": LEVEL_ALGORITHMS[level],
        "description": f"{env_id(task)}, {level} level: {sum(map(len, episodes))} transitions in "
                       f"{len(episodes)} episodes, recorded by imitate-data from its policy zoo.",
        "imitate_data": _provenance(task, sizes, kind="source", level=level, base_seed=seed,
                                    policy_sha256=policies.policy_hash(task, level)),
    }
    storage.write_minari_dataset(sid, env, metadata, episodes=episodes, sources=[level] * len(episodes))


def _expert_split_episodes(expert_id: str, steps: int) -> list[Episode]:
    """The first ``steps`` expert transitions, as whole episodes with the last one cut."""
    out, total = [], 0
    with storage.open_hdf5(expert_id) as f:
        for i in range(len(f)):
            group = f[f"episode_{i}"]
            data = storage.read_episode(group)
            take = min(len(data["rewards"]), steps - total)
            truncations = data["truncations"][:take].copy()
            if take < len(data["rewards"]):
                truncations[-1] = True  # cut here by the split's size
            out.append(Episode(data["observations"][: take + 1], data["actions"][:take], data["rewards"][:take],
                               data["terminations"][:take], truncations, int(group.attrs["seed"])))
            total += take
            if total == steps:
                return out
    raise DatasetError(f"{expert_id} holds {total} transitions, fewer than the {steps} of the expert split.")


def _compose(comp: Composition, sizes: DatasetSizes, progress: bool) -> None:
    rec = recipe(comp, sizes)
    ref = storage.reference_scores(storage.read_metadata(rec.offline_source), rec.offline_source)
    compose_splits(rec, gym.make(env_id(comp.task)), {**_common_metadata(comp.task, sizes, ref),
                                                      "algorithm_name": "composition of imitate-data sources"},
                   _provenance(comp.task, sizes), progress, f"Rebuild with {rebuild_hint(comp.name, sizes)}.")


def compose_splits(rec: SplitRecipe, env: EnvLike, metadata: dict, provenance: dict, progress: bool,
                   fix: str) -> None:
    """Write whichever split of ``rec`` is missing or was composed from other source data, then
    its transition cache. ``env`` gives the spaces and spec; ``metadata`` and ``provenance``
    (the ``imitate_data`` dict) are shared by both splits; ``fix`` tells the user what to do
    when the sources are too small."""
    sources, scores, _ = _sources(rec, check=False)
    for split, sid in rec.split_ids.items():
        # The expert split holds its own (few) episodes: checked in full, the offline split's are the sources'.
        if (split_problem(sid, sources, rec.expert_source, scores, files=True) is not None
                or (split == "expert" and storage.own_episodes_problem(sid) is not None)):
            shutil.rmtree(storage.dataset_path(sid), ignore_errors=True)
            split_metadata = {**metadata, "imitate_data": {**provenance, "kind": "split", "composition": rec.name,
                                                           "split": split, "recipe": rec.as_dict(), "sources": sources}}
            if split == "offline":
                _write_offline_split(rec, sid, env, split_metadata, fix)
            else:
                episodes = _expert_split_episodes(rec.expert_source, rec.expert_split_steps)
                split_metadata["description"] = (f"{rec.name}: the first {rec.expert_split_steps} transitions of "
                                                 f"{rec.expert_source} (also inside the offline split, as in the references).")
                storage.write_minari_dataset(sid, env, split_metadata, episodes=episodes,
                                             sources=["expert"] * len(episodes))
        if storage.cache_status(sid) is not None:
            storage.write_cache(sid, storage.flatten(sid, progress=progress))


def _write_offline_split(rec: SplitRecipe, sid: str, env: EnvLike, metadata: dict, fix: str) -> None:
    n_expert = rec.expert_trajectories
    expert_attrs = storage.episode_attrs(rec.expert_source)[:n_expert]
    if len(expert_attrs) < n_expert:
        raise DatasetError(f"{rec.expert_source} holds {len(expert_attrs)} trajectories; {rec.name} needs {n_expert}. {fix}")
    mixed_steps = sum(int(a["total_steps"]) for a in expert_attrs)
    if mixed_steps < rec.expert_split_steps:
        raise DatasetError(
            f"{rec.name}: its {n_expert} expert trajectories hold {mixed_steps} transitions, fewer than the "
            f"{rec.expert_split_steps} of the expert split, which must lie inside the mixture; use fewer "
            "expert_split_steps or more expert trajectories.")
    links = [EpisodeLink(rec.expert_source, i, int(a["total_steps"]), a["sha256"]) for i, a in enumerate(expert_attrs)]
    links += [EpisodeLink(rec.offline_source, i, int(a["total_steps"]), a["sha256"])
              for i, a in enumerate(storage.episode_attrs(rec.offline_source))]
    metadata["description"] = (f"{rec.name}: the first {n_expert} trajectories of {rec.expert_source} and "
                               f"all of {rec.offline_source} (episodes are links to those datasets).")
    storage.write_minari_dataset(sid, env, metadata, links=links)
