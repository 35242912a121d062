"""Tasks, levels and the composition names users type.

Our names contain ``+`` (``hopper-random+expert``), which Minari forbids in dataset ids, so
every composition also has a Minari id in which ``+`` becomes ``-``.
"""
from __future__ import annotations

import difflib
import numbers
from dataclasses import asdict, dataclass

NAMESPACE = "imitate"
VERSION = 0
# The time limit of every task's v5 environment: what an expert episode takes at most (disk
# estimates) and the buffers of a rollout in an environment that declares none.
MAX_EPISODE_STEPS = 1000

# Gymnasium MuJoCo v5 environments, default kwargs (Ant keeps its 105-dim observation).
TASKS: dict[str, str] = {
    "hopper": "Hopper-v5",
    "halfcheetah": "HalfCheetah-v5",
    "walker2d": "Walker2d-v5",
    "ant": "Ant-v5",
}

# D4RL's reference scores (random, expert), shared by all levels of a task.
D4RL_REF_SCORES: dict[str, tuple[float, float]] = {
    "hopper": (-20.272305, 3234.3),
    "halfcheetah": (-280.178953, 12135.0),
    "walker2d": (1.629008, 4592.3),
    "ant": (-325.6, 3879.7),
}

# Goal-conditioned tasks of gymnasium-robotics, recorded from scripted experts (``experts``), with
# Dict observations kept in the data and a flat state for learners (``goals``).
GOAL_TASKS: dict[str, str] = {
    "pointmaze-umaze": "PointMaze_UMaze-v3",
    "pointmaze-medium": "PointMaze_Medium-v3",
    "pointmaze-large": "PointMaze_Large-v3",
    "fetch-reach": "FetchReach-v4",
    "fetch-push": "FetchPush-v4",
}
# The groups ``list_datasets`` names; "locomotion" (the papers' Table 1) is what callers get by default.
SUITES: dict[str, dict[str, str]] = {"locomotion": TASKS, "goal-conditioned": GOAL_TASKS}

LEVELS = ("random", "medium", "expert")


def unknown_task_error(task: str) -> ValueError:
    known = [*TASKS, *GOAL_TASKS]
    close = difflib.get_close_matches(task, known, n=3, cutoff=0.4)
    hint = f" Did you mean {', '.join(close)}?" if close else ""
    return ValueError(f"Unknown task {task!r}; known tasks: {', '.join(known)}.{hint}")


def env_id(task: str) -> str:
    try:
        return TASKS[task] if task in TASKS else GOAL_TASKS[task]
    except KeyError:
        raise unknown_task_error(task) from None


# Expert trajectories in the `+expert` mixtures: 200, but 100 for walker2d (SMODICE protocol); 200
# for the goal-conditioned tasks too (their episodes are 50 to 800 steps long, not 1000).
PROTOCOL_EXPERT_TRAJECTORIES = {"hopper": 200, "halfcheetah": 200, "walker2d": 100, "ant": 200,
                                **{task: 200 for task in GOAL_TASKS}}
# Transitions of each `random` and `medium` source of a goal-conditioned task, so that a build of one
# task stays within a few minutes of one core (Fetch steps about 1.5k times a second here, PointMaze
# about 15k; locomotion keeps the protocol's 1M).
PROTOCOL_OFFLINE_STEPS = {"pointmaze-umaze": 500_000, "pointmaze-medium": 500_000, "pointmaze-large": 500_000,
                          "fetch-reach": 100_000, "fetch-push": 100_000}


class InputTypeError(TypeError, ValueError):
    """An argument of the wrong type (also a ValueError, so that the command lines report it as bad input)."""


# (low, high) of each DatasetSizes field: high keeps a build within what a machine holds
# (offline_steps=10M of Ant is about 9 GB on disk) and the seed within numpy's 32-bit seeds.
SIZE_BOUNDS: dict[str, tuple[int, int]] = {
    "offline_steps": (1, 10_000_000),
    "expert_trajectories": (1, 100_000),
    "few_expert_trajectories": (1, 100_000),
    "expert_split_steps": (1, 10_000_000),
    "reference_episodes": (1, 100_000),
    "seed": (0, 2**31 - 1),
}


@dataclass(frozen=True)
class DatasetSizes:
    """How much data each dataset holds. The defaults are the paper's protocol (canonical);
    any other value gives the datasets their own Minari namespace (see ``namespace``), so a
    small test build can never be loaded under a canonical name."""

    offline_steps: int = 1_000_000  # transitions in each `random` and `medium` source (see offline_steps_of)
    expert_trajectories: int | None = None  # None: the protocol's 200 (walker2d: 100)
    few_expert_trajectories: int = 30
    expert_split_steps: int = 1000
    reference_episodes: int = 100  # episodes averaged for ref_min_score / ref_max_score
    seed: int = 0

    def __post_init__(self):
        # Every field becomes part of a Minari namespace (a folder name) and sizes what is
        # recorded: integers only (no bool, float, NaN or string), inside bounds that a build can meet.
        for field, (low, high) in SIZE_BOUNDS.items():
            value = getattr(self, field)
            if field == "expert_trajectories" and value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, numbers.Integral):
                raise InputTypeError(f"DatasetSizes.{field} must be an integer, got {value!r} "
                                     f"({type(value).__name__}).")
            if not low <= value <= high:
                raise ValueError(f"DatasetSizes.{field} must be in [{low}, {high}], got {value}.")
            object.__setattr__(self, field, int(value))  # numpy integers become ints (names, JSON)

    @classmethod
    def parse(cls, text: str | None) -> DatasetSizes:
        """``offline_steps=5000,expert_trajectories=3`` -> a variant (None or "": canonical)."""
        if not text:
            return cls()
        fields = {}
        for item in text.split(","):
            key, _, value = item.partition("=")
            key = key.strip()
            if key not in cls.__dataclass_fields__ or not value.strip().isdigit():
                raise ValueError(f"--sizes: bad item {item!r}; use KEY=INT with KEY in "
                                 f"{', '.join(cls.__dataclass_fields__)}")
            if key in fields:  # which of two values was meant cannot be known
                raise ValueError(f"--sizes: {key} is given twice ({fields[key]} and {int(value)}); give each key once.")
            fields[key] = int(value)
        return cls(**fields)

    def offline_steps_of(self, task: str) -> int:
        """Transitions in each `random` and `medium` source of ``task``: ``offline_steps``, except
        that a goal-conditioned task reads the default (the locomotion protocol's 1M) as its own
        protocol's size (``PROTOCOL_OFFLINE_STEPS``)."""
        if self.offline_steps == DatasetSizes.offline_steps:
            return PROTOCOL_OFFLINE_STEPS.get(task, self.offline_steps)
        return self.offline_steps

    def n_expert(self, task: str, level: str) -> int:
        """Expert trajectories mixed into the offline split for ``level`` (expert or few-expert)."""
        if level == "few-expert":
            return self.few_expert_trajectories
        return self.expert_trajectories or PROTOCOL_EXPERT_TRAJECTORIES[task]

    def expert_source_trajectories(self, task: str) -> int:
        return max(self.n_expert(task, "expert"), self.n_expert(task, "few-expert"))

    @property
    def is_canonical(self) -> bool:
        return self == DatasetSizes()

    @property
    def namespace(self) -> str:
        if self.is_canonical:
            return NAMESPACE
        expert = "p" if self.expert_trajectories is None else str(self.expert_trajectories)
        return (f"{NAMESPACE}-o{self.offline_steps}-e{expert}-f{self.few_expert_trajectories}"
                f"-x{self.expert_split_steps}-r{self.reference_episodes}-s{self.seed}")


def sizes_argument(sizes: DatasetSizes) -> str:
    """`` --sizes k=v,...`` for a non-canonical variant, else '': what every printed command adds
    to name the variant it repairs."""
    if sizes.is_canonical:
        return ""
    return " --sizes " + ",".join(f"{k}={v}" for k, v in asdict(sizes).items() if v is not None)


@dataclass(frozen=True)
class Composition:
    """A benchmark dataset: an offline mixture (all of ``offline_level`` + the first expert
    trajectories) and an expert split (the first ``expert_split_steps`` expert transitions)."""

    task: str
    offline_level: str  # random | medium
    expert_level: str  # expert | few-expert

    @property
    def name(self) -> str:
        return f"{self.task}-{self.offline_level}+{self.expert_level}"

    @property
    def minari_name(self) -> str:
        return f"{self.offline_level}-{self.expert_level}"  # '+' is illegal in Minari ids

    def split_id(self, split: str, sizes: DatasetSizes) -> str:
        return f"{sizes.namespace}/{self.task}/{self.minari_name}/{split}-v{VERSION}"

    def source_ids(self, sizes: DatasetSizes) -> dict[str, str]:
        return {level: source_id(self.task, level, sizes) for level in (self.offline_level, "expert")}

    def expert_split_origin(self, sizes: DatasetSizes) -> str:
        """Where the expert split comes from: the first ``expert_split_steps`` transitions of the
        task's expert source (``imitate/hopper/expert-v0[:1000]``), which every composition of a
        task shares, with the task's environment and reference scores. A learner that reads the
        expert split only sees the same data on each of them."""
        return f"{self.source_ids(sizes)['expert']}[:{sizes.expert_split_steps}]"


def source_id(task: str, level: str, sizes: DatasetSizes) -> str:
    return f"{sizes.namespace}/{task}/{level}-v{VERSION}"


COMPOSITIONS: dict[str, Composition] = {
    c.name: c
    for tasks in SUITES.values() for task in tasks
    for c in (Composition(task, "random", "expert"), Composition(task, "medium", "expert"),
              Composition(task, "random", "few-expert"))
}


def list_datasets(suite: str = "locomotion") -> list[str]:
    """The names ``load_dataset`` accepts (each also with a ``-v0`` suffix) in ``suite``:
    "locomotion" (the 12 of the papers' Table 1, the default, which sweeps and tables read as
    "all"), "goal-conditioned" (PointMaze and Fetch) or "all" (both)."""
    if suite != "all" and suite not in SUITES:
        raise ValueError(f"suite={suite!r}: the suites are {', '.join(map(repr, SUITES))} and 'all'.")
    tasks = [task for name, group in SUITES.items() if suite in ("all", name) for task in group]
    return [name for name, c in COMPOSITIONS.items() if c.task in tasks]


def normalise_name(name: object) -> str:
    """A dataset name as given, checked and normalised where it comes in (``sources.composition``):
    a string, stripped, its ``-v0`` suffix removed; another version is refused."""
    if not isinstance(name, str):
        raise InputTypeError(f"The dataset name must be a string such as 'hopper-random+expert', not "
                             f"{type(name).__name__} ({name!r}). All datasets: imitate-data list.")
    base = name.strip()
    suffix = f"-v{VERSION}"
    if base.endswith(suffix):
        return base[: -len(suffix)]
    if base.rsplit("-v", 1)[-1].isdigit():
        raise ValueError(f"{name!r}: version {base.rsplit('-v', 1)[-1]} does not exist; "
                         f"this is imitate-data dataset version {VERSION} ({base.rsplit('-v', 1)[0]}-v{VERSION}).")
    return base


def registered(base: str) -> Composition:
    """The registry's composition of a normalised name (``normalise_name``); an unknown one is
    refused with the close matches."""
    if base in COMPOSITIONS:
        return COMPOSITIONS[base]
    close = difflib.get_close_matches(base, COMPOSITIONS, n=3, cutoff=0.5)
    hint = f" Close matches: {', '.join(close)}." if close else ""
    raise ValueError(f"Unknown dataset {base!r}.{hint} All datasets: imitate-data list "
                     f"(or imitate_data.list_datasets()).")


def parse_name(name: str) -> Composition:
    """``hopper-random+expert`` or ``hopper-random+expert-v0`` -> its Composition."""
    return registered(normalise_name(name))
