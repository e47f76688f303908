"""Recording one expert episode into one MCAP file.

The loop is the same for every suite (suites/): the suite makes the env and
the expert and maps the env's observation and info to the archive's fields.
It follows the step semantics of data/README.md: step n is the state
after n actions; its frames and observation are what the expert saw, its
action what the expert did (clipped to [-1, 1], the action the env was given),
and its reward, success and info what `env.step(action)` returned. The
episode ends after the step with the first success plus `post_success_steps`
steps, or after `max_steps` steps.

Everything an episode depends on is its (task, seed) and the run's settings:
a fresh env is made per episode and reset with `seed`, and the experts are
deterministic, so the same seed
gives the same actions, states and frames in any process, in any order.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import PVRKIT_VERSION_ENV, RECORDER, SCHEMA_VERSION
from .archive import episode_path
from .episode_file import EpisodeWriter, StepEncoder, time_ns
from .rendering import CameraRig, ViewerCache, apply_quality, close_env, render_settings_json, use_headless_gl
from .schemas import Schemas
from .suites import DEFAULT_SUITE, Suite, expert_action, get_suite, quiet_library_warnings


@dataclass(frozen=True)
class RecordSettings:
    """The options shared by every episode of a run."""

    cameras: tuple[str, ...]
    image_size: int
    max_steps: int
    post_success_steps: int
    render: str
    #: The simulator suite of every task of the run (suites/).
    suite: str = DEFAULT_SUITE

    def metadata(self) -> dict[str, str]:
        """The settings as `pvrkit.episode` metadata values (also what a re-run compares).

        `suite` is written only when it is not MetaWorld: absent means
        MetaWorld, so MetaWorld episodes stay byte for byte those recorded
        before suites existed.
        """
        return {
            **({} if self.suite == DEFAULT_SUITE else {"suite": self.suite}),
            "cameras": ",".join(self.cameras),
            "image_width": str(self.image_size),
            "image_height": str(self.image_size),
            "max_steps": str(self.max_steps),
            "post_success_steps": str(self.post_success_steps),
            "render_quality": self.render,
        }


@dataclass(frozen=True)
class EpisodeJob:
    task: str
    split: str  # where the file goes if the expert succeeds: train or test
    failed_split: str  # where it goes if the expert fails: failed, or train with --keep-failed; test stays test
    seed: int
    archive: Path
    settings: RecordSettings


@dataclass
class EpisodeResult:
    job: EpisodeJob
    path: Path
    split: str
    length: int
    success: bool
    first_success_step: int | None
    frames: int
    size: int
    #: Seconds spent per concern, for the benchmark: setup (gym.make, reset, a
    #: GL context when the worker has none for the task), render, physics
    #: (expert + env.step), encode (protobuf), write (MCAP: chunks, zstd, file),
    #: commit (summary, fsync, rename).
    timings: dict[str, float] = field(default_factory=dict)


def record_episode(job: EpisodeJob, schemas: Schemas, viewers: ViewerCache) -> EpisodeResult:
    """Runs the episode and writes it to `<task>/<split>/<seed>.mcap`.

    The split (train or failed) is known only once the episode is over, yet the
    `pvrkit.episode` metadata that names it must precede every message in the
    file. So the steps are encoded as they happen and kept in memory (about
    26 MB per camera for 175 steps at 224x224), and the file is written in one
    go at the end; that also keeps the `.partial` file's lifetime short.
    """
    settings = job.settings
    suite = get_suite(settings.suite)
    timings = dict.fromkeys(("setup", "render", "physics", "encode", "write", "commit"), 0.0)
    clock = time.perf_counter()

    env = suite.make_env(job.task, job.seed, settings.cameras[0], settings.image_size, settings.max_steps)
    try:
        render_settings = apply_quality(env.unwrapped.model, settings.render)
        obs = suite.reset(env, job.seed)
        viewer = viewers.viewer(env, suite.env_name(job.task), settings.image_size, settings.render)
        rig = CameraRig(env, list(settings.cameras), viewer, suite.views)
        expert = suite.make_expert(job.task)
        data = env.unwrapped.data
        encoder = StepEncoder(schemas, settings.image_size)
        now = time.perf_counter()
        timings["setup"] += now - clock
        clock = now

        steps: list[tuple[int, list[bytes], bytes]] = []  # (time in ns, frames, Step)
        first_success = None
        while len(steps) < settings.max_steps:
            n = len(steps)
            sim_time = float(data.time)
            frames = rig.render()
            now = time.perf_counter()
            timings["render"] += now - clock
            clock = now

            action = expert_action(expert, obs)
            next_obs, reward, terminated, truncated, info = env.step(action)
            success = suite.succeeded(info)
            now = time.perf_counter()
            timings["physics"] += now - clock
            clock = now

            nanos = time_ns(sim_time)
            steps.append(
                (
                    nanos,
                    [encoder.frame(camera, nanos, frame) for camera, frame in zip(settings.cameras, frames)],
                    encoder.step(
                        n, sim_time, suite.observation(obs), action, float(reward), success,
                        suite.step_info(info, next_obs), bool(truncated),
                    ),  # fmt: skip
                )
            )
            now = time.perf_counter()
            timings["encode"] += now - clock
            clock = now

            if success and first_success is None:
                first_success = n
            if first_success is not None and n >= first_success + settings.post_success_steps:
                break
            if terminated or truncated:
                break
            obs = next_obs
        metadata_base = episode_metadata(
            suite, job.task, job.seed, settings, rig, type(expert).__name__, render_settings, env, viewers.renderer
        )
    finally:
        close_env(env)

    succeeded = first_success is not None
    split = job.split if succeeded else job.failed_split
    path = episode_path(job.archive, job.task, split, job.seed)
    size = write_episode(path, schemas, settings.cameras, {**metadata_base, "split": split}, steps, first_success, timings)

    return EpisodeResult(
        job=job,
        path=path,
        split=split,
        length=len(steps),
        success=succeeded,
        first_success_step=first_success,
        frames=len(steps) * len(settings.cameras),
        size=size,
        timings=timings,
    )


def episode_metadata(
    suite: Suite,
    task: str,
    seed: int,
    settings: RecordSettings,
    rig: CameraRig,
    actor: str,
    render_settings: dict,
    env,
    renderer: dict[str, str],
) -> dict[str, str]:
    """The `pvrkit.episode` metadata of an episode, all but its split (data/README.md).
    `renderer` is `rendering.renderer_info()` of the context its frames came from."""
    return {
        "task": task,
        "env_name": suite.env_name(task),
        "seed": str(seed),
        **settings.metadata(),
        "image_flip": ",".join(rig.image_flip),
        "expert_policy": actor,
        "render_settings": render_settings_json(render_settings),
        "env_dt": repr(float(env.unwrapped.dt)),
        **provenance(suite),
        **renderer,
        "recorder": RECORDER,
        "schema_version": SCHEMA_VERSION,
    }


def provenance(suite: Suite) -> dict[str, str]:
    """The software versions an episode records, the renderer's aside: the
    suite's libraries and Python, and the pvrkit that started this recorder."""
    return {**suite.software_versions(), "pvrkit_version": launcher_version()}


def launcher_version() -> str:
    """The version of the `pvrkit` binary that started this process (src/python.rs
    sets PVRKIT_VERSION for every Python it runs)."""
    return os.environ.get(PVRKIT_VERSION_ENV) or "unknown (not started by pvrkit)"


def write_episode(
    path: Path,
    schemas: Schemas,
    cameras: tuple[str, ...],
    metadata: dict[str, str],
    steps: list[tuple[int, list[bytes], bytes]],
    first_success: int | None,
    timings: dict[str, float] | None = None,
) -> int:
    """Writes an episode's encoded steps (time in ns, frames, Step) to `path`
    (temp + rename) with its outcome; returns the file's size."""
    path.parent.mkdir(parents=True, exist_ok=True)
    clock = time.perf_counter()
    with EpisodeWriter(path, schemas, list(cameras), metadata) as writer:
        for n, (nanos, frames, step) in enumerate(steps):
            writer.write_step(n, nanos, frames, step)
        written = time.perf_counter()
        size = writer.commit(
            {
                "length": str(len(steps)),
                "success": "true" if first_success is not None else "false",
                "first_success_step": "" if first_success is None else str(first_success),
            }
        )
    if timings is not None:
        timings["write"] += written - clock
        timings["commit"] += time.perf_counter() - written
    return size


@dataclass
class WorkerState:
    """What a worker process keeps from one episode to the next."""

    schemas: Schemas
    viewers: ViewerCache


def worker_setup(descriptor_set: str) -> WorkerState:
    """Once per worker process: headless GL, quiet experts, the message classes."""
    use_headless_gl()
    quiet_library_warnings()
    return WorkerState(Schemas.load(descriptor_set), ViewerCache())


def worker_record(state: WorkerState, job: EpisodeJob) -> EpisodeResult:
    return record_episode(job, state.schemas, state.viewers)


def worker_teardown(state: WorkerState) -> None:
    """Frees the GL context while EGL is still up (at interpreter exit it is not)."""
    state.viewers.close()
