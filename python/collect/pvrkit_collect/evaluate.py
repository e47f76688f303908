"""Closed-loop evaluation: trained policies rolled out in their simulator
(MetaWorld or Fetch, suites/).

`pvrkit evaluate` (src/commands/evaluate.rs) finds the runs, checks them
against their caches and archives, and hands this module a spec: per run, its
directory, PVR weights and the suite, camera, image size, render quality and
step budget of the archive its features came from, and the episode seeds. Here each (run, episode seed)
is one job for the worker pool; a worker keeps the policies it has loaded
(`pvrkit.Policy`, the Rust encoder + augmentation + MLP through pyo3) and its
GL contexts from one episode to the next.

With `--record`, each rollout is also written as an MCAP episode in the
archive format, one archive per run (`rollout_path`), before its row is logged.

Each finished episode is appended to `<out>/episodes.jsonl` (or to the log its
run's spec names: a study keeps one per run) at once (flushed and fsynced), so an
interrupted evaluation loses only the episodes in flight:
a re-run skips every (run, policy weights, episode seed) already there. Rust
turns the log into Parquet and the summary when this exits.

Episode semantics follow the recorder's: step n is the state after n actions,
the policy sees step n's frame and the proprio the archive records for it
(`observation[0:4]`), and the episode succeeds if the suite's success
(MetaWorld's `info['success']`, Fetch's `info['is_success']`) is set after any
step within the budget (it stops there).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from .archive import episode_path
from .episode_file import StepEncoder, time_ns
from .errors import EXIT_INTERRUPTED, EXIT_OK, UsageError
from .pool import WorkerPool, worker_environment
from .progress import ProgressBar, RunTotals
from .recording import RecordSettings, episode_metadata, write_episode
from .rendering import CameraRig, ViewerCache, apply_quality, close_env, use_headless_gl
from .schemas import Schemas
from .spec import read_spec
from .writing import append_synced
from .suites import DEFAULT_SUITE, get_suite, quiet_library_warnings

LOG_NAME = "episodes.jsonl"
#: Loaded policies a worker keeps (jobs come grouped by run, so a few suffice).
POLICIES_KEPT = 4


def add_parser(commands) -> None:
    parser = commands.add_parser("evaluate", help="roll trained policies out in their simulator (closed loop)")
    parser.add_argument("--spec", required=True, type=Path, help="JSON written by `pvrkit evaluate`")
    parser.add_argument("--out", required=True, type=Path, help="evaluation directory (episodes.jsonl goes here)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="worker processes")
    parser.add_argument("--record", type=Path, help="also write each rollout as an MCAP episode under this directory")
    parser.add_argument("--descriptor-set", type=Path, help="FileDescriptorSet of schemas/ (needed with --record)")
    parser.set_defaults(run=run)


@dataclass(frozen=True)
class RunSpec:
    run: str
    policy_sha256: str
    weights: str | None
    pvr: str
    #: The task rolled out (a multi-task run has one spec per task).
    task: str
    #: The run's task, or its task set's name (a+b).
    task_set: str
    augmentation: str
    seed: int
    #: The policy type (mlp, ct) and how a transformer executes its chunks (None: the MLP).
    policy: str
    chunk_execution: str | None
    cache_key_hash: str
    camera: str
    image_size: int
    render: str
    max_steps: int
    #: The log its rows go to, relative to --out (a study keeps one per run).
    log: str = LOG_NAME
    #: The simulator suite of the archive (absent from specs before suites existed).
    suite: str = DEFAULT_SUITE
    #: The run as the rows name it: relative to --out, so a moved evaluation
    #: still matches its runs (absent from older specs: the run's path).
    run_id: str | None = None

    @property
    def row_run(self) -> str:
        return self.run_id if self.run_id is not None else self.run


@dataclass(frozen=True)
class EpisodeJob:
    run: RunSpec
    episode_seed: int
    #: Where the rollout's MCAP file goes (None: not recorded).
    record_path: Path | None = None

    def describe(self) -> str:
        """How the pool's messages name the job."""
        return f"{self.run.run} on {self.run.task}, episode seed {self.episode_seed}"


def done_key(run: str, policy_sha256: str, task: str, chunk_execution: str | None, episode_seed: int) -> tuple:
    """What identifies an evaluated episode in the log."""
    return (run, policy_sha256, task, chunk_execution, int(episode_seed))


def row_run(run: str, out: Path) -> str:
    """How rows name a run: relative to the evaluation directory `out` (older
    logs hold absolute paths, read as the same run)."""
    if os.path.isabs(run):
        return os.path.relpath(os.path.realpath(run), os.path.realpath(out))
    return run


def read_log(path: Path, out: Path) -> set[tuple]:
    """The episodes already evaluated (`done_key`) in the log `path` of the
    evaluation directory `out`. A last line cut off by a crash is dropped from
    the file, so appends continue cleanly."""
    if not path.exists():
        return set()
    text = path.read_bytes()
    complete = text[: text.rfind(b"\n") + 1]
    if len(complete) != len(text):
        with path.open("r+b") as stream:
            stream.truncate(len(complete))
    done = set()
    for number, line in enumerate(complete.decode().splitlines(), start=1):
        try:
            row = json.loads(line)
            done.add(done_key(row_run(row["run"], out), row["policy_sha256"], row["task"], row.get("chunk_execution"), row["episode_seed"]))
        except (ValueError, KeyError) as error:
            raise UsageError(f"{path}: line {number} is not an evaluation row ({error}); move the file away to start over") from None
    return done


def load_spec(path: Path) -> tuple[list[RunSpec], list[int], str, list[str]]:
    """The runs, the episode seeds, the device the PVR encoders run on
    (`cpu` in specs written before devices), and the other logs (relative to
    --out) whose rows count as done: those of the runs' other episode ranges."""
    spec = read_spec(path, "evaluation")
    try:
        runs = [RunSpec(**run) for run in spec["runs"]]
        seeds = [int(seed) for seed in spec["episode_seeds"]]
        device = str(spec.get("device", "cpu"))
        read_logs = [str(log) for log in spec.get("read_logs", [])]
    except (ValueError, KeyError, TypeError) as error:
        raise UsageError(f"{path}: not an evaluation spec ({error})") from None
    for run_spec in runs:  # before any worker starts: a bad suite or task is a usage error
        get_suite(run_spec.suite).validate_tasks([run_spec.task])
    return runs, seeds, device, read_logs


def run(args) -> int:
    try:
        import pvrkit  # noqa: F401  (the Rust policy; fail before starting workers)
    except ImportError:
        raise UsageError(
            "the pvrkit Python module is not built in this environment; run scripts/setup.sh "
            "(it builds it with maturin)"
        ) from None
    runs, seeds, device, read_logs = load_spec(args.spec)
    if args.record is not None and args.descriptor_set is None:
        raise UsageError("--record needs --descriptor-set")
    args.out.mkdir(parents=True, exist_ok=True)
    # The shared log, each run's own where the spec names one, and its other ranges'.
    log_paths = sorted(
        {args.out / LOG_NAME} | {args.out / run.log for run in runs} | {args.out / log for log in read_logs}
    )
    done = set().union(*(read_log(path, args.out) for path in log_paths))
    logs_named = ", ".join(str(path) for path in log_paths if path.exists()) or str(args.out / LOG_NAME)
    jobs = [
        EpisodeJob(run, seed, rollout_path(args.record, run, seed) if args.record else None)
        for run in runs
        for seed in seeds
        if done_key(run.row_run, run.policy_sha256, run.task, run.chunk_execution, seed) not in done
    ]
    skipped = len(runs) * len(seeds) - len(jobs)
    if skipped:
        print(f"{skipped} episodes already evaluated in {logs_named}, skipped", file=sys.stderr)
    if not jobs:
        return EXIT_OK

    signal.signal(signal.SIGTERM, signal.default_int_handler)
    totals = RunTotals()
    bar = ProgressBar(totals, len(jobs))
    processes = max(1, min(args.workers, len(jobs)))
    pending = iter(jobs)
    try:
        with contextlib.ExitStack() as open_logs, WorkerPool(
            processes,
            setup=worker_setup,
            setup_args=(str(args.descriptor_set) if args.descriptor_set else None, device),
            handler=worker_evaluate,
            teardown=worker_teardown,
            environment=evaluation_environment(processes),
            activity="evaluating",
        ) as pool:

            logs: dict[str, object] = {}

            def on_result(job: EpisodeJob, row: dict) -> None:
                path = args.out / job.run.log
                log = logs.get(job.run.log)
                if log is None:
                    path.parent.mkdir(parents=True, exist_ok=True)
                    log = logs[job.run.log] = open_logs.enter_context(path.open("ab"))
                append_synced(log, path, (json.dumps(row) + "\n").encode())
                totals.add(row["success"], row["steps"], 0)
                outcome = "success at step {}".format(row["first_success_step"]) if row["success"] else "failed"
                bar.update(f"{job.run.run} seed {job.episode_seed}: {outcome}")

            pool.run(lambda previous: next(pending, None), on_result)
    except KeyboardInterrupt:
        bar.close()
        print(
            f"interrupted: {totals.episodes} episodes evaluated and kept in {logs_named}; "
            "run the same command again to evaluate the rest",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    bar.close()
    print(
        f"evaluated {totals.episodes} episodes, {totals.successes} successes, {totals.frames} steps "
        f"in {totals.elapsed():.1f} s = {totals.episodes / max(totals.elapsed(), 1e-9):.2f} episodes/s",
        file=sys.stderr,
    )
    return EXIT_OK


def evaluation_environment(workers: int) -> dict[str, str]:
    """The recorder's per-worker thread shares, plus the Rust encoder's thread pool."""
    environment = worker_environment(workers)
    if "RAYON_NUM_THREADS" not in os.environ:
        environment["RAYON_NUM_THREADS"] = str(max(1, (os.cpu_count() or 1) // workers))
    return environment


def rollout_path(record: Path, run: RunSpec, seed: int) -> Path:
    """Each run's rollouts form an archive of their own (data/README.md):
    `<record>/<pvr>/<task or task set>/<augmentation>/seed<k>/<task>/test/<episode seed>.mcap`
    (a transformer's: `.../ct-<augmentation>-<chunk execution>/...`)."""
    condition = run.augmentation if run.policy == "mlp" else f"{run.policy}-{run.augmentation}-{run.chunk_execution}"
    root = record / run.pvr / run.task_set / condition / f"seed{run.seed}"
    return episode_path(root, run.task, "test", seed)


@dataclass
class WorkerState:
    policies: dict
    viewers: ViewerCache
    schemas: Schemas | None
    #: Where the policies' PVR encoders run (`cpu` or `cuda`).
    device: str = "cpu"


def worker_setup(descriptor_set: str | None, device: str = "cpu") -> WorkerState:
    use_headless_gl()
    quiet_library_warnings()
    return WorkerState({}, ViewerCache(), Schemas.load(descriptor_set) if descriptor_set else None, device)


def worker_teardown(state: WorkerState) -> None:
    state.viewers.close()


def policy_for(state: WorkerState, spec: RunSpec):
    import pvrkit

    key = (spec.run, spec.chunk_execution)
    policy = state.policies.get(key)
    if policy is None:
        if len(state.policies) >= POLICIES_KEPT:
            state.policies.pop(next(iter(state.policies)))
        policy = pvrkit.Policy.load(spec.run, spec.weights, spec.chunk_execution, state.device)
        state.policies[key] = policy
    return policy


def worker_evaluate(state: WorkerState, job: EpisodeJob) -> dict:
    spec = job.run
    suite = get_suite(spec.suite)
    policy = policy_for(state, spec)
    # "act" is the whole policy call; "encode" the PVR encoder's part of it.
    timings = dict.fromkeys(("setup", "render", "act", "encode", "physics"), 0.0)
    encoded_before = policy.encode_seconds
    clock = time.perf_counter()
    env = suite.make_env(spec.task, job.episode_seed, spec.camera, spec.image_size, spec.max_steps)
    try:
        render_settings = apply_quality(env.unwrapped.model, spec.render)
        obs = suite.reset(env, job.episode_seed)
        viewer = state.viewers.viewer(env, suite.env_name(spec.task), spec.image_size, spec.render)
        rig = CameraRig(env, [spec.camera], viewer, suite.views)
        encoder = StepEncoder(state.schemas, spec.image_size) if job.record_path else None
        recorded: list[tuple[int, list[bytes], bytes]] = []  # as the recorder keeps them
        policy.reset(spec.task)
        now = time.perf_counter()
        timings["setup"] += now - clock
        clock = now

        steps, first_success = 0, None
        while steps < spec.max_steps:
            sim_time = float(env.unwrapped.data.time)
            (frame,) = rig.render()
            now = time.perf_counter()
            timings["render"] += now - clock
            clock = now
            action = policy.act(frame, suite.proprio(obs), steps)
            now = time.perf_counter()
            timings["act"] += now - clock
            clock = now
            next_obs, reward, terminated, truncated, info = env.step(action)
            now = time.perf_counter()
            timings["physics"] += now - clock
            clock = now
            success = suite.succeeded(info)
            if encoder is not None:
                nanos = time_ns(sim_time)
                recorded.append(
                    (
                        nanos,
                        [encoder.frame(spec.camera, nanos, frame)],
                        encoder.step(
                            steps, sim_time, suite.observation(obs), action, float(reward), success,
                            suite.step_info(info, next_obs), bool(truncated),
                        ),  # fmt: skip
                    )
                )
            if success:
                first_success = steps
            steps += 1
            if first_success is not None or terminated or truncated:
                break
            obs = next_obs
        if job.record_path is not None:
            settings = RecordSettings((spec.camera,), spec.image_size, spec.max_steps, 0, spec.render, suite.name)
            metadata = episode_metadata(
                suite, spec.task, job.episode_seed, settings, rig, "pvrkit.Policy", render_settings, env, state.viewers.renderer
            )
            metadata.update(split="test", policy_run=spec.row_run, policy_sha256=spec.policy_sha256)
    finally:
        close_env(env)
    timings["encode"] = policy.encode_seconds - encoded_before
    if job.record_path is not None:
        write_episode(job.record_path, state.schemas, (spec.camera,), metadata, recorded, first_success)
    return {
        "run": spec.row_run,
        "policy_sha256": spec.policy_sha256,
        "pvr": spec.pvr,
        "task": spec.task,
        "augmentation": spec.augmentation,
        "seed": spec.seed,
        "policy": spec.policy,
        "chunk_execution": spec.chunk_execution,
        "episode_seed": job.episode_seed,
        "success": first_success is not None,
        "steps": steps,
        "first_success_step": first_success,
        "cache_key_hash": spec.cache_key_hash,
        "seconds": timings,
    }
