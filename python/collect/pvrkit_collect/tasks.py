"""MetaWorld tasks: names, validation, and making an episode's env and expert.

Task names are MetaWorld v3 environment ids without the `-v3` suffix, as in
the archive layout (`<archive>/<task>/...`). A task is recordable when
MetaWorld has both the environment and a scripted expert for it.
"""

from __future__ import annotations

import warnings
from functools import lru_cache

from .errors import UsageError

#: MetaWorld raises once an env has taken this many steps without a reset.
METAWORLD_MAX_PATH_LENGTH = 500


def env_name(task: str) -> str:
    return f"{task}-v3"


@lru_cache(maxsize=None)
def known_tasks() -> tuple[str, ...]:
    """Every task MetaWorld can record: a v3 environment with a scripted expert."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS
    from metaworld.policies import ENV_POLICY_MAP

    names = set(ALL_V3_ENVIRONMENTS) & set(ENV_POLICY_MAP)
    return tuple(sorted(name.removesuffix("-v3") for name in names))


def validate_tasks(tasks: list[str]) -> None:
    unknown = [task for task in tasks if task not in known_tasks()]
    if unknown:
        hint = ""
        if any(task.endswith("-v3") for task in unknown):
            hint = " (task names are given without the -v3 suffix)"
        raise UsageError(
            f"unknown task{'s' if len(unknown) > 1 else ''} {', '.join(unknown)}{hint}; "
            f"valid tasks: {', '.join(known_tasks())}"
        )


def model_cameras(task: str) -> list[str]:
    """The camera names of the task's MuJoCo model, in model order.

    Builds the bare environment class (no renderer, no gym wrappers): a few
    hundred milliseconds, cheap enough to check every task before any work.
    """
    import mujoco
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    env = ALL_V3_ENVIRONMENTS[env_name(task)]()
    try:
        model = env.model
        return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
    finally:
        env.close()


def validate_cameras(tasks: list[str], cameras: list[str]) -> None:
    for task in tasks:
        available = model_cameras(task)
        unknown = [camera for camera in cameras if camera not in available]
        if unknown:
            raise UsageError(
                f"unknown camera{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} for task {task}; "
                f"the model's cameras: {', '.join(available)}"
            )


def quiet_library_warnings() -> None:
    """Silences MetaWorld's per-call warnings that would swamp the progress bar.

    The experts warn "Constant(s) may be too high" whenever their P-controller
    asks for more than the action range; the recorder clips actions to [-1, 1]
    itself (and records the clipped action), so the warning carries no news.
    """
    warnings.filterwarnings("ignore", category=UserWarning, module=r"metaworld\.policies")


def make_env(task: str, seed: int, camera: str, image_size: int, max_steps: int):
    """The episode's environment, made exactly as MetaWorld documents it.

    `seed` seeds both MT1's goal generation and the env, so the same seed always
    gives the same initial state. gymnasium's passive env checker is left out:
    it only warns (about MetaWorld's own observation bounds) and never changes
    the dynamics.
    """
    import gymnasium as gym
    import metaworld  # noqa: F401  (registers the Meta-World/* environments)

    return gym.make(
        "Meta-World/MT1",
        env_name=env_name(task),
        seed=seed,
        render_mode="rgb_array",
        camera_name=camera,
        width=image_size,
        height=image_size,
        max_episode_steps=max_steps,
        disable_env_checker=True,
    )


def make_expert(task: str):
    """A fresh instance of the task's scripted expert (`metaworld.policies`)."""
    from metaworld.policies import ENV_POLICY_MAP

    return ENV_POLICY_MAP[env_name(task)]()
