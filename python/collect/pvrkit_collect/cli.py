"""Command line: `python -m pvrkit_collect record|versions|upright-reference|evaluate|figures|inspect|ray-run ...`.

`pvrkit record` (src/commands/record.rs) runs the first with every option
spelled out. All input is checked before any work starts; a bad value gets one
line on stderr starting with `error:` and exit code 2. A recording that fails
once started exits 1; Ctrl-C (or SIGTERM) stops the workers, leaves only
complete episode files, and exits 130.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
from pathlib import Path

from . import __version__
from .errors import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_USAGE, RecordingError, UsageError
from .rendering import QUALITIES, use_headless_gl


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors raised as UsageError (so they read `error: ...`)."""

    def error(self, message: str):
        raise UsageError(f"{message} (see {self.prog} --help)")


def _comma_list(value: str) -> list[str]:
    items = [item.strip() for item in value.split(",") if item.strip()]
    if not items:
        raise argparse.ArgumentTypeError("expected a comma-separated list")
    return items


def _non_negative(value: str) -> int:
    number = int(value)
    if number < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {number}")
    return number


def _positive(value: str) -> int:
    number = int(value)
    if number < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {number}")
    return number


def build_parser() -> argparse.ArgumentParser:
    from .suites import DEFAULT_SUITE, SUITE_NAMES

    parser = _Parser(
        prog="python -m pvrkit_collect", description="pvrkit's recorder of MetaWorld and Fetch experts (see data/README.md)."
    )
    parser.add_argument("--version", action="version", version=f"pvrkit-collect {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    # No defaults here: `pvrkit record` passes every setting, its defaults written
    # once in Rust (src/defaults.rs). The one exception, --suite, defaults to
    # MetaWorld so that command lines from before suites existed still work.
    suite_help = f"simulator suite of the tasks (default: {DEFAULT_SUITE})"
    record = commands.add_parser("record", help="record expert episodes into an MCAP archive")
    record.add_argument("--out", required=True, type=Path, help="archive directory (created if missing)")
    record.add_argument("--suite", choices=SUITE_NAMES, default=DEFAULT_SUITE, help=suite_help)
    record.add_argument(
        "--tasks",
        required=True,
        type=_comma_list,
        help="comma-separated task names of the suite (MetaWorld: v3 names without -v3; Fetch: reach, push, pick-and-place)",
    )
    record.add_argument(
        "--train-episodes", required=True, type=_non_negative, help="successful train episodes per task"
    )
    record.add_argument("--test-episodes", required=True, type=_non_negative, help="test episodes per task")
    record.add_argument("--cameras", required=True, type=_comma_list, help="comma-separated camera names")
    record.add_argument("--image-size", required=True, type=_positive, help="square frame size in pixels")
    record.add_argument(
        "--max-steps", required=True, type=_positive, help="step budget per episode (MetaWorld: at most 500, its limit)"
    )
    record.add_argument(
        "--post-success-steps", required=True, type=_non_negative, help="steps kept after the first success"
    )
    record.add_argument("--render", required=True, choices=QUALITIES, help="render quality")
    record.add_argument(
        "--descriptor-set",
        required=True,
        type=Path,
        help="FileDescriptorSet of schemas/ (pvrkit schema export --out FILE)",
    )
    record.add_argument("--keep-failed", action="store_true", help="put failed train episodes in train/, not failed/")
    record.add_argument("--workers", type=_positive, default=os.cpu_count() or 1, help="worker processes (default: one per core)")

    versions = commands.add_parser(
        "versions",
        help="print, as JSON, the software versions and renderer a recording would write into its episodes",
    )
    versions.add_argument("--suite", choices=SUITE_NAMES, default=DEFAULT_SUITE, help=suite_help)

    reference = commands.add_parser(
        "upright-reference",
        help="render step 0 upright from a free camera placed like --camera (raw rgb8 bytes)",
    )
    reference.add_argument("--suite", choices=SUITE_NAMES, default=DEFAULT_SUITE, help=suite_help)
    reference.add_argument("--task", required=True)
    reference.add_argument("--seed", required=True, type=int)
    reference.add_argument("--camera", required=True)
    reference.add_argument("--size", required=True, type=_positive)
    reference.add_argument("--out", required=True, type=Path, help="file for the size*size*3 bytes, rows top to bottom")
    reference.add_argument("--render", choices=QUALITIES, default="default", help="render quality")

    # The other front ends each own their options (`add_parser`) and their run (`run`).
    for module in _front_ends():
        module.add_parser(commands)
    return parser


def _front_ends():
    """The subcommands beyond recording: closed-loop evaluation, report figures, rerun inspection,
    the Ray driver of `pvrkit study run --executor ray`, and the task check of `pvrkit study check`."""
    from . import check_tasks, evaluate, figures, inspect_rrd, ray_run

    return (evaluate, figures, inspect_rrd, ray_run, check_tasks)


def follow_parent() -> None:
    """SIGKILL when the parent named in PVRKIT_DIE_WITH_PARENT dies (src/parent.rs: a
    pvrkit under a Ray task passes its own pid), so that no rollout outlives its pvrkit."""
    parent = os.environ.get("PVRKIT_DIE_WITH_PARENT", "")
    if not parent.isdigit() or not sys.platform.startswith("linux"):
        return
    import ctypes

    PR_SET_PDEATHSIG = 1
    if ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL) == 0 and os.getppid() != int(parent):
        sys.exit(f"error: the process that started this ({parent}) has exited")


def main(argv: list[str] | None = None) -> int:
    follow_parent()
    use_headless_gl()  # before anything imports mujoco, which reads MUJOCO_GL once
    try:
        args = build_parser().parse_args(argv)
        if args.command == "record":
            return record(args)
        if args.command == "versions":
            return versions(args)
        if args.command == "upright-reference":
            return upright_reference(args)
        return args.run(args)
    except UsageError as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except RecordingError as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:  # before or after the recording itself (which handles its own)
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def check_output_dir(out: Path) -> None:
    """Creates `out` if needed and proves a file can be written in it."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UsageError(f"cannot create the output directory {out}: {error.strerror}") from None
    try:
        with tempfile.NamedTemporaryFile(dir=out, prefix=".pvrkit-write-test-"):
            pass
    except OSError as error:
        raise UsageError(f"the output directory {out} is not writable: {error.strerror}") from None


def record(args: argparse.Namespace) -> int:
    from .archive import remove_stale_partials, scan
    from .planner import Planner
    from .recording import RecordSettings
    from .runner import run_recording
    from .schemas import SchemaError, Schemas
    from .suites import get_suite

    # Every check before any work, cheapest first.
    suite = get_suite(args.suite)
    suite.validate_max_steps(args.max_steps)
    tasks = list(dict.fromkeys(args.tasks))
    cameras = list(dict.fromkeys(args.cameras))
    suite.validate_tasks(tasks)
    try:
        Schemas.load(args.descriptor_set)
    except SchemaError as error:
        raise UsageError(str(error)) from None
    suite.validate_cameras(tasks, cameras)
    check_output_dir(args.out)

    settings = RecordSettings(
        cameras=tuple(cameras),
        image_size=args.image_size,
        max_steps=args.max_steps,
        post_success_steps=args.post_success_steps,
        render=args.render,
        suite=suite.name,
    )
    archive = args.out
    existing = scan(archive, tasks, settings.metadata())  # may still refuse: settings differ
    remove_stale_partials(archive, tasks)
    planner = Planner(archive, tasks, args.train_episodes, args.test_episodes, args.keep_failed, settings, existing)

    # SIGTERM stops the run like Ctrl-C does.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    return run_recording(planner, archive, tasks, str(args.descriptor_set.resolve()), args.workers)


def versions(args: argparse.Namespace) -> int:
    """What `pvrkit record` compares with an archive's episodes before it records
    into it: the keys `episode_metadata` takes from `provenance` and the renderer."""
    import json

    from .recording import provenance
    from .rendering import probe_renderer
    from .suites import get_suite

    print(json.dumps({**provenance(get_suite(args.suite)), **probe_renderer()}, sort_keys=True))
    return 0


def upright_reference(args: argparse.Namespace) -> int:
    from .rendering import upright_reference as render_reference
    from .suites import get_suite

    suite = get_suite(args.suite)
    suite.validate_tasks([args.task])
    suite.validate_cameras([args.task], [args.camera])
    suite.quiet_warnings()
    image = render_reference(suite, args.task, args.seed, args.camera, args.size, args.render)
    try:
        args.out.write_bytes(image.tobytes())
    except OSError as error:
        raise UsageError(f"cannot write {args.out}: {error.strerror}") from None
    return 0
