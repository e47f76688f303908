"""The MetaWorld suite: v3 tasks and their scripted experts (`metaworld.policies`).

Task names are MetaWorld v3 environment ids without the `-v3` suffix, as in
the archive layout (`<archive>/<task>/...`). A task is recordable when
MetaWorld has both the environment and a scripted expert for it.

The archive fields are MetaWorld's own: `observation` is the env's 39-d
observation (hand xyz and gripper opening first), `info` its info dict.
Episodes recorded before suites existed are byte for byte what this records.
"""

from __future__ import annotations

import platform
import warnings
from functools import lru_cache
from importlib.metadata import version

import numpy as np

from . import Suite

#: The `pvrkit.StepInfo` fields: MetaWorld's info keys of the same names.
INFO_KEYS = ("near_object", "grasp_success", "grasp_reward", "in_place_reward", "obj_to_target", "unscaled_reward")


class MetaWorld(Suite):
    name = "metaworld"
    title = "MetaWorld"
    #: MetaWorld raises once an env has taken this many steps without a reset.
    step_limit = 500

    def env_name(self, task: str) -> str:
        return f"{task}-v3"

    @lru_cache(maxsize=None)
    def known_tasks(self) -> tuple[str, ...]:
        """Every task MetaWorld can record: a v3 environment with a scripted expert."""
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS
        from metaworld.policies import ENV_POLICY_MAP

        names = set(ALL_V3_ENVIRONMENTS) & set(ENV_POLICY_MAP)
        return tuple(sorted(name.removesuffix("-v3") for name in names))

    def model_cameras(self, task: str) -> list[str]:
        """Builds the bare environment class (no renderer, no gym wrappers): a few
        hundred milliseconds, cheap enough to check every task before any work."""
        import mujoco
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        env = ALL_V3_ENVIRONMENTS[self.env_name(task)]()
        try:
            model = env.model
            return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
        finally:
            env.close()

    def quiet_warnings(self) -> None:
        """The experts warn "Constant(s) may be too high" whenever their P-controller
        asks for more than the action range; the recorder clips actions to [-1, 1]
        itself (and records the clipped action), so the warning carries no news."""
        warnings.filterwarnings("ignore", category=UserWarning, module=r"metaworld\.policies")

    def make_env(self, task: str, seed: int, camera: str, image_size: int, max_steps: int):
        """Made exactly as MetaWorld documents it. `seed` seeds both MT1's goal
        generation and the env, so the same seed always gives the same initial
        state. gymnasium's passive env checker is left out: it only warns (about
        MetaWorld's own observation bounds) and never changes the dynamics."""
        import gymnasium as gym
        import metaworld  # noqa: F401  (registers the Meta-World/* environments)

        return gym.make(
            "Meta-World/MT1",
            env_name=self.env_name(task),
            seed=seed,
            render_mode="rgb_array",
            camera_name=camera,
            width=image_size,
            height=image_size,
            max_episode_steps=max_steps,
            disable_env_checker=True,
        )

    def make_expert(self, task: str):
        from metaworld.policies import ENV_POLICY_MAP

        return ENV_POLICY_MAP[self.env_name(task)]()

    def observation(self, obs: np.ndarray) -> np.ndarray:
        return obs

    def succeeded(self, info: dict) -> bool:
        return float(info["success"]) > 0

    def step_info(self, info: dict, next_obs) -> dict[str, float]:
        return {key: float(info[key]) for key in INFO_KEYS}

    def software_versions(self) -> dict[str, str]:
        return {
            "metaworld_version": version("metaworld"),
            "mujoco_version": version("mujoco"),
            "gymnasium_version": version("gymnasium"),
            "python_version": platform.python_version(),
        }
