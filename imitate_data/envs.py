"""Environments of datasets, made only from what Gymnasium has registered: data never runs code.

A dataset's metadata records the environment it came from as a Gymnasium ``EnvSpec``, whose
``entry_point`` (and each wrapper's) names a Python callable. Making that spec with
``gym.make(spec)`` would import and call whatever a file names. Here the recorded spec is only
a request: its ``id`` must be registered by Gymnasium's MuJoCo tasks or gymnasium-robotics
(the code that runs is the registry's, never the file's), its kwargs must be arguments the
task's constructor takes, with plain JSON values of the type of the default (none may name a
file), its wrappers must be the observation filters the imports add (sources.minari), and
``max_episode_steps`` must be a sane integer. Anything else is refused with the id and the
reason (``EnvironmentRefused``).
"""
from __future__ import annotations

import inspect
import math
import types
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec, WrapperSpec

KITCHEN_ENV = "FrankaKitchen-v1"
ROBOTICS_PACKAGE = "gymnasium_robotics.envs."
# Packages whose registered environments datasets may name (entry points of the *registry*).
ALLOWED_PACKAGES = ("gymnasium.envs.mujoco.", ROBOTICS_PACKAGE)
# Wrappers a recorded spec may carry (read_minari adds these to pick the state of a Dict observation).
ALLOWED_WRAPPERS = {
    "FilterObservation": ("gymnasium.wrappers.transform_observation:FilterObservation", {"filter_keys"}),
    "FlattenObservation": ("gymnasium.wrappers.transform_observation:FlattenObservation", set()),
}
# Constructor arguments that name files or take objects: never taken from data (unless equal to the default).
FORBIDDEN_KWARGS = ("xml_file", "model_path", "fullpath", "observation_space")
MAX_RECORDED_TIME_LIMIT = 1_000_000  # the largest max_episode_steps a recorded spec may ask for
# The info entries in which goal-conditioned environments report success: Fetch's, then the mazes'.
SUCCESS_KEYS = ("is_success", "success")


class EnvironmentUnavailable(RuntimeError):
    """The environment of a dataset cannot be made here (the data itself still loads)."""


class EnvironmentRefused(EnvironmentUnavailable):
    """A dataset asks for an environment this package will not make (not a registered task, or
    arguments the task does not take): data never decides which code runs."""


def _refuse(env_id: object, reason: str) -> EnvironmentRefused:
    return EnvironmentRefused(f"Refusing to make environment {env_id!r} recorded in the data: {reason}. Environments "
                              "are made only from Gymnasium's registered MuJoCo and gymnasium-robotics ids, with the "
                              "arguments those tasks take.")


def _ensure_registered(env_id: str) -> None:
    if env_id in gym.registry:
        return
    try:
        import gymnasium_robotics  # registers the robotics environments
    except ModuleNotFoundError as e:
        raise EnvironmentUnavailable(
            f"{env_id} is not a registered Gymnasium environment here; if it is a robotics one it needs the module "
            f"{e.name!r}, which is not installed: the robotics environments come with pip install "
            "'imitate-data[robotics]'.") from e
    gym.register_envs(gymnasium_robotics)


def registered_spec(env_id: object) -> EnvSpec:
    """The registry's spec of ``env_id``, if it is one of the tasks datasets may name."""
    if not isinstance(env_id, str) or not env_id:
        raise _refuse(env_id, "the id must be a non-empty string")
    _ensure_registered(env_id)
    if env_id not in gym.registry:
        raise _refuse(env_id, "no such environment is registered with Gymnasium")
    spec = gym.registry[env_id]
    entry = spec.entry_point
    if not isinstance(entry, str) or not entry.startswith(ALLOWED_PACKAGES):
        raise _refuse(env_id, f"it is registered by {entry!r}, not by Gymnasium's MuJoCo tasks or gymnasium-robotics")
    return spec


def _constructor_defaults(spec: EnvSpec) -> dict[str, Any]:
    """Argument name -> default (``inspect.Parameter.empty`` if none) of the task's constructor
    and of the gym.Env classes it passes ``**kwargs`` on to."""
    from gymnasium.envs.registration import load_env_creator

    try:
        creator = load_env_creator(spec.entry_point)
    except ModuleNotFoundError as e:
        raise EnvironmentUnavailable(f"{spec.id} needs the module {e.name!r}, which is not installed; the robotics "
                                     "environments come with pip install 'imitate-data[robotics]'.") from e
    params: dict[str, Any] = {}
    classes = [c for c in creator.__mro__ if issubclass(c, gym.Env)] if inspect.isclass(creator) else [creator]
    for cls in classes:
        init = cls.__dict__.get("__init__") if inspect.isclass(cls) else cls
        if init is None:
            continue
        for name, p in inspect.signature(init).parameters.items():
            if name != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY):
                params.setdefault(name, p.default)
    return params


def _plain(value: Any, depth: int = 0) -> bool:
    """JSON-plain: None, bool, int, finite float, str, or lists/dicts of those (not too deep)."""
    if depth > 8:
        return False
    if value is None or isinstance(value, (bool, int, str)):
        return True
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, (list, tuple)):
        return len(value) <= 10_000 and all(_plain(v, depth + 1) for v in value)
    if isinstance(value, dict):
        return len(value) <= 10_000 and all(isinstance(k, str) and _plain(v, depth + 1) for k, v in value.items())
    return False


def _check_kwargs(spec: EnvSpec, kwargs: object) -> dict[str, Any]:
    if not isinstance(kwargs, dict):
        raise _refuse(spec.id, f"its kwargs must be a mapping, not {type(kwargs).__name__}")
    defaults = _constructor_defaults(spec)
    for key, value in kwargs.items():
        if key not in defaults:
            close = ", ".join(sorted(defaults))
            raise _refuse(spec.id, f"{spec.id} takes no argument {key!r} (it takes {close})")
        default = defaults[key]
        if key in FORBIDDEN_KWARGS and not (default is not inspect.Parameter.empty and value == default):
            raise _refuse(spec.id, f"argument {key}={value!r} names a file or an object, which data may not choose")
        if not _plain(value):
            raise _refuse(spec.id, f"argument {key}={value!r} is not a plain JSON value")
        if isinstance(default, bool) and not isinstance(value, bool):
            raise _refuse(spec.id, f"argument {key} must be true or false, got {value!r}")
        if isinstance(default, int) and not isinstance(default, bool) and (isinstance(value, bool) or not isinstance(value, int)):
            raise _refuse(spec.id, f"argument {key} must be an integer, got {value!r}")
        if isinstance(default, float) and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise _refuse(spec.id, f"argument {key} must be a number, got {value!r}")
        if isinstance(default, str) and not isinstance(value, str):
            raise _refuse(spec.id, f"argument {key} must be a string, got {value!r}")
    return dict(kwargs)


def _check_wrappers(env_id: str, wrappers: object) -> list[tuple[type, dict]]:
    out = []
    for wrapper in wrappers or ():
        if isinstance(wrapper, WrapperSpec):
            name, entry, kwargs = wrapper.name, wrapper.entry_point, wrapper.kwargs or {}
        elif isinstance(wrapper, dict):
            name, entry, kwargs = wrapper.get("name"), wrapper.get("entry_point"), wrapper.get("kwargs") or {}
        else:
            raise _refuse(env_id, f"a wrapper is recorded as {type(wrapper).__name__}, not a wrapper spec")
        if name not in ALLOWED_WRAPPERS or ALLOWED_WRAPPERS[name][0] != entry:
            raise _refuse(env_id, f"wrapper {name!r} ({entry!r}) is not one of "
                                  f"{', '.join(f'{n} ({e})' for n, (e, _) in ALLOWED_WRAPPERS.items())}")
        allowed = ALLOWED_WRAPPERS[name][1]
        if not isinstance(kwargs, dict) or set(kwargs) - allowed or not _plain(kwargs):
            raise _refuse(env_id, f"wrapper {name} takes only {sorted(allowed) or 'no arguments'}, got {kwargs!r}")
        out.append((getattr(gym.wrappers, name), dict(kwargs)))
    return out


def safe_request(env: str | EnvSpec) -> tuple[str, dict, int | None, list[tuple[type, dict]]]:
    """(id, kwargs, max_episode_steps, wrappers) of a recorded spec, all checked (nothing is imported
    from the spec: its entry points must be the registry's)."""
    if isinstance(env, str):
        spec = registered_spec(env)
        return spec.id, {}, spec.max_episode_steps, []
    if not isinstance(env, EnvSpec):
        raise _refuse(env, f"expected an environment id or EnvSpec, got {type(env).__name__}")
    spec = registered_spec(env.id)
    if env.entry_point is not None and env.entry_point != spec.entry_point:
        raise _refuse(env.id, f"the data names entry point {env.entry_point!r}, but {env.id} is registered as "
                              f"{spec.entry_point!r}")
    steps = env.max_episode_steps
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int)
                              or not 1 <= steps <= MAX_RECORDED_TIME_LIMIT):
        raise _refuse(env.id, f"max_episode_steps must be an integer in [1, {MAX_RECORDED_TIME_LIMIT}], got {steps!r}")
    return spec.id, _check_kwargs(spec, env.kwargs or {}), steps, _check_wrappers(env.id, env.additional_wrappers)


def success_flag(info: dict) -> bool | None:
    """Whether a step reached the goal, as a goal-conditioned environment's ``info`` says (None:
    the environment reports no success)."""
    for key in SUCCESS_KEYS:
        if key in info:
            return bool(info[key])
    return None


class _PlainJointTypes:
    """The ``mujoco`` module with its joint types as plain ints (see ``_mend_robotics``)."""

    def __init__(self, module: types.ModuleType):
        self._module = module
        self.mjtJoint = types.SimpleNamespace(**{name: int(value) for name, value in module.mjtJoint.__members__.items()})

    def __getattr__(self, name: str) -> Any:
        return getattr(self._module, name)


def _mend_robotics() -> None:
    """gymnasium-robotics 1.4 asserts ``model.jnt_type[j] in (mjJNT_HINGE, mjJNT_SLIDE)`` where it
    reads or sets a joint's state, which fails for every joint with mujoco 4: its enum members no
    longer equal numpy integers from the left of ``==``, the side ``in`` compares from (``jnt_type[j]
    == member`` still holds). Fetch then fails while it is made and FrankaKitchen at its reset. Where
    that comparison fails, gymnasium-robotics' joint helpers are given a view of mujoco whose joint
    types are plain ints: the same numbers, so nothing they compute changes."""
    import mujoco
    from gymnasium_robotics.utils import mujoco_utils

    joint = mujoco.mjtJoint
    if np.int32(int(joint.mjJNT_SLIDE)) not in (joint.mjJNT_HINGE, joint.mjJNT_SLIDE) and \
            not isinstance(mujoco_utils.mujoco, _PlainJointTypes):
        mujoco_utils.mujoco = _PlainJointTypes(mujoco)


def check_recorded_env(spec: EnvSpec, where: str, expected: str) -> None:
    """Refuse, where data enters (import, ``verify``), the recorded spec that ``make_env`` would
    refuse later: another environment than ``expected`` (the task's), or anything ``safe_request``
    refuses (entry points, wrappers, kwargs such as ``xml_file``). Where the task's package is not
    installed (robotics) the id check is what can be made; the data still imports."""
    if spec.id != expected:
        raise EnvironmentRefused(f"{where}: the data records environment {spec.id!r}, not {expected!r}, the one its "
                                 "task is evaluated in: refused, since its environment would be made from it.")
    try:
        safe_request(spec)
    except EnvironmentRefused as e:
        raise EnvironmentRefused(f"{where}: {e}") from None
    except EnvironmentUnavailable:  # gymnasium-robotics missing: the arguments are checked where it is installed
        pass


def make_env(env: str | EnvSpec, **kwargs) -> gym.Env:
    """``gym.make`` of a registered task (an id, or a recorded ``EnvSpec`` checked by
    ``safe_request``; ``kwargs`` are the caller's own and pass through), with the failures known
    here turned into one clear ``EnvironmentUnavailable``: gymnasium-robotics missing, and
    FrankaKitchen-v1, which fails an assertion with current mujoco releases."""
    name = env if isinstance(env, str) else getattr(env, "id", env)
    env_id, recorded, max_steps, wrappers = safe_request(env)
    try:
        if gym.registry[env_id].entry_point.startswith(ROBOTICS_PACKAGE):
            _mend_robotics()
        made = gym.make(env_id, max_episode_steps=max_steps, **{**recorded, **kwargs})
        for wrapper, wrapper_kwargs in wrappers:
            made = wrapper(made, **wrapper_kwargs)
        if env_id == KITCHEN_ENV:
            made.reset()  # the kitchen fails in make() or at its first reset, depending on the release
        return made
    except ModuleNotFoundError as e:
        raise EnvironmentUnavailable(f"{name} needs the module {e.name!r}, which is not installed; the robotics "
                                     "environments come with pip install 'imitate-data[robotics]'.") from e
    except AssertionError as e:
        if env_id != KITCHEN_ENV:
            raise
        import mujoco

        raise EnvironmentUnavailable(
            f"{KITCHEN_ENV} cannot be made with mujoco {mujoco.__version__}: gymnasium-robotics' kitchen fails an "
            "assertion in mujoco_utils.get_joint_qpos (a known incompatibility with recent mujoco releases). The "
            "data loads and trains; to evaluate, use an environment with an older mujoco release that "
            "gymnasium-robotics supports.") from e


def spec_from_json(text: object, where: str) -> EnvSpec:
    """A recorded spec, parsed (parsing imports nothing); a malformed one is refused."""
    try:
        return EnvSpec.from_json(text)
    except Exception as e:  # noqa: BLE001 - json and EnvSpec raise several kinds for malformed specs
        raise EnvironmentRefused(f"{where}: the recorded env_spec cannot be read ({type(e).__name__}: {e}).") from None


def make_dataset_env(metadata: dict, **kwargs) -> gym.Env:
    """The environment recorded in an imported dataset's metadata (``ImitationDataset.make_env``),
    made only from a registered id with checked arguments."""
    if "env_spec" not in metadata:
        raise EnvironmentUnavailable(f"{metadata.get('dataset_id')} records no environment: its source had none.")
    return make_env(spec_from_json(metadata["env_spec"], str(metadata.get("dataset_id"))), **kwargs)
