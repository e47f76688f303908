"""Writing one episode as one MCAP file, exactly as data/README.md specifies.

Layout of a file, in order: header, the `pvrkit.episode` metadata record,
zstd chunks (schemas, channels, then each step's camera frames and
`/robot/step` message, with their message indexes after each chunk), the
`pvrkit.outcome` metadata record, the summary (schemas, channels, statistics,
chunk and metadata indexes, summary offsets) and the footer.

The file is written as `<seed>.mcap.partial`, flushed and fsynced, then renamed
to `<seed>.mcap` (and the directory fsynced), so a file under its final name is
always complete and a killed recorder leaves at most a `.partial` behind.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from . import RECORDER
from .schemas import RAW_IMAGE, STEP, Schemas
from .suites import PROPRIO_DIM
from .writing import Write, fsync_directory

EPISODE_METADATA = "pvrkit.episode"
OUTCOME_METADATA = "pvrkit.outcome"
STEP_TOPIC = "/robot/step"
PARTIAL_SUFFIX = ".partial"

#: Uncompressed bytes per chunk: 4 MiB holds ~27 frames at 224x224. Each chunk
#: is compressed on its own, and consecutive frames are much alike, so longer
#: chunks compress better: measured on a 224x224 episode (zstd level 3, the mcap
#: library's), 16.0 kB per frame with 1 MiB chunks, 12.5 kB with 4 MiB, 11.4 kB
#: with 16 MiB, at the same speed. 4 MiB keeps most of the gain while a reader
#: decompresses little to reach any one step.
CHUNK_SIZE = 4 * 1024 * 1024


def camera_topic(camera: str) -> str:
    return f"/camera/{camera}/image"


def partial_path(path: Path) -> Path:
    return path.with_name(path.name + PARTIAL_SUFFIX)


def time_ns(sim_time: float) -> int:
    """A message's log and publish time: simulation time in nanoseconds."""
    return round(sim_time * 1e9)


class StepEncoder:
    """Serialises a step's messages: one `foxglove.RawImage` per camera and a `pvrkit.Step`."""

    def __init__(self, schemas: Schemas, image_size: int):
        self._schemas = schemas
        self._size = image_size

    def frame(self, camera: str, nanos: int, frame: np.ndarray) -> bytes:
        """A `foxglove.RawImage` (rgb8, rows top to bottom) of one upright frame."""
        image = self._schemas.raw_image(
            frame_id=camera,
            width=self._size,
            height=self._size,
            encoding="rgb8",
            step=3 * self._size,
            data=frame.tobytes(),
        )
        image.timestamp.seconds, image.timestamp.nanos = divmod(nanos, 1_000_000_000)
        return image.SerializeToString()

    def step(
        self,
        index: int,
        sim_time: float,
        observation: np.ndarray,
        action: np.ndarray,
        reward: float,
        success: bool,
        info: dict[str, float],
        truncated: bool,
    ) -> bytes:
        """A `pvrkit.Step`: `observation` is the suite's (proprio first), `info`
        the `StepInfo` fields the suite fills."""
        observed = observation.tolist()
        step = self._schemas.step(
            index=index,
            sim_time=sim_time,
            observation=observed,
            proprio=observed[:PROPRIO_DIM],
            action=action.tolist(),
            reward=reward,
            success=success,
            truncated=truncated,
        )
        for key, value in info.items():
            setattr(step.info, key, value)
        return step.SerializeToString()


class EpisodeWriter:
    """One episode file. Use as a context manager: leaving it without `commit()`
    (an exception) closes and deletes the partial file."""

    def __init__(self, path: Path, schemas: Schemas, cameras: list[str], episode: dict[str, str]):
        self.path = Path(path)
        self.partial = partial_path(self.path)
        self._committed = False
        self._write = Write(self.path)
        self._file = open(self.partial, "wb")
        try:
            self._mcap = Writer(self._file, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
            self._mcap.start(profile="", library=f"{RECORDER}; {LIBRARY_IDENTIFIER}")
            # Metadata records go straight to the stream (messages wait in the
            # chunk being built), so written now it precedes every chunk;
            # flushing puts it in the file even if the recorder dies next.
            self._mcap.add_metadata(EPISODE_METADATA, episode)
            self._file.flush()
            image_schema = self._mcap.register_schema(RAW_IMAGE, SchemaEncoding.Protobuf, schemas.raw_image_schema)
            step_schema = self._mcap.register_schema(STEP, SchemaEncoding.Protobuf, schemas.step_schema)
            self._cameras = [
                (camera, self._mcap.register_channel(camera_topic(camera), MessageEncoding.Protobuf, image_schema))
                for camera in cameras
            ]
            self._step_channel = self._mcap.register_channel(STEP_TOPIC, MessageEncoding.Protobuf, step_schema)
        except BaseException:
            self._discard()
            raise

    def __enter__(self) -> "EpisodeWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self._committed:
            self._discard()

    def write_step(self, index: int, nanos: int, frames: list[bytes], step: bytes) -> None:
        """Adds step `index`: one encoded frame per camera, then its Step message."""
        for (_, channel), frame in zip(self._cameras, frames):
            self._mcap.add_message(channel, log_time=nanos, publish_time=nanos, sequence=index, data=frame)
        self._mcap.add_message(self._step_channel, log_time=nanos, publish_time=nanos, sequence=index, data=step)

    def commit(self, outcome: dict[str, str]) -> int:
        """Writes the outcome, summary and footer, makes the file durable and
        gives it its final name. Returns its size in bytes."""
        # Metadata records bypass the chunk being built, so close that chunk
        # first: the outcome must follow every message in the file.
        self._mcap.flush()
        self._file.flush()
        self._write.reached("during-write")
        self._mcap.add_metadata(OUTCOME_METADATA, outcome)
        self._mcap.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        size = self._file.tell()
        self._file.close()
        self._write.reached("before-rename")
        os.replace(self.partial, self.path)
        fsync_directory(self.path.parent)
        self._write.reached("after-rename")
        self._committed = True
        return size

    def _discard(self) -> None:
        self._file.close()
        self.partial.unlink(missing_ok=True)

