"""The archive directory: where each episode's file goes, and what a previous
run already left there.

Layout (data/README.md): `<archive>/<task>/<split>/<seed>.mcap`, splits `train`,
`test` and `failed`. A re-run skips complete files, so it must know their
outcome (a train seed counts towards the wanted successes only if its expert
succeeded): it reads the `pvrkit.outcome` metadata back through the summary's
metadata index, a few kilobytes per file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .episode_file import EPISODE_METADATA, OUTCOME_METADATA, PARTIAL_SUFFIX
from .errors import UsageError
from .suites import DEFAULT_SUITE

SPLITS = ("train", "test", "failed")
TRAIN_SEED_START = 0
TEST_SEED_START = 1_000_000

#: Metadata keys whose value must match between a re-run and the files it keeps,
#: or the archive would mix episodes recorded differently. A task name may
#: exist in two suites (MetaWorld's and Fetch's `push`), hence `suite`.
SETTINGS_KEYS = ("suite", "cameras", "image_width", "image_height", "max_steps", "post_success_steps", "render_quality")
#: The value of a settings key that a file (or the run's settings) leaves out.
SETTINGS_DEFAULTS = {"suite": DEFAULT_SUITE}


def episode_path(archive: Path, task: str, split: str, seed: int) -> Path:
    return archive / task / split / f"{seed}.mcap"


@dataclass(frozen=True)
class ExistingEpisode:
    path: Path
    split: str
    success: bool
    length: int
    size: int


def remove_stale_partials(archive: Path, tasks: list[str]) -> list[Path]:
    """Deletes the `.partial` files of an interrupted run; they are re-recorded."""
    removed = []
    for task in tasks:
        for split in SPLITS:
            for partial in sorted((archive / task / split).glob(f"*.mcap{PARTIAL_SUFFIX}")):
                partial.unlink(missing_ok=True)
                removed.append(partial)
    return removed


def scan(archive: Path, tasks: list[str], settings: dict[str, str]) -> dict[tuple[str, str, int], ExistingEpisode]:
    """The complete episodes already in the archive for `tasks`, keyed by
    (task, split, seed), where split is the directory holding the file.

    Raises UsageError if a file cannot be read or was recorded with settings
    other than this run's.
    """
    found = {}
    for task in tasks:
        for split in SPLITS:
            for path in sorted((archive / task / split).glob("*.mcap")):
                try:
                    seed = int(path.stem)
                except ValueError:
                    continue  # not an episode file (<seed>.mcap)
                episode, outcome = read_metadata(path)
                _check_settings(path, episode, settings)
                found[(task, split, seed)] = ExistingEpisode(
                    path=path,
                    split=split,
                    success=outcome.get("success") == "true",
                    length=int(outcome.get("length", "0")),
                    size=path.stat().st_size,
                )
    return found


def read_metadata(path: Path) -> tuple[dict[str, str], dict[str, str]]:
    """The `pvrkit.episode` and `pvrkit.outcome` metadata of a complete file."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    records = {}
    try:
        with open(path, "rb") as stream:
            for record in make_reader(stream).iter_metadata():
                records[record.name] = dict(record.metadata)
    except (OSError, McapError, ValueError, EOFError) as error:
        raise UsageError(f"{path} is not a readable episode file ({error}); delete it to record it again") from None
    missing = [name for name in (EPISODE_METADATA, OUTCOME_METADATA) if name not in records]
    if missing:
        raise UsageError(f"{path} lacks its {' and '.join(missing)} metadata; delete it to record it again")
    return records[EPISODE_METADATA], records[OUTCOME_METADATA]


def _check_settings(path: Path, episode: dict[str, str], settings: dict[str, str]) -> None:
    def setting(record: dict[str, str], key: str) -> str | None:
        return record.get(key, SETTINGS_DEFAULTS.get(key))

    differing = [key for key in SETTINGS_KEYS if setting(episode, key) != setting(settings, key)]
    if differing:
        detail = ", ".join(f"{key}={setting(episode, key)!r} (this run: {setting(settings, key)!r})" for key in differing)
        raise UsageError(
            f"{path} was recorded with other settings: {detail}; "
            "record into another --out directory or delete the old episodes"
        )
