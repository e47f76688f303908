"""Simulator suites: what the recorder and the evaluation need of a simulator,
behind one interface, with one module per suite.

A suite knows its task names, makes an episode's environment for a task and
seed, supplies the task's scripted expert, and turns the environment's
observation and `info` into the archive's `pvrkit.Step` fields. Everything
else — the step loop, rendering, the MCAP files, the planner, the worker pool —
is shared, so every suite writes the same archive format (data/README.md).

The archive's conventions every suite keeps:

- `observation` has `OBSERVATION_DIM` floats and its first four are the
  proprio (gripper position xyz, gripper opening in [0, 1]); the action is
  4-d (gripper displacement xyz, gripper command), in [-1, 1];
- an episode succeeds at the first step whose `succeeded(info)` is true;
- the same (task, seed) gives the same episode in any process.

`metaworld` is the default suite: a spec, command line or archive that names
none is MetaWorld's, as everything recorded before suites existed is.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from functools import lru_cache
from typing import Any, ClassVar, Protocol

import numpy as np

from ..errors import UsageError
from ..rendering import FreeView

DEFAULT_SUITE = "metaworld"
#: Every suite, by the name `--suite`, specs and the `suite` metadata use.
SUITE_NAMES = ("metaworld", "fetch")

#: Floats in `pvrkit.Step.observation` (MetaWorld's observation length).
OBSERVATION_DIM = 39
#: `pvrkit.Step.proprio` is `observation[0:PROPRIO_DIM]`.
PROPRIO_DIM = 4


class Expert(Protocol):
    """A scripted expert: the action for the env's own observation. A fresh
    expert is made for every episode, so it may keep state within one."""

    def get_action(self, obs: Any) -> np.ndarray: ...


class Suite(ABC):
    #: The suite's name (`--suite`, the `suite` metadata).
    name: ClassVar[str]
    #: How messages name the simulator.
    title: ClassVar[str]
    #: Steps the env allows between resets, or None for no limit of its own.
    step_limit: ClassVar[int | None] = None
    #: Cameras of the suite's own, by name, beside the model's (rendering.FreeView).
    views: ClassVar[dict[str, FreeView]] = {}

    @abstractmethod
    def known_tasks(self) -> tuple[str, ...]:
        """Every task the suite can record (sorted)."""

    @abstractmethod
    def env_name(self, task: str) -> str:
        """The simulator's environment id of the task (`env_name` metadata)."""

    @abstractmethod
    def model_cameras(self, task: str) -> list[str]:
        """The camera names of the task's MuJoCo model, in model order."""

    @abstractmethod
    def make_env(self, task: str, seed: int, camera: str, image_size: int, max_steps: int):
        """The episode's gymnasium env (`render_mode="rgb_array"`), not yet reset."""

    def reset(self, env, seed: int):
        """Resets the env to the episode's initial state; returns the observation."""
        obs, _ = env.reset(seed=seed)
        return obs

    @abstractmethod
    def make_expert(self, task: str) -> Expert:
        """A fresh instance of the task's scripted expert."""

    @abstractmethod
    def observation(self, obs) -> np.ndarray:
        """The env's observation as the archive's `OBSERVATION_DIM` floats, proprio first."""

    def proprio(self, obs) -> list[float]:
        """What a policy is given besides the frame: `observation[0:4]`, as float32 values."""
        return self.observation(obs)[:PROPRIO_DIM].astype(np.float32).tolist()

    @abstractmethod
    def succeeded(self, info: dict) -> bool:
        """Whether the step that returned `info` reached the task's goal."""

    @abstractmethod
    def step_info(self, info: dict, next_obs) -> dict[str, float]:
        """`pvrkit.StepInfo` fields of a step, from what `env.step` returned."""

    @abstractmethod
    def software_versions(self) -> dict[str, str]:
        """The `*_version` metadata of an episode, in the order written."""

    def quiet_warnings(self) -> None:
        """Silences the suite's per-step library warnings (they would swamp the progress bar)."""

    def validate_tasks(self, tasks: list[str]) -> None:
        """Refuses tasks the suite cannot record, listing the ones it can."""
        unknown = [task for task in tasks if task not in self.known_tasks()]
        if not unknown:
            return
        hints = []
        if any(task.endswith("-v3") for task in unknown):
            hints.append("task names are given without the -v3 suffix")
        for other in (get_suite(name) for name in SUITE_NAMES if name != self.name):
            theirs = [task for task in unknown if task in other.known_tasks()]
            if theirs:
                hints.append(f"{', '.join(theirs)}: {other.title} task{'s' if len(theirs) > 1 else ''}, --suite {other.name}")
        hint = f" ({'; '.join(hints)})" if hints else ""
        raise UsageError(
            f"unknown task{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} in suite {self.name}{hint}; "
            f"valid tasks: {', '.join(self.known_tasks())}"
        )

    def validate_cameras(self, tasks: list[str], cameras: list[str]) -> None:
        for task in tasks:
            available = [*self.views, *self.model_cameras(task)]
            unknown = [camera for camera in cameras if camera not in available]
            if unknown:
                raise UsageError(
                    f"unknown camera{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} for task {task}; "
                    f"the model's cameras: {', '.join(available)}"
                )

    def validate_max_steps(self, max_steps: int) -> None:
        if self.step_limit is not None and max_steps > self.step_limit:
            raise UsageError(f"--max-steps {max_steps} exceeds {self.title}'s limit of {self.step_limit} steps")


def expert_action(expert: Expert, obs) -> np.ndarray:
    """The expert's action as the env is given it and the archive records it."""
    return np.clip(expert.get_action(obs), -1.0, 1.0).astype(np.float32)


def expert_first_success(suite: Suite, task: str, seed: int, max_steps: int) -> int | None:
    """The step of the expert's first success on (task, seed), or None: the
    recorder's episode without the frames (its success does not depend on them)."""
    env = suite.make_env(task, seed, "", 16, max_steps)
    try:
        obs, expert = suite.reset(env, seed), suite.make_expert(task)
        for n in range(max_steps):
            obs, _, terminated, truncated, info = env.step(expert_action(expert, obs))
            if suite.succeeded(info):
                return n
            if terminated or truncated:
                return None
        return None
    finally:
        env.close()


@lru_cache(maxsize=None)
def get_suite(name: str) -> Suite:
    """The suite called `name`. Its module imports its simulator only when used."""
    if name == "metaworld":
        from .metaworld import MetaWorld

        return MetaWorld()
    if name == "fetch":
        from .fetch import Fetch

        return Fetch()
    raise UsageError(f"unknown suite {name!r}; the suites: {', '.join(SUITE_NAMES)}")


def quiet_library_warnings() -> None:
    """Every suite's warning filters: a worker may roll out episodes of several suites."""
    for name in SUITE_NAMES:
        get_suite(name).quiet_warnings()
