"""Worker processes that record one episode per job.

A small pool of our own rather than `concurrent.futures` or
`multiprocessing.Pool`, for three behaviours the recorder needs:

- Ctrl-C (or SIGTERM) stops at once: workers ignore SIGINT and the parent
  terminates them, instead of waiting for running episodes to finish;
- a worker that dies (say, a crash in the GL driver) is reported with the
  episode it was recording, instead of hanging the run;
- each worker's environment (thread counts of the CPU rasteriser) is set
  before it imports MuJoCo, because Mesa reads it once, when it loads.

Workers are spawned, not forked: a forked child would inherit the parent's
OpenGL and thread state, which EGL and llvmpipe do not survive.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import Any

from .errors import RecordingError

def worker_environment(workers: int, cores: int | None = None) -> dict[str, str]:
    """Thread settings for each of `workers` processes on `cores` cores.

    Each worker gets an equal share of the cores for llvmpipe, at least one
    rasteriser thread. A frame costs llvmpipe about the same CPU time whatever
    its thread count (measured here: 122-135 ms of CPU per default-quality
    224x224 frame with LP_NUM_THREADS 0, 1 or 2), so threads only buy latency;
    with as many workers as cores, one thread each keeps every core busy
    without oversubscribing them. The BLAS/OpenMP variables keep numpy from
    starting a thread per core in every worker for no work. Variables the user
    has set are left alone (`LP_NUM_THREADS=2 pvrkit record ...` to compare).
    """
    cores = cores or os.cpu_count() or 1
    wanted = {
        "LP_NUM_THREADS": str(max(1, cores // workers)),
        "OMP_NUM_THREADS": "1",
        "OPENBLAS_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "MUJOCO_GL": "egl",
    }
    return {key: value for key, value in wanted.items() if key not in os.environ}


@dataclass
class _Worker:
    process: Any
    conn: Connection
    last_job: Any = None


class WorkerPool:
    """`workers` processes, each running `handler(state, job)` per job, where
    `state = setup(*setup_args)` is made once per process (on its first job, so
    a failure there is reported like any other, with the job) and handed to
    `teardown(state)` when the process is told to exit."""

    def __init__(
        self,
        workers: int,
        setup: Callable,
        setup_args: tuple,
        handler: Callable,
        teardown: Callable,
        environment: dict[str, str],
        activity: str = "recording",
    ):
        self._activity = activity  # what the error messages say a worker was doing
        context = multiprocessing.get_context("spawn")
        self._workers: list[_Worker] = []
        try:
            for _ in range(workers):
                parent, child = context.Pipe()
                process = context.Process(
                    target=_serve,
                    args=(child, environment, setup, setup_args, handler, teardown),
                    daemon=True,
                )
                process.start()
                child.close()
                self._workers.append(_Worker(process, parent))
        except BaseException:
            self.terminate()
            raise

    def __enter__(self) -> "WorkerPool":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.terminate()

    def run(self, next_job: Callable[[Any], Any], on_result: Callable[[Any, Any], None]) -> None:
        """Hands out `next_job(previous)` to idle workers until it returns None
        with no job running; calls `on_result(job, result)` in the parent as
        each ends. `previous` is the last job the idle worker ran (or None), so
        that the caller can pick work that suits what the worker holds.

        `next_job` may return None while jobs run (it is asked again after each
        result). A failed job raises RecordingError with the worker's traceback.
        """
        idle = list(self._workers)
        busy: dict[Connection, tuple[_Worker, Any]] = {}
        while True:
            while idle:
                worker = idle[-1]
                job = next_job(worker.last_job)
                if job is None:
                    break
                idle.pop()
                worker.conn.send(job)
                worker.last_job = job
                busy[worker.conn] = (worker, job)
            if not busy:
                return
            sentinels = {worker.process.sentinel: conn for conn, (worker, _) in busy.items()}
            ready = wait([*busy, *sentinels])
            # A worker that sent its result and then exited has both ready:
            # read results first, and only call it dead if nothing came.
            for conn in [r for r in ready if r in busy] + [sentinels[r] for r in ready if r in sentinels]:
                if conn not in busy:
                    continue
                worker, job = busy[conn]
                if not conn.poll():
                    raise RecordingError(
                        f"a worker died (exit code {worker.process.exitcode}) while {self._activity} {_describe(job)}"
                    )
                try:
                    status, payload = conn.recv()
                except EOFError:
                    raise RecordingError(f"a worker died while {self._activity} {_describe(job)}") from None
                del busy[conn]
                idle.append(worker)
                if status == "error":
                    raise RecordingError(f"{self._activity} {_describe(job)} failed:\n{payload}")
                on_result(job, payload)

    def close(self) -> None:
        """Lets idle workers exit and waits for them."""
        for worker in self._workers:
            try:
                worker.conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        for worker in self._workers:
            worker.process.join(timeout=10)
        self.terminate()

    def terminate(self) -> None:
        """Stops every worker now (running episodes are lost; their files stay `.partial`)."""
        for worker in self._workers:
            if worker.process.is_alive():
                worker.process.terminate()
        for worker in self._workers:
            worker.process.join()
            worker.conn.close()
        self._workers = []


def _describe(job: Any) -> str:
    if hasattr(job, "describe"):
        return job.describe()
    if all(hasattr(job, key) for key in ("task", "split", "seed")):
        return f"{job.task}/{job.split}/{job.seed}"
    return repr(job)


def _serve(
    conn: Connection,
    environment: dict[str, str],
    setup: Callable,
    setup_args: tuple,
    handler: Callable,
    teardown: Callable,
) -> None:
    """A worker's main loop: jobs in, ("ok", result) or ("error", traceback) out,
    until None (or a closed pipe: the parent is gone)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    os.environ.update(environment)
    state = None
    try:
        while True:
            try:
                job = conn.recv()
            except EOFError:
                return
            if job is None:
                return
            try:
                if state is None:
                    state = setup(*setup_args)
                reply = ("ok", handler(state, job))
            except Exception:
                reply = ("error", traceback.format_exc())
            conn.send(reply)
    finally:
        if state is not None:
            teardown(state)
