"""Rendering: quality settings, upright frames from every camera, and the
free-camera reference that tests check uprightness against.

Frames come from gymnasium's offscreen viewer, the class behind MetaWorld's
own `env.render()`, with the env's model and data, so `--render default` gives
exactly MetaWorld's pixels. One viewer serves every camera (switching is
passing another fixed `camera_id` to each render, reusing the one GL context
and its buffers), and, through `ViewerCache`, every episode of a task that a
worker records.

Upright. A MuJoCo camera's image-up direction is its frame's y axis, column 1 of
`data.cam_xmat`. When that axis points down in the world (negative z
component) the camera is mounted upside down, as MetaWorld's `corner*` cameras
are. Such a camera is rotated about its viewing axis, not mirrored, so the
upright image is the frame turned by 180 degrees (rows *and* columns reversed);
reversing only the rows would give a mirror image of the scene (see
`upright_reference`, which proves the difference on real frames). The decision
is made once per episode from the state after reset, so a camera attached to a
moving body never switches orientation mid-episode.

Views. A suite may also name cameras of its own (`FreeView`, e.g. Fetch's
`overview`) where the model has none that frames the task: MuJoCo free cameras
at a fixed pose, world-z up and so upright by construction.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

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


#: What a renderer field that could not be read holds (with the reason after it).
UNKNOWN = "unknown"
#: The renderer metadata read from the GL context (beside `gl_backend`).
RENDERER_FIELDS = ("egl_vendor", "gl_vendor", "gl_renderer", "gl_version")


def renderer_info() -> dict[str, str]:
    """The renderer metadata of the GL context current now (data/README.md):
    MuJoCo's GL backend, the EGL display's vendor and the context's GL_VENDOR,
    GL_RENDERER and GL_VERSION (llvmpipe's names its LLVM and Mesa versions,
    which decide the pixels as much as MuJoCo's does).

    Read through PyOpenGL, which MuJoCo's own EGL and OSMesa backends use; a
    field that cannot be read is `unknown (<why>)`.
    """
    backend = os.environ.get("MUJOCO_GL", "")
    info = {"gl_backend": backend or UNKNOWN}
    try:
        from OpenGL import GL

        for key, name in (("gl_vendor", GL.GL_VENDOR), ("gl_renderer", GL.GL_RENDERER), ("gl_version", GL.GL_VERSION)):
            value = GL.glGetString(name)
            info[key] = value.decode() if value else f"{UNKNOWN} (no GL context is current)"
    except Exception as error:  # PyOpenGL missing or no context: say so, the frames still are what they are
        info.update(dict.fromkeys(RENDERER_FIELDS[1:], f"{UNKNOWN} ({type(error).__name__}: {error})"))
    if backend != "egl":
        info["egl_vendor"] = f"none (MUJOCO_GL={backend or 'unset'})"
        return info
    try:
        from OpenGL import EGL

        vendor = EGL.eglQueryString(EGL.eglGetCurrentDisplay(), EGL.EGL_VENDOR)
        info["egl_vendor"] = vendor.decode() if vendor else f"{UNKNOWN} (no EGL display is current)"
    except Exception as error:
        info["egl_vendor"] = f"{UNKNOWN} ({type(error).__name__}: {error})"
    return info


def probe_renderer() -> dict[str, str]:
    """`renderer_info` of a fresh 1x1 MuJoCo GL context: what the recorder's
    viewers will render with (same backend, same display), before any is made."""
    import mujoco

    try:
        context = mujoco.GLContext(1, 1)
    except Exception as error:
        reason = f"{UNKNOWN} (no GL context: {type(error).__name__}: {error})"
        return {"gl_backend": os.environ.get("MUJOCO_GL", UNKNOWN), **dict.fromkeys(RENDERER_FIELDS, reason)}
    try:
        context.make_current()
        return renderer_info()
    finally:
        context.free()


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


@dataclass(frozen=True)
class FreeView:
    """A camera pose of a suite's own: MuJoCo free-camera parameters (the
    vertical field of view is the model's `vis.global_.fovy`)."""

    lookat: tuple[float, float, float]
    distance: float
    azimuth: float
    elevation: float

    def place(self, camera) -> None:
        """Puts `camera` (an `mujoco.MjvCamera`) at this view."""
        import mujoco

        camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        camera.lookat[:] = self.lookat
        camera.distance = self.distance
        camera.azimuth = self.azimuth
        camera.elevation = self.elevation


def make_upright(frame: np.ndarray, rotate: bool) -> np.ndarray:
    """The frame as a person sees the scene: turned by 180 degrees if `rotate`."""
    return frame[::-1, ::-1] if rotate else frame


class ViewerCache:
    """The offscreen viewer of one worker process, kept across the episodes of a task.

    Making a GL context and MuJoCo's MjrContext (meshes, textures, the shadow
    map and multisample buffers) costs 0.3-1 s, as much as rendering a whole
    episode at `fast` quality; gymnasium would make a new one for every env,
    that is every episode. All episodes of an environment (a suite's task)
    load the same MuJoCo model file, so the context made for one serves the next: what differs between
    episodes (object and goal positions, in `data` and in model fields such as
    `body_pos`) is read from the new env's model and data by every frame's
    scene update. The frames are bit-identical to a fresh viewer's (checked by
    tests/python/test_determinism.py, which records the same seeds with and
    without reuse).
    """

    def __init__(self):
        self._key = None
        self._viewer = None
        #: `renderer_info` of the viewer's context, read when it is made.
        self.renderer: dict[str, str] = {}

    def viewer(self, env, env_name: str, size: int, quality: str):
        """A viewer bound to `env`'s model and data. Call after apply_quality().

        `env_name` names the model: the environment id, unique across suites
        (MetaWorld's `push-v3` and Fetch's `FetchPush-v4` are both task `push`).
        """
        from gymnasium.envs.mujoco.mujoco_rendering import OffScreenViewer

        model, data = env.unwrapped.model, env.unwrapped.data
        key = (env_name, size, quality)
        if key != self._key:
            self.close()
            renderer = env.unwrapped.mujoco_renderer
            self._viewer = OffScreenViewer(model, data, size, size, max_geom=renderer.max_geom)
            self._viewer.make_context_current()
            self.renderer = renderer_info()
            self._key = key
        self._viewer.model, self._viewer.data = model, data
        return self._viewer

    def close(self) -> None:
        """Frees the GL resources in their own context (see close_env)."""
        if self._viewer is not None:
            self._viewer.make_context_current()
            self._viewer.con.free()
            self._viewer.free()
        self._viewer = None
        self._key = None


class CameraRig:
    """Renders the requested cameras of one env, upright, one frame each per call.

    Construct it after `env.reset()`: the upright decision reads the camera
    poses of that state. A name in `views` is the suite's free view, any
    other a camera of the model.
    """

    def __init__(self, env, cameras: list[str], viewer, views: dict[str, FreeView]):
        model, data = env.unwrapped.model, env.unwrapped.data
        self._viewer = viewer
        self.cameras = list(cameras)
        self._ids = [views.get(name) or camera_id(model, name) for name in self.cameras]
        self._rotate = [not isinstance(cam, FreeView) and is_upside_down(data, cam) for cam in self._ids]

    @property
    def image_flip(self) -> list[str]:
        """Per camera, the `image_flip` metadata value."""
        return [ROTATE_180 if rotate else NO_FLIP for rotate in self._rotate]

    def render(self) -> list[np.ndarray]:
        """One upright (height, width, 3) uint8 frame per camera, of the current state.

        The arrays may be views with negative strides; callers serialise them
        (one copy) rather than copy them here.
        """
        return [make_upright(self._render(cam), rotate) for cam, rotate in zip(self._ids, self._rotate)]

    def _render(self, cam: int | FreeView) -> np.ndarray:
        if isinstance(cam, FreeView):
            cam.place(self._viewer.cam)
            return self._viewer.render("rgb_array", camera_id=-1)
        return self._viewer.render("rgb_array", camera_id=cam)


def close_env(env) -> None:
    """Closes an env after freeing its own GL resources inside its own context.

    The recorder renders through a ViewerCache, so the env's renderer normally
    never made a context; but if it did, gymnasium's close() would release the
    EGL context and leave MuJoCo's MjrContext (textures, framebuffers, the
    shadow map) to the garbage collector, which frees it in whatever context is
    current then: were that another viewer's, its framebuffers would be deleted
    and it would render black frames (seen when an old env outlived the making
    of a new one). Freeing first, while the env's own context is current,
    rules that out.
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


def upright_reference(suite, task: str, seed: int, camera: str, size: int, quality: str = "default") -> np.ndarray:
    """Step 0 of the episode with `seed`, seen upright from where `camera` is.

    Rendered with MuJoCo's own `mujoco.Renderer` and a free camera, a path
    independent of the recorder's (gymnasium's renderer, fixed camera, our
    flip), so a recorded frame 0 that is upright is close to this image and
    one that is flipped or mirrored is not. A suite's free view is its own
    reference (it is upright by construction).
    """
    import mujoco

    env = suite.make_env(task, seed, camera, size, max_steps=1)
    try:
        suite.reset(env, seed)
        model, data = env.unwrapped.model, env.unwrapped.data
        apply_quality(model, quality)
        if camera in suite.views:
            free = mujoco.MjvCamera()
            suite.views[camera].place(free)
        else:
            free, fovy = free_camera_matching(model, data, camera_id(model, camera))
            model.vis.global_.fovy = fovy
        with mujoco.Renderer(model, height=size, width=size) as renderer:
            renderer.update_scene(data, camera=free)
            return renderer.render().copy()
    finally:
        close_env(env)
