"""Splits from sources: which source episodes make a composition's offline and expert splits
(``SplitRecipe``), and the split datasets and transition caches that follow from it.

The sources are the authority; splits and caches are derived from them and composed again
whenever a source changes. Any two Minari sources will do, whoever wrote them: ``sources.zoo``
records ours from the policy zoo, ``sources.d4rl`` and ``sources.minari`` import foreign data,
and all three hand their sources to ``compose_splits``.
"""
from __future__ import annotations

import shutil
from dataclasses import dataclass

from gymnasium.envs.registration import EnvSpec

from imitate_data import minari_writer, storage, transition_cache
from imitate_data.envs import spec_from_json
from imitate_data.episode import Episode
from imitate_data.errors import DatasetError
from imitate_data.minari_writer import EnvLike, EpisodeLink


@dataclass(frozen=True)
class SplitRecipe:
    """Which source episodes make the two splits of a composition: the offline split is the
    first ``expert_trajectories`` episodes of the expert source followed by all of the offline
    source (SMODICE's order); the expert split is the first ``expert_split_steps`` expert
    transitions."""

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
    scores and environment are those of its expert source (zoo sources of a task share theirs). ``files``: also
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
    if _recorded_env(meta, sid) != _recorded_env(storage.read_metadata(expert_source), expert_source):
        return f"{sid}: its environment differs from that of its source {expert_source} (metadata was edited)"
    if files and (problem := storage.structure_problem(sid, meta)) is not None:
        return problem
    return None


def _recorded_env(meta: dict, sid: str) -> EnvSpec | None:
    """The environment spec ``meta`` records, parsed (specs written by other Minari releases compare
    equal where they mean the same), or None."""
    return spec_from_json(meta["env_spec"], sid) if "env_spec" in meta else None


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
        elif (cache := transition_cache.cache_status(sid)) is not None:
            problems.append(f"{sid} transition cache: {cache}")
    return problems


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
            whole = take == len(data["rewards"])  # a cut episode has no outcome
            out.append(Episode(data["observations"][: take + 1], data["actions"][:take], data["rewards"][:take],
                               data["terminations"][:take], truncations, int(group.attrs["seed"]),
                               storage.recorded_success(group.attrs) if whole else None))
            total += take
            if total == steps:
                return out
    raise DatasetError(f"{expert_id} holds {total} transitions, fewer than the {steps} of the expert split.")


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
                minari_writer.write_minari_dataset(sid, env, split_metadata, episodes=episodes,
                                             sources=["expert"] * len(episodes))
        if transition_cache.cache_status(sid) is not None:
            transition_cache.write_cache(sid, transition_cache.flatten(sid, progress=progress))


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
    minari_writer.write_minari_dataset(sid, env, metadata, links=links)
