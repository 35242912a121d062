"""Foreign data composed exactly like our own: what the D4RL and Minari sources share.

Every input becomes a real Minari dataset in its own namespace (``imitate-d4rl/<task>/<level>-v0``
or ``imitate-minari/...``, never the canonical ``imitate/``), written atomically with the sha256
of the files it came from; a changed input is imported again. The splits and their transition
caches are then made by ``compose.compose_splits``, as for our own data: the offline split is
the first N expert trajectories followed by all of the offline data, the expert split the first
expert transitions, d0 the first observation of every trajectory.

A subclass (``sources.d4rl``, ``sources.minari``) says where the inputs are, how to read them
(into ``Imported`` episodes, checked with the helpers below), and what their reference scores
and evaluation environment are.
"""
from __future__ import annotations

import contextlib
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from imitate_data import compose, minari_writer, storage
from imitate_data.collect import WorkerPool
from imitate_data.compose import SplitRecipe
from imitate_data.envs import check_recorded_env, make_dataset_env
from imitate_data.episode import Episode
from imitate_data.errors import DatasetError
from imitate_data.files import sha256_file
from imitate_data.registry import (D4RL_REF_SCORES, NAMESPACE, VERSION, Composition, DatasetSizes, env_id,
                                   normalise_name, registered, sizes_argument)
from imitate_data.sources.base import Inputs, Plan, checked_scores, package_version, source_problem
from imitate_data.minari_writer import EnvSpaces

FORMAT = 0  # of imported sources; another value makes them stale
NO_SEED = -1  # episode seed attribute when the source recorded none


# --- checks of what is read ------------------------------------------------------------------

def check_shape(where: str, key: str, array: np.ndarray, expected: tuple) -> None:
    """``expected`` holds ints, or None for a free axis."""
    if array.ndim != len(expected) or any(e is not None and s != e for s, e in zip(array.shape, expected)):
        want = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ("," if len(expected) == 1 else "") + ")"
        raise DatasetError(f"{where}: {key!r} has shape {array.shape}, expected {want}.")


def check_finite(where: str, key: str, array: np.ndarray) -> None:
    bad = ~np.isfinite(array.reshape(len(array), -1)).all(axis=1)
    if bad.any():
        raise DatasetError(f"{where}: {key!r} holds NaN or inf (first at row {int(np.flatnonzero(bad)[0])}); "
                           "the file is corrupt: download it again.")


def check_inside(where: str, key: str, array: np.ndarray, space: gym.Space, env_name: str) -> None:
    """Every row of ``array`` inside the Box ``space`` (what ``verify`` checks later): refused at import."""
    if not isinstance(space, gym.spaces.Box):
        return
    outside = ((array < space.low) | (array > space.high)).reshape(len(array), -1)
    if outside.any():
        row, col = (int(i[0]) for i in np.nonzero(outside))
        value = array.reshape(len(array), -1)[row, col]
        low, high = space.low.reshape(-1)[col], space.high.reshape(-1)[col]
        raise DatasetError(f"{where}: {key!r} row {row} column {col} is {value}, outside {env_name}'s {key[:-1]} "
                           f"space [{low}, {high}] ({int(outside.any(axis=1).sum())} rows are): the data does not "
                           "come from that environment, or the file is damaged.")


def as_flags(where: str, key: str, array: np.ndarray) -> np.ndarray:
    if array.dtype != bool and not np.isin(array, (0, 1)).all():
        raise DatasetError(f"{where}: {key!r} must hold booleans (or 0/1), found {np.unique(array)[:5]}.")
    return array.astype(bool)


@dataclass
class Imported:
    """Episodes read from a foreign dataset, in Minari's layout (float32, T + 1 observations)."""

    episodes: list[Episode]
    spaces: EnvSpaces
    metadata: dict  # the input's own metadata (Minari), or {} (D4RL files carry none we use)
    notes: dict  # provenance: what was dropped or converted


# --- plans: which inputs make which composition ------------------------------------------------

@dataclass(frozen=True)
class Input:
    label: str  # the file, or the Minari id
    files: tuple[Path, ...]  # what its sha256 covers


@dataclass(frozen=True)
class ImportPlan(Plan):
    namespace: str
    source_ids: dict[str, str]  # data level -> our Minari id of the imported input
    expert_level: str  # the level of the expert data ('expert' also for few-expert, 'complete' for the kitchen)
    # Data level -> input (the offline level, then the expert data's); None: the plan as recorded.
    inputs: dict[str, Input] | None

    @property
    def folder(self) -> Path:
        return storage.minari_root() / self.namespace / self.composition.task

    def tag(self, level: str) -> str:
        """The per-episode ``source`` attribute: 'expert' marks expert transitions (is_expert)."""
        return "expert" if level == self.expert_level else level


def _fingerprint(path: Path) -> dict:
    stat = path.stat()
    return {"path": str(path.resolve()), "size": stat.st_size, "mtime_ns": stat.st_mtime_ns,
            "sha256": sha256_file(path)}


def _same_files(recorded: list[dict], files: tuple[Path, ...]) -> bool:
    """Whether ``files`` hold what was imported: unchanged path, size and time, else the same sha256."""
    if len(recorded) != len(files):
        return False
    for rec, path in zip(recorded, files):
        stat = path.stat()
        if (rec["path"], rec["size"], rec["mtime_ns"]) == (str(path.resolve()), stat.st_size, stat.st_mtime_ns):
            continue
        if stat.st_size != rec["size"] or sha256_file(path) != rec["sha256"]:
            return False
    return True


class ImportedSource:
    """The ``sources.base.Source`` protocol for data imported from files; subclasses fill in the
    methods that raise ``NotImplementedError``."""

    name: str
    imported = True
    compositions: dict[str, Composition] = {}
    compositions_note = ""
    build_verb = "importing"
    inputs_hint: str  # the command-line arguments that name the inputs, for messages

    # --- what a subclass says about its inputs ---

    def inputs(self, comp: Composition, levels: tuple[str, str], inputs: Inputs) -> dict[str, Input]:
        """The input of each data level (checked to exist), from the user's ``inputs``."""
        raise NotImplementedError

    def protocol(self, comp: Composition, sizes: DatasetSizes) -> tuple[str, int, int]:
        """(the expert data's level, expert trajectories in the mixture, transitions of the expert split)."""
        return "expert", sizes.n_expert(comp.task, comp.expert_level), sizes.expert_split_steps

    def dims(self, plan: ImportPlan, level: str) -> tuple[int, int]:
        """(obs_dim, act_dim) of an input, from its header (no data read)."""
        raise NotImplementedError

    def expected_dims(self, plan: ImportPlan) -> tuple[str, tuple[int, int]] | None:
        """(environment, its (obs_dim, act_dim)) where the composition fixes them, else None."""
        return None

    def read(self, plan: ImportPlan, level: str) -> Imported:
        raise NotImplementedError

    def env_name(self, plan: ImportPlan, spaces: EnvSpaces) -> str:
        return spaces.spec.id if spaces.spec is not None else env_id(plan.composition.task)

    def note(self, plan: ImportPlan, env_name: str) -> tuple[str, bool]:
        """(evaluation note, approximate): approximate means make_env() is not the environment the
        data was recorded in."""
        raise NotImplementedError

    def reference(self, plan: ImportPlan, expert: Imported, progress: bool,
                  pool: WorkerPool | None) -> tuple[tuple[float, float], dict[str, str]]:
        """(ref_min_score, ref_max_score) and where each comes from."""
        raise NotImplementedError

    def d4rl_scores(self, comp: Composition) -> tuple[float, float]:
        """D4RL's reference scores of the task, for ``d4rl_normalize_score``."""
        return D4RL_REF_SCORES[comp.task]

    def source_name(self, comp: Composition, level: str, inp: Input) -> str:
        """The last part of our id of an imported input: its level."""
        return level

    def input_arguments(self, plan: ImportPlan | None) -> str:
        """The command-line arguments naming ``plan``'s inputs, for a printed command (the inputs
        it was given, else those its sources record); ``inputs_hint`` where neither is known."""
        return f" {self.inputs_hint}"

    # --- the protocol ---

    def namespace(self, sizes: DatasetSizes) -> str:
        """``imitate-d4rl`` / ``imitate-minari`` (plus the size suffix of a non-canonical variant)."""
        return f"{NAMESPACE}-{self.name}{sizes.namespace[len(NAMESPACE):]}"

    def _split_ids(self, comp: Composition, sizes: DatasetSizes) -> dict[str, str]:
        return {split: f"{self.namespace(sizes)}/{comp.task}/{comp.minari_name}/{split}-v{VERSION}"
                for split in ("offline", "expert")}

    def plan(self, comp: Composition, sizes: DatasetSizes, inputs: Inputs) -> ImportPlan:
        expert_level, n_expert, split_steps = self.protocol(comp, sizes)
        levels = (comp.offline_level, expert_level)
        found = self.inputs(comp, levels, inputs)
        ns = self.namespace(sizes)
        source_ids = {lvl: f"{ns}/{comp.task}/{self.source_name(comp, lvl, found[lvl])}-v{VERSION}" for lvl in levels}
        recipe = SplitRecipe(comp.name, source_ids[levels[0]], source_ids[levels[1]], n_expert, split_steps,
                             self._split_ids(comp, sizes))
        return ImportPlan(comp, sizes, recipe, ns, source_ids, expert_level, found)

    def recorded(self, comp: Composition, sizes: DatasetSizes) -> ImportPlan:
        """The plan of ``comp`` as imported earlier, read from its offline split's metadata."""
        split_ids = self._split_ids(comp, sizes)
        if not storage.exists(split_ids["offline"]):
            raise DatasetError(f"{comp.name} has not been imported from {self.name} ({split_ids['offline']} is not in "
                               f"{storage.minari_root()}): import it with `imitate-data build {comp.name} --source "
                               f"{self.name} {self.inputs_hint}{sizes_argument(sizes)}` or "
                               f"load_dataset({comp.name!r}, source={self.name!r}, ...).")
        return self._recorded_plan(comp, sizes, storage.read_metadata(split_ids["offline"])["imitate_data"], split_ids)

    def _recorded_plan(self, comp: Composition, sizes: DatasetSizes, recorded: dict,
                       split_ids: dict[str, str]) -> ImportPlan:
        try:
            recipe = recorded["recipe"]
            rec = SplitRecipe(comp.name, storage.check_dataset_id(recipe["offline_source"]),
                              storage.check_dataset_id(recipe["expert_source"]), recipe["expert_trajectories"],
                              recipe["expert_split_steps"], split_ids)
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetError(f"{split_ids['offline']}: the recipe in its metadata.json is corrupt "
                               f"({type(e).__name__}: {e}); import it again.") from None
        expert_level = self.protocol(comp, sizes)[0]
        return ImportPlan(comp, sizes, rec, self.namespace(sizes),
                          {comp.offline_level: rec.offline_source, expert_level: rec.expert_source}, expert_level, None)

    def _input_problem(self, plan: ImportPlan, level: str) -> str | None:
        inp = plan.inputs[level]

        def same_inputs(recorded: dict) -> str | None:
            if not _same_files(recorded.get("inputs", []), inp.files):
                return f"{plan.source_ids[level]} was imported from other data than {inp.label} (sha256 differs)"
            return None

        return source_problem(plan.source_ids[level], FORMAT, "is not imported", ("import format", "writes"),
                              same_inputs)

    def status(self, plan: ImportPlan) -> list[str]:
        """What stands between the inputs and a ready-to-load composition (empty: ready); a plan
        as recorded has no inputs to compare, so its sources' metadata is checked instead."""
        if plan.inputs is None:
            return compose.splits_status(plan.recipe)
        problems = [prob for level in plan.inputs if (prob := self._input_problem(plan, level)) is not None]
        return problems or compose.splits_status(plan.recipe, check_sources=False)

    def _check_same_dims(self, plan: ImportPlan) -> None:
        """The files of one composition must come from one environment: same observation and
        action sizes (checked on the headers, before any data is read)."""
        (a, dims_a), (b, dims_b) = ((plan.inputs[lvl].label, self.dims(plan, lvl)) for lvl in plan.inputs)
        for key, da, db in zip(("observations", "actions"), dims_a, dims_b):
            if da != db:
                raise DatasetError(f"{a} has {da}-dim {key!r} but {b} has {db}: the files of one composition must "
                                   f"come from the same {plan.composition.task} environment.")
        if (expected := self.expected_dims(plan)) is not None and dims_a != expected[1]:
            raise DatasetError(f"{a}: observations and actions have sizes {dims_a}, {expected[0]} has {expected[1]}.")

    def _score_metadata(self, comp: Composition, ref: tuple[float, float]) -> dict:
        d4rl = self.d4rl_scores(comp)
        return {"ref_min_score": float(ref[0]), "ref_max_score": float(ref[1]),
                "d4rl_ref_min_score": d4rl[0], "d4rl_ref_max_score": d4rl[1]}

    def build(self, plan: ImportPlan, *, progress: bool = True, force: bool = False, jobs: int = 1) -> None:
        """Import whichever input is missing or changed (``force``: every input), then compose the
        splits and caches. ``jobs`` processes measure a reference score that has to be measured."""
        if plan.inputs is None:
            raise ValueError(f"{self.describe(plan.composition)}: a plan as recorded has no inputs to import from.")
        WorkerPool.check_jobs(jobs)
        comp = plan.composition
        with storage.building(plan.folder):
            self._check_same_dims(plan)
            if force:
                for sid in [*plan.recipe.split_ids.values(), *plan.source_ids.values()]:
                    shutil.rmtree(storage.dataset_path(sid), ignore_errors=True)
            stale = [level for level in plan.inputs if self._input_problem(plan, level) is not None]
            # Room for the imported sources and the caches: about three times the inputs (an upper bound).
            storage.check_room(plan.folder, 3 * sum(path.stat().st_size for level in stale
                                                    for path in plan.inputs[level].files) + (1 << 20))
            loaded = {level: self.read(plan, level) for level in stale}
            for level, imported in loaded.items():  # what make_env would refuse later, refused as it enters
                if imported.spaces.spec is not None:
                    check_recorded_env(imported.spaces.spec, plan.inputs[level].label, self.expected_env(plan))
            expert_id = plan.source_ids[plan.expert_level]
            if plan.expert_level in loaded:
                expert = loaded[plan.expert_level]
                with WorkerPool(jobs) if jobs > 1 else contextlib.nullcontext() as pool:
                    ref, how = self.reference(plan, expert, progress, pool)
                checked_scores(ref[0], ref[1], plan.inputs[plan.expert_level].label,
                               f"(ref_min_score: {how['ref_min_score']}; ref_max_score: {how['ref_max_score']}.) "
                               "Nothing was imported.")
                note, approximate = self.note(plan, self.env_name(plan, expert.spaces))
            else:  # measured once, when the expert data was imported
                recorded = storage.read_metadata(expert_id)
                ref, how = storage.reference_scores(recorded, expert_id), recorded["imitate_data"]["reference_scores"]
                note = recorded["imitate_data"]["evaluation_note"]
                approximate = recorded["imitate_data"]["approximate_scores"]
            common = {"format": FORMAT, "package_version": package_version(), "source": self.name,
                      "task": comp.task, "sizes": asdict(plan.sizes), "evaluation_note": note,
                      "approximate_scores": approximate, "reference_scores": how}
            for level, imported in loaded.items():
                steps = sum(len(e) for e in imported.episodes)
                metadata = {
                    **self._score_metadata(comp, ref),
                    "algorithm_name": imported.metadata.get("algorithm_name") or f"D4RL {comp.task} {level} level",
                    "description": f"{plan.inputs[level].label} ({level} level) imported by imitate-data: {steps} "
                                   f"transitions in {len(imported.episodes)} episodes.",
                    "imitate_data": {**common, "kind": "source", "level": level,
                                     "env_id": self.env_name(plan, imported.spaces),
                                     "inputs": [_fingerprint(path) for path in plan.inputs[level].files],
                                     **imported.notes},
                }
                minari_writer.write_minari_dataset(plan.source_ids[level], imported.spaces, metadata,
                                             episodes=imported.episodes,
                                             sources=[plan.tag(level)] * len(imported.episodes))
            spaces = minari_writer.spaces_of(expert_id)
            inputs = {level: [f["sha256"] for f in storage.read_metadata(sid)["imitate_data"]["inputs"]]
                      for level, sid in plan.source_ids.items()}
            compose.compose_splits(
                plan.recipe, spaces,
                {**self._score_metadata(comp, ref), "algorithm_name": f"composition of {self.name} data"},
                {**common, "env_id": self.env_name(plan, spaces), "inputs": inputs}, progress,
                f"{plan.inputs[plan.expert_level].label} is too small for the protocol; for a variant with fewer "
                "expert trajectories pass sizes=DatasetSizes(expert_trajectories=..., few_expert_trajectories=...).")

    def describe(self, comp: Composition) -> str:
        return f"{comp.name} (source={self.name!r})"

    def _command(self, comp: Composition, sizes: DatasetSizes, plan: ImportPlan | None, force: bool = False) -> str:
        return (f"`imitate-data build {comp.name} --source {self.name}{self.input_arguments(plan)}"
                f"{' --force' if force else ''}{sizes_argument(sizes)}`")

    def build_hint(self, plan: ImportPlan) -> str:
        return f"Import it with {self._command(plan.composition, plan.sizes, plan)}, or load_dataset(..., build=True)."

    def repair(self, comp: Composition, sizes: DatasetSizes, plan: Plan | None, damaged: list[str | None]) -> str:
        if damaged:
            return (f"{self._command(comp, sizes, plan, force=True)} (imports the sources again: "
                    f"{', '.join(map(str, damaged)) if plan is not None else 'the record of the import'} is damaged "
                    "or stale)")
        return f"{self._command(comp, sizes, plan)} (composes the splits and their caches again)"

    def own_composition(self, name: str) -> Composition:
        """A composition name recorded in this source's data (its own names, or the registry's)."""
        base = normalise_name(name)
        return self.compositions[base] if base in self.compositions else registered(base)

    def found(self, broken: list[str]) -> list[ImportPlan]:
        """The plan of every import of this source in the Minari root, one metadata read each; an
        import whose metadata cannot be read is skipped, and why is appended to ``broken``."""
        root = storage.minari_root()
        plans = []
        for offline in sorted(root.glob(f"{NAMESPACE}-{self.name}*/*/*/offline-v{VERSION}/data/metadata.json")):
            try:
                split_id = offline.parent.parent.relative_to(root).as_posix()
                recorded = storage.read_metadata(split_id).get("imitate_data", {})
                if recorded.get("kind") == "split" and recorded.get("source") == self.name:
                    sizes = DatasetSizes(**recorded["sizes"])
                    comp = self.own_composition(recorded["composition"])
                    plans.append(self._recorded_plan(comp, sizes, recorded, self._split_ids(comp, sizes)))
            except (DatasetError, ValueError, KeyError, TypeError) as e:
                broken.append(f"{offline}: {e}")
        return plans

    def listed(self, sizes: DatasetSizes, broken: list[str], suite: str = "locomotion") -> list[str]:
        lines = []
        for plan in self.found(broken):
            try:
                ready = not self.status(plan)
            except (DatasetError, ValueError) as e:
                name = plan.composition.name
                broken.append(f"{name} --source {self.name}: {e} (`imitate-data verify {name} --source {self.name}"
                              f"{sizes_argument(plan.sizes)}` names its repair)")
                ready = None
            state = "ready" if ready else "incomplete" if ready is not None else "broken (below)"
            lines.append(f"{plan.composition.name:32s} {state}  --source {self.name}  ({plan.namespace})")
        return lines

    def info(self, comp: Composition, metadata: dict) -> dict:
        return {"inputs": metadata["imitate_data"]["inputs"], "evaluation_note": self.evaluation_note(comp, metadata)}

    def make_env(self, comp: Composition, metadata: dict, **kwargs) -> gym.Env:
        return make_dataset_env(metadata, **kwargs)

    def expected_env(self, plan: Plan) -> str:
        fixed = self.expected_dims(plan)  # the robotics tasks name their environment there
        return fixed[0] if fixed is not None else env_id(plan.composition.task)

    def evaluation_note(self, comp: Composition, metadata: dict) -> str:
        return metadata["imitate_data"]["evaluation_note"]
