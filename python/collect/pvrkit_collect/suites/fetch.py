"""The Fetch suite: the OpenAI Robotics Fetch tasks of gymnasium-robotics
(the MuJoCo `-v4` environments), with scripted experts of our own.

Tasks: `reach` (FetchReach-v4), `push` (FetchPush-v4), `pick-and-place`
(FetchPickAndPlace-v4). The action is Fetch's own and already the archive's
4-d convention: gripper displacement xyz (1 = 5 cm) and the finger command.

Archive fields (data/README.md, "Suites"):

- `observation` (39 floats): the proprio — the grip site's xyz and the
  fingers' opening as MetaWorld measures it (finger distance / 0.1 m, clipped
  to [0, 1]) —, then Fetch's dict observation flattened (`observation`,
  `achieved_goal`, `desired_goal`), zero-padded. So `proprio =
  observation[0:4]` and the length are those of every archive, and nothing of
  Fetch's observation is lost.
- success: `info["is_success"]` (the block, or for reach the gripper, within
  5 cm of the goal); `StepInfo.obj_to_target` is that distance after the
  action, the other `StepInfo` fields (MetaWorld's) are left unset.

Camera: `overview`, a fixed view of the suite's own (a MuJoCo free camera,
upright by construction) that frames the whole arm, the table, the block and
goals up to Fetch's highest (45 cm above the table). The model's cameras are
offered too, but none frames the tasks: `external_camera_0` (across the table)
loses the block above the frame's top when pick-and-place carries it to a high
goal, `head_camera_rgb` looks at the arm's shoulder, `gripper_camera_rgb` moves.
The goal is drawn as Fetch draws it (the red `target0` site), so a policy
that sees only the frame and the proprio can see where to go.
"""

from __future__ import annotations

import contextlib
import io
import platform
from importlib.metadata import version

import numpy as np

from ..rendering import FreeView
from . import OBSERVATION_DIM, Suite

#: Task name → gymnasium-robotics environment id.
ENVIRONMENTS = {
    "pick-and-place": "FetchPickAndPlace-v4",
    "push": "FetchPush-v4",
    "reach": "FetchReach-v4",
}

#: Length of FetchReach's `observation` (no block); the block tasks' is 25.
REACH_OBSERVATION = 10


def register_environments() -> None:
    """Registers the Fetch environments with gymnasium.

    gymnasium_robotics prints a Farama notice (about the Adroit tasks) to
    stderr on import; swallowed, or every worker would print it into the
    progress bar.
    """
    import gymnasium as gym

    with contextlib.redirect_stderr(io.StringIO()):
        import gymnasium_robotics
    gym.register_envs(gymnasium_robotics)


class Fetch(Suite):
    name = "fetch"
    title = "Fetch"
    #: From the robot's front left, above the table's corner, looking at the table's centre.
    views = {"overview": FreeView(lookat=(1.3, 0.75, 0.6), distance=1.4, azimuth=145.0, elevation=-22.0)}

    def known_tasks(self) -> tuple[str, ...]:
        return tuple(sorted(ENVIRONMENTS))

    def env_name(self, task: str) -> str:
        return ENVIRONMENTS[task]

    def model_cameras(self, task: str) -> list[str]:
        import mujoco

        env = self.make_env(task, 0, "", 16, 1)
        try:
            model = env.unwrapped.model
            return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
        finally:
            env.close()

    def make_env(self, task: str, seed: int, camera: str, image_size: int, max_steps: int):
        """The registered environment with the run's step budget. Its frame
        size sets the model's offscreen buffer (which must hold our frames);
        the camera is chosen at render time. All randomness (block and goal)
        comes from the seed given to `reset`."""
        import gymnasium as gym

        register_environments()
        return gym.make(
            ENVIRONMENTS[task],
            render_mode="rgb_array",
            width=image_size,
            height=image_size,
            max_episode_steps=max_steps,
            disable_env_checker=True,
        )

    def reset(self, env, seed: int):
        obs, _ = env.reset(seed=seed)
        # Fetch moves the goal marker only in its own render(); the goal is
        # fixed within an episode, so moving it once shows it in every frame.
        env.unwrapped._render_callback()
        return obs

    def make_expert(self, task: str):
        return {"pick-and-place": FetchPickAndPlaceExpert, "push": FetchPushExpert, "reach": FetchReachExpert}[task]()

    def observation(self, obs: dict) -> np.ndarray:
        own = obs["observation"]
        values = np.concatenate([own[:3], [gripper_opening(own)], own, obs["achieved_goal"], obs["desired_goal"]])
        return np.pad(values, (0, OBSERVATION_DIM - values.size))

    def succeeded(self, info: dict) -> bool:
        return float(info["is_success"]) > 0

    def step_info(self, info: dict, next_obs: dict) -> dict[str, float]:
        return {"obj_to_target": float(np.linalg.norm(next_obs["achieved_goal"] - next_obs["desired_goal"]))}

    def software_versions(self) -> dict[str, str]:
        # metaworld_version too: the archive format requires the key (the
        # recorder's environment holds MetaWorld whichever suite it records).
        return {
            "metaworld_version": version("metaworld"),
            "mujoco_version": version("mujoco"),
            "gymnasium_version": version("gymnasium"),
            "gymnasium_robotics_version": version("gymnasium-robotics"),
            "python_version": platform.python_version(),
        }


def gripper_opening(own: np.ndarray) -> float:
    """The fingers' opening on MetaWorld's scale: their distance (the two finger
    joints, 0-0.05 m each) over 0.1 m, clipped to [0, 1]."""
    fingers = own[3:5] if own.size == REACH_OBSERVATION else own[9:11]
    return float(np.clip(fingers.sum() / 0.1, 0.0, 1.0))


# Scripted experts: waypoints reached with a proportional controller on the
# grip site and block positions of the observation. Deterministic, so the
# same seed gives the same episode.

#: Action per metre of position error: an action of 1 moves the gripper 5 cm,
#: so errors above 10 cm saturate and smaller ones shrink geometrically.
GAIN = 10.0
#: Finger commands (Fetch's position-controlled fingers).
OPEN, CLOSE, HOLD = 1.0, -1.0, 0.0
#: Within this of a waypoint (m), it counts as reached.
REACHED = 0.01


def move(target: np.ndarray, grip: np.ndarray, fingers: float) -> np.ndarray:
    return np.clip(np.append(GAIN * (target - grip), fingers), -1.0, 1.0)


class FetchReachExpert:
    """Straight to the goal (the fingers are blocked in this task)."""

    def get_action(self, obs: dict) -> np.ndarray:
        return move(obs["desired_goal"], obs["observation"][:3], HOLD)


class FetchPushExpert:
    """Sets up behind the block, on the line from the goal through the block,
    then pushes it along that line; sets up again if the block slips away.

    The gripper travels to the set-up point above the block's height: the
    fingers reach below the grip site, and low they would knock the block
    away (off the table) when the set-up point lies beyond the block.
    """

    #: Grip site to block centre where the gripper comes down: clear of the
    #: block's corners (3.5 cm from its centre) and the fingers' width.
    SETUP = 0.06
    #: Grip site to block centre when pushing (block half-width 2.5 cm + fingers).
    BEHIND = 0.05
    #: Travel height above the block's centre, enough for the fingers to clear it.
    HOVER = 0.08
    #: Near the block (xy distance), rise to the travel height before moving sideways.
    NEAR = 0.2
    #: Off the block-goal line by more than this while pushing: the block slipped.
    SLIPPED = 0.03

    def __init__(self):
        self.pushing = False

    def get_action(self, obs: dict) -> np.ndarray:
        own, goal = obs["observation"], obs["desired_goal"]
        grip, block = own[:3], own[3:6]
        heading = goal[:2] - block[:2]
        heading /= max(np.linalg.norm(heading), 1e-9)
        offset = grip[:2] - block[:2]
        along = offset @ heading  # negative: behind the block
        if self.pushing and (np.linalg.norm(offset - along * heading) > self.SLIPPED or along > -REACHED):
            self.pushing = False
        if not self.pushing:
            behind = block[:2] - self.SETUP * heading
            hover = block[2] + self.HOVER
            if np.linalg.norm(grip[:2] - behind) > REACHED:
                if grip[2] < hover - 2 * REACHED and np.linalg.norm(offset) < self.NEAR:
                    return move(np.append(grip[:2], hover), grip, HOLD)
                return move(np.append(behind, hover), grip, HOLD)
            if grip[2] - block[2] > REACHED:
                return move(np.append(behind, block[2]), grip, HOLD)
            self.pushing = True
        # Aim the grip site where it is when the block's centre is 1 cm from the goal.
        return move(np.append(goal[:2] - (self.BEHIND - REACHED) * heading, block[2]), grip, HOLD)


class FetchPickAndPlaceExpert:
    """Above the block with the fingers open, down around it, close until
    they hold it, then carry it to the goal; starts over if it drops."""

    #: Approach height above the block's centre.
    ABOVE = 0.05
    #: The fingers hold the 5 cm block once their distance is below this (m).
    HOLDING = 0.052
    #: Block this far from the grip site while carrying: it was dropped.
    DROPPED = 0.03

    def __init__(self):
        self.phase = "above"

    def get_action(self, obs: dict) -> np.ndarray:
        own, goal = obs["observation"], obs["desired_goal"]
        grip, block, fingers = own[:3], own[3:6], own[9:11].sum()
        if self.phase == "carry" and np.linalg.norm(block - grip) > self.DROPPED:
            self.phase = "above"
        if self.phase == "above":
            if np.linalg.norm(grip[:2] - block[:2]) >= REACHED:
                return move(block + [0.0, 0.0, self.ABOVE], grip, OPEN)
            self.phase = "down"
        if self.phase == "down":
            if np.linalg.norm(grip - block) >= REACHED:
                return move(block, grip, OPEN)
            self.phase = "close"
        if self.phase == "close":
            if fingers >= self.HOLDING:
                return move(block, grip, CLOSE)
            self.phase = "carry"
        return move(goal, grip, CLOSE)
