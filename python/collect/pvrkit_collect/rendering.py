"""Rendering: quality settings, upright frames from every camera, and the
free-camera reference that tests check uprightness against.

Frames come from the env's own renderer (gymnasium's MujocoRenderer, which
MetaWorld uses), so `--render default` gives exactly MetaWorld's pixels. One
renderer serves every camera: switching is setting its `camera_id` before each
render, which reuses the one GL context and its buffers.

Upright. A MuJoCo camera's image-up direction is its frame's y axis, column 1 of
`data.cam_xmat`. When that axis points down in the world (negative z
component) the camera is mounted upside down, as MetaWorld's `corner*` cameras
are. Such a camera is rotated about its viewing axis, not mirrored, so the
upright image is the frame turned by 180 degrees (rows *and* columns reversed);
reversing only the rows would give a mirror image of the scene (see
`upright_reference`, which proves the difference on real frames). The decision
is made once per episode from the state after reset, so a camera attached to a
moving body never switches orientation mid-episode.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

from .errors import UsageError

QUALITIES = ("default", "fast")

#: `image_flip` metadata values (data/README.md): what was done to make a frame upright.
ROTATE_180 = "rotate180"
NO_FLIP = "none"


def use_headless_gl() -> None:
    """Renders through EGL unless the user chose another MuJoCo GL backend.

    Must run before `mujoco` is first imported: it picks its GL backend then.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")


def apply_quality(model, quality: str) -> dict[str, int]:
    """Sets the render quality on `model` and returns the settings in force.

    Must run before the renderer's GL context exists (the env creates it at the
    first render): MuJoCo sizes the shadow map and the multisample buffer from
    these values when it makes the context. `fast` drops the 4096x4096 shadow
    map and 4x MSAA, which dominate the cost on a CPU rasteriser (llvmpipe).
    """
    if quality not in QUALITIES:
        raise ValueError(f"unknown render quality {quality!r}")
    if quality == "fast":
        model.vis.quality.shadowsize = 0
        model.vis.quality.offsamples = 0
    return {
        "shadowsize": int(model.vis.quality.shadowsize),
        "offsamples": int(model.vis.quality.offsamples),
    }


def render_settings_json(settings: dict[str, int]) -> str:
    return json.dumps(settings, sort_keys=True)


def camera_id(model, name: str) -> int:
    import mujoco

    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cam < 0:
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
        raise UsageError(f"unknown camera {name}; the model's cameras: {', '.join(names)}")
    return cam


def is_upside_down(data, cam: int) -> bool:
    """Whether the camera's image-up axis (frame y, world coordinates) points down."""
    image_up = data.cam_xmat[cam].reshape(3, 3)[:, 1]
    return bool(image_up[2] < 0.0)


def make_upright(frame: np.ndarray, rotate: bool) -> np.ndarray:
    """The frame as a person sees the scene: turned by 180 degrees if `rotate`."""
    return frame[::-1, ::-1] if rotate else frame


class CameraRig:
    """Renders the requested cameras of one env, upright, one frame each per call.

    Construct it after `env.reset()`: the upright decision reads the camera
    poses of that state.
    """

    def __init__(self, env, cameras: list[str]):
        self._env = env.unwrapped
        self._renderer = self._env.mujoco_renderer
        self.cameras = list(cameras)
        self._ids = [camera_id(self._env.model, name) for name in self.cameras]
        self._rotate = [is_upside_down(self._env.data, cam) for cam in self._ids]

    @property
    def image_flip(self) -> list[str]:
        """Per camera, the `image_flip` metadata value."""
        return [ROTATE_180 if rotate else NO_FLIP for rotate in self._rotate]

    def render(self) -> list[np.ndarray]:
        """One upright (height, width, 3) uint8 frame per camera, of the current state.

        The arrays may be views with negative strides; callers serialise them
        (one copy) rather than copy them here.
        """
        frames = []
        for cam, rotate in zip(self._ids, self._rotate):
            self._renderer.camera_id = cam
            frames.append(make_upright(self._env.render(), rotate))
        return frames


def close_env(env) -> None:
    """Closes an env after freeing its GL resources inside its own GL context.

    gymnasium's close() releases the env's EGL context but leaves MuJoCo's
    MjrContext (textures, framebuffers, the shadow map) to the garbage
    collector, which frees it in whatever context is current then: should that
    be the next episode's, the next episode's framebuffers are deleted and it
    renders black frames (seen when an old env outlived the making of a new
    one). Freeing first, while the env's own context is current, rules it out.
    """
    viewer = getattr(env.unwrapped.mujoco_renderer, "viewer", None)
    if viewer is not None:
        viewer.make_context_current()
        viewer.con.free()
    env.close()


def free_camera_matching(model, data, cam: int):
    """A MuJoCo free camera at the named camera's position and viewing direction.

    A free camera is always world-z up (it is parameterised by azimuth and
    elevation), so what it renders is upright by construction, whatever the
    model camera's roll. Returns the camera and the vertical field of view to
    render it with (free cameras take theirs from `model.vis.global_.fovy`).
    """
    import mujoco

    frame = data.cam_xmat[cam].reshape(3, 3)
    forward = -frame[:, 2]  # MuJoCo cameras look along their -z axis
    if abs(forward[2]) > 0.99:
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, cam)
        raise UsageError(f"camera {name} looks straight up or down: 'upright' is not defined for it")
    distance = 1.0  # any positive value: position = lookat - distance * forward
    free = mujoco.MjvCamera()
    free.type = mujoco.mjtCamera.mjCAMERA_FREE
    free.lookat[:] = data.cam_xpos[cam] + distance * forward
    free.distance = distance
    free.azimuth = math.degrees(math.atan2(forward[1], forward[0]))
    free.elevation = math.degrees(math.asin(forward[2]))
    return free, float(model.cam_fovy[cam])


def upright_reference(task: str, seed: int, camera: str, size: int, quality: str = "default") -> np.ndarray:
    """Step 0 of the episode with `seed`, seen upright from where `camera` is.

    Rendered with MuJoCo's own `mujoco.Renderer` and a free camera, a path
    independent of the recorder's (gymnasium's renderer, fixed camera, our
    flip), so a recorded frame 0 that is upright is close to this image and
    one that is flipped or mirrored is not.
    """
    import mujoco

    from .tasks import make_env

    env = make_env(task, seed, camera, size, max_steps=1)
    try:
        env.reset(seed=seed)
        model, data = env.unwrapped.model, env.unwrapped.data
        cam = camera_id(model, camera)
        apply_quality(model, quality)
        free, fovy = free_camera_matching(model, data, cam)
        model.vis.global_.fovy = fovy
        with mujoco.Renderer(model, height=size, width=size) as renderer:
            renderer.update_scene(data, camera=free)
            return renderer.render().copy()
    finally:
        close_env(env)
