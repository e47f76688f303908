#!/usr/bin/env python
"""Benchmark of the recorder (`python -m pvrkit_collect record`, what `pvrkit
record` runs) against the naive loop, on the same episodes in the same run.

    .venv/bin/python bench/record_bench.py [--tasks drawer-open,button-press-wall]
        [--train-episodes 3] [--size 224] [--workers 2] [--rounds 1] [--profile]

Measured, in this order, per round:

1. the recorder with `--render default`, then with `--render fast` (W workers),
   each into a fresh archive: wall time of the whole command, the frames/s of
   its summary line, bytes per frame on disk;
2. the naive loop on exactly the episodes the recorder recorded: one process,
   for each episode `gym.make` + `reset`, then per step the expert's action,
   `env.step`, `env.render()` at MetaWorld's default quality, nothing written.
   Its frames come out the same as the recorder's `default` frames (minus the
   upright turn);
3. with --profile, where the time goes inside one worker (one episode per
   quality, in a process set up like a worker), and zstd levels on real chunks.

Speed-ups are wall time against wall time for the same frames. The machine is
shared: the load average is printed before and after; compare figures only
within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SUMMARY = re.compile(
    r"recorded (?P<episodes>\d+) episodes.*?, (?P<successes>\d+) successes, (?P<frames>\d+) frames in "
    r"(?P<seconds>[\d.]+) s = (?P<fps>[\d.]+) frames/s, (?P<bytes>\d+) bytes on disk"
)


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"{one:.2f} {five:.2f} {fifteen:.2f}"


def timed(command: list[str], env: dict[str, str]) -> tuple[subprocess.CompletedProcess, float, float]:
    """Runs a command; returns it with its wall time and the CPU time (user +
    system) of it and every process it waited for (the recorder's workers)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return result, wall, cpu


def descriptor_set(directory: Path) -> Path:
    binary = Path(os.environ.get("PVRKIT_BIN", REPO / "target" / "release" / "pvrkit"))
    path = directory / "pvrkit.fds"
    subprocess.run([str(binary), "schema", "export", "--out", str(path)], check=True)
    return path


def run_recorder(args, quality: str, out: Path, fds: Path, extra_env: dict[str, str]) -> dict:
    command = [
        sys.executable, "-m", "pvrkit_collect", "record", "--out", str(out),
        "--tasks", args.tasks, "--train-episodes", str(args.train_episodes), "--test-episodes", "0",
        "--cameras", "corner", "--image-size", str(args.size), "--max-steps", "175",
        "--post-success-steps", "0", "--render", quality, "--descriptor-set", str(fds),
        "--workers", str(args.workers),
    ]  # fmt: skip
    env = {**os.environ, "MUJOCO_GL": "egl", **extra_env}
    result, wall, cpu = timed(command, env)
    if result.returncode != 0:
        sys.exit(f"recorder failed:\n{result.stderr}")
    match = SUMMARY.search(result.stderr)
    if not match:
        sys.exit(f"no summary line in:\n{result.stderr}")
    summary = {key: float(value) for key, value in match.groupdict().items()}
    return {"wall": wall, "cpu": cpu, **summary, "bytes_per_frame": summary["bytes"] / summary["frames"]}


def recorded_episodes(archive: Path) -> list[tuple[str, int]]:
    return sorted((path.parts[-3], int(path.stem)) for path in archive.glob("*/*/*.mcap"))


def run_naive(episodes: list[tuple[str, int]], size: int) -> dict:
    """The naive loop in a fresh process with the default environment (llvmpipe
    then uses every core for its one renderer)."""
    env = {key: value for key, value in os.environ.items() if key != "LP_NUM_THREADS"}
    env["MUJOCO_GL"] = "egl"
    command = [sys.executable, __file__, "naive", "--size", str(size), "--episodes", json.dumps(episodes)]
    result, wall, cpu = timed(command, env)
    if result.returncode != 0:
        sys.exit(f"naive loop failed:\n{result.stderr}")
    return {"wall": wall, "cpu": cpu, **json.loads(result.stdout.strip().splitlines()[-1])}


def naive_loop(episodes: list[tuple[str, int]], size: int) -> dict:
    import warnings

    import gymnasium as gym
    import metaworld  # noqa: F401
    import numpy as np
    from metaworld.policies import ENV_POLICY_MAP

    warnings.filterwarnings("ignore")
    frames = 0
    render_seconds = 0.0
    started = time.perf_counter()
    for task, seed in episodes:
        env = gym.make(
            "Meta-World/MT1", env_name=f"{task}-v3", seed=seed, render_mode="rgb_array",
            camera_name="corner", width=size, height=size, max_episode_steps=175,
        )  # fmt: skip
        expert = ENV_POLICY_MAP[f"{task}-v3"]()
        obs, _ = env.reset(seed=seed)
        for _ in range(175):
            action = np.clip(expert.get_action(obs), -1, 1)
            obs, _, terminated, truncated, info = env.step(action)
            clock = time.perf_counter()
            env.render()
            render_seconds += time.perf_counter() - clock
            frames += 1
            if info["success"] > 0 or terminated or truncated:
                break
        env.close()
    seconds = time.perf_counter() - started
    return {"frames": frames, "seconds": seconds, "fps": frames / seconds, "render_ms": 1000 * render_seconds / frames}


def run_profile(quality: str, size: int, fds: Path, lp_threads: str) -> dict:
    env = {**os.environ, "MUJOCO_GL": "egl", "LP_NUM_THREADS": lp_threads, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, __file__, "profile", "--quality", quality, "--size", str(size), "--fds", str(fds)]
    result = subprocess.run(command, capture_output=True, text=True, env=env)
    if result.returncode != 0:
        sys.exit(f"profile failed:\n{result.stderr}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def profile_episode(quality: str, size: int, fds: str) -> dict:
    """One episode through the recorder's own code, in a process set up like a
    worker; milliseconds per frame for each concern, and zstd levels on chunks
    of its frames (the mcap writer uses zstandard's default, level 3)."""
    import zstandard
    from mcap.reader import make_reader

    from pvrkit_collect.recording import EpisodeJob, RecordSettings, worker_record, worker_setup, worker_teardown

    state = worker_setup(fds)
    settings = RecordSettings(cameras=("corner",), image_size=size, max_steps=175, post_success_steps=0, render=quality)
    with tempfile.TemporaryDirectory() as archive:
        job = EpisodeJob("drawer-open", "train", "failed", 0, Path(archive), settings)
        result = worker_record(state, job)
        worker_teardown(state)
        with open(result.path, "rb") as stream:
            chunk = b"".join(message.data for _, _, message in make_reader(stream).iter_messages())[: 1 << 20]
    per_frame = {key: 1000 * value / result.frames for key, value in result.timings.items()}
    levels = {}
    for level in (1, 3, 6):
        compressor = zstandard.ZstdCompressor(level=level)
        clock = time.perf_counter()
        for _ in range(5):
            compressed = compressor.compress(chunk)
        seconds = (time.perf_counter() - clock) / 5
        frames_in_chunk = len(chunk) / (size * size * 3)
        levels[level] = {"ms_per_frame": 1000 * seconds / frames_in_chunk, "ratio": len(chunk) / len(compressed)}
    return {"frames": result.frames, "ms_per_frame": per_frame, "zstd": levels}


def report(round_: int, runs: dict, episodes: int, args) -> None:
    naive = runs["naive"]
    naive_fps = naive["frames"] / naive["wall"]
    print(f"\nround {round_ + 1}: {episodes} episodes, {int(naive['frames'])} frames at {args.size}x{args.size}")
    print("| run | wall s | frames/s | speed-up vs naive | CPU s per frame | bytes per frame |")
    print("|---|---|---|---|---|---|")
    print(
        f"| naive loop (1 process, default quality) | {naive['wall']:.1f} | {naive_fps:.1f} | 1.00x | "
        f"{naive['cpu'] / naive['frames']:.3f} | - |"
    )
    for quality in ("default", "fast"):
        run = runs[quality]
        fps = run["frames"] / run["wall"]
        print(
            f"| recorder --render {quality}, {args.workers} workers | {run['wall']:.1f} | {fps:.1f} | "
            f"{fps / naive_fps:.2f}x | {run['cpu'] / run['frames']:.3f} | {run['bytes_per_frame']:.0f} |"
        )
    print(f"naive loop, env.render() alone: {naive['render_ms']:.1f} ms per frame\n", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="mode")
    naive = sub.add_parser("naive")
    naive.add_argument("--size", type=int, required=True)
    naive.add_argument("--episodes", required=True)
    profile = sub.add_parser("profile")
    profile.add_argument("--quality", required=True)
    profile.add_argument("--size", type=int, required=True)
    profile.add_argument("--fds", required=True)
    parser.add_argument("--tasks", default="drawer-open,button-press-wall")
    parser.add_argument("--train-episodes", type=int, default=3)
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--lp-threads", default="", help="LP_NUM_THREADS for the workers (default: the recorder's choice)")
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()

    if args.mode == "naive":
        print(json.dumps(naive_loop([tuple(e) for e in json.loads(args.episodes)], args.size)))
        return
    if args.mode == "profile":
        print(json.dumps(profile_episode(args.quality, args.size, args.fds)))
        return

    extra_env = {"LP_NUM_THREADS": args.lp_threads} if args.lp_threads else {}
    print(f"load before: {load()}  ({os.cpu_count()} cores)", flush=True)
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        fds = descriptor_set(scratch)
        episodes = None
        for round_ in range(args.rounds):
            runs = {}
            # Later rounds run in the reverse order, so a drifting load favours no one.
            order = ["default", "fast", "naive"] if round_ % 2 == 0 else ["naive", "fast", "default"]
            for name in order:
                if name == "naive":
                    runs[name] = run_naive(episodes, args.size)
                else:
                    out = scratch / f"{round_}-{name}"
                    runs[name] = run_recorder(args, name, out, fds, extra_env)
                    episodes = episodes or recorded_episodes(out)
                print(f"{name}: {json.dumps(runs[name])}  load {load()}", flush=True)
            report(round_, runs, len(episodes), args)
        if args.profile:
            for quality in ("default", "fast"):
                threads = args.lp_threads or "1"
                result = run_profile(quality, args.size, fds, threads)
                print(f"profile {quality} (one worker alone, LP_NUM_THREADS={threads}), ms per frame: {json.dumps(result['ms_per_frame'])}")
                print(f"  zstd on 1 MiB of its messages: {json.dumps(result['zstd'])}", flush=True)
    print(f"load after: {load()}")


if __name__ == "__main__":
    main()
