#!/usr/bin/env python
"""Success of a suite's scripted experts over a range of seeds, without rendering
(an episode's success does not depend on its frames): the figures of
python/collect/README.md, "Suites".

    .venv/bin/python bench/expert_success.py --suite fetch --tasks reach,push,pick-and-place \
        --seeds 100 [--first-seed 0] --max-steps 50

Seeds are the recorder's: train seeds count from 0, test seeds from 1000000.
"""

from __future__ import annotations

import argparse

import numpy as np

from pvrkit_collect.rendering import use_headless_gl
from pvrkit_collect.suites import SUITE_NAMES, expert_first_success, get_suite


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", choices=SUITE_NAMES, default="fetch")
    parser.add_argument("--tasks", default="reach,push,pick-and-place")
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=50)
    args = parser.parse_args()
    use_headless_gl()
    suite = get_suite(args.suite)
    tasks = args.tasks.split(",")
    suite.validate_tasks(tasks)
    suite.quiet_warnings()
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    print(f"| task | successes (seeds {seeds.start}-{seeds.stop - 1}, budget {args.max_steps}) | steps to success: mean | max | failed seeds |")
    print("|---|---|---|---|---|")
    for task in tasks:
        outcomes = {seed: expert_first_success(suite, task, seed, args.max_steps) for seed in seeds}
        steps = [n + 1 for n in outcomes.values() if n is not None]
        failed = [seed for seed, n in outcomes.items() if n is None]
        print(
            f"| {task} | {len(steps)}/{len(seeds)} | {np.mean(steps):.1f} | {max(steps)} | "
            f"{', '.join(map(str, failed)) or '-'} |"
        )


if __name__ == "__main__":
    main()
