"""`python -m pvrkit_collect check-tasks --suite S TASK...`: whether the suite
can record the tasks, for `pvrkit study check` (and `study run`), which checks
a whole study before any item runs. Exit 0: every task is known; 2: the
unknown ones, with the valid list, on stderr."""

from __future__ import annotations

from .errors import EXIT_OK
from .suites import DEFAULT_SUITE, SUITE_NAMES, get_suite


def add_parser(commands) -> None:
    parser = commands.add_parser("check-tasks", help="check task names against a suite's (pvrkit study check)")
    parser.add_argument("--suite", choices=SUITE_NAMES, default=DEFAULT_SUITE)
    parser.add_argument("tasks", nargs="+")
    parser.set_defaults(run=run)


def run(args) -> int:
    get_suite(args.suite).validate_tasks(args.tasks)  # a UsageError: exit 2, its message on stderr
    return EXIT_OK
