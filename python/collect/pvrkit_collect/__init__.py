"""pvrkit's recorder: MetaWorld expert rollouts into an MCAP archive.

The archive format is specified in data/README.md; this package writes it and
the Rust side (`pvrkit archive ...`) reads it. `python -m pvrkit_collect` is the
entry point; `pvrkit record` calls it.
"""

__version__ = "0.1.0"

#: Recorder name and version, as written to each episode's `recorder` metadata.
RECORDER = f"pvrkit-collect {__version__}"

#: Version of the archive format in data/README.md (`schema_version` metadata).
SCHEMA_VERSION = "1"

#: Set by `pvrkit` (src/python.rs) for every Python it runs: its own version.
PVRKIT_VERSION_ENV = "PVRKIT_VERSION"
