"""Recorded files read back with the independent Python `mcap` reader.

Every message is decoded through the schema stored in the file itself
(mcap-protobuf-support's decoder factory), not through the recorder's classes,
and checked against data/README.md: layout, records and their order, topics,
message fields, times, metadata.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from conftest import SIZE, TASK
from mcap.reader import make_reader
from mcap.records import Chunk, Footer, Header, Metadata
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

EPISODE_KEYS = {
    "task",
    "env_name",
    "split",
    "seed",
    "cameras",
    "image_width",
    "image_height",
    "image_flip",
    "expert_policy",
    "max_steps",
    "post_success_steps",
    "render_quality",
    "render_settings",
    "env_dt",
    "metaworld_version",
    "mujoco_version",
    "gymnasium_version",
    "python_version",
    "pvrkit_version",
    "gl_backend",
    "egl_vendor",
    "gl_vendor",
    "gl_renderer",
    "gl_version",
    "recorder",
    "schema_version",
}
OUTCOME_KEYS = {"length", "success", "first_success_step"}
CAMERAS = ["corner", "behindGripper"]


def episode_files(archive: Path) -> list[Path]:
    return sorted(archive.glob("*/*/*.mcap"))


def test_layout(small_archive):
    files = [path.relative_to(small_archive).as_posix() for path in episode_files(small_archive)]
    assert files == [f"{TASK}/test/1000000.mcap", f"{TASK}/train/0.mcap"]
    assert not list(small_archive.rglob("*.partial"))


def test_record_order(small_archive):
    """Header, pvrkit.episode before the first chunk, pvrkit.outcome after the last one."""
    for path in episode_files(small_archive):
        with open(path, "rb") as stream:
            records = list(StreamReader(stream, emit_chunks=True).records)
        assert isinstance(records[0], Header) and records[0].profile == ""
        assert isinstance(records[-1], Footer)
        kinds = [(type(r).__name__, getattr(r, "name", None)) for r in records]
        chunks = [i for i, r in enumerate(records) if isinstance(r, Chunk)]
        metadata = {r.name: i for i, r in enumerate(records) if isinstance(r, Metadata)}
        assert chunks and all(records[i].compression == "zstd" for i in chunks), kinds
        assert metadata["pvrkit.episode"] < chunks[0] <= chunks[-1] < metadata["pvrkit.outcome"], kinds


def test_every_message_decodes(small_archive):
    for path in episode_files(small_archive):
        with open(path, "rb") as stream:
            reader = make_reader(stream, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            metadata = {record.name: record.metadata for record in reader.iter_metadata()}
            messages = list(reader.iter_decoded_messages(log_time_order=False))

        assert summary is not None and summary.statistics is not None
        assert summary.chunk_indexes and all(index.message_index_offsets for index in summary.chunk_indexes)
        assert {m.name for m in summary.metadata_indexes} == {"pvrkit.episode", "pvrkit.outcome"}
        assert summary.statistics.message_count == len(messages)
        for schema in summary.schemas.values():
            assert schema.encoding == "protobuf" and schema.name in {"foxglove.RawImage", "pvrkit.Step"}
        topics = {channel.topic: channel for channel in summary.channels.values()}
        assert set(topics) == {"/robot/step"} | {f"/camera/{c}/image" for c in CAMERAS}
        assert all(channel.message_encoding == "protobuf" for channel in topics.values())

        episode, outcome = metadata["pvrkit.episode"], metadata["pvrkit.outcome"]
        assert set(episode) == EPISODE_KEYS and set(outcome) == OUTCOME_KEYS
        # The renderer read from the GL context the frames came from; no pvrkit started this recorder.
        assert episode["gl_backend"] == "egl" and episode["egl_vendor"] and episode["gl_renderer"]
        assert not any(episode[key].startswith("unknown") for key in ("egl_vendor", "gl_vendor", "gl_renderer", "gl_version"))
        assert episode["pvrkit_version"] == "unknown (not started by pvrkit)"
        split, seed = path.parent.name, int(path.stem)
        assert episode["split"] == split and episode["seed"] == str(seed) and episode["task"] == TASK
        assert episode["env_name"] == f"{TASK}-v3" and episode["cameras"] == ",".join(CAMERAS)
        assert episode["image_width"] == episode["image_height"] == str(SIZE)
        assert episode["image_flip"] == "rotate180,none"
        assert episode["render_quality"] == "fast"
        assert episode["render_settings"] == '{"offsamples": 0, "shadowsize": 0}'
        assert episode["post_success_steps"] == "2" and episode["expert_policy"] == "SawyerDrawerOpenV3Policy"

        length = int(outcome["length"])
        assert len(messages) == length * (len(CAMERAS) + 1)
        steps = [proto for _, channel, _, proto in messages if channel.topic == "/robot/step"]
        assert [step.index for step in steps] == list(range(length))
        for _, channel, message, proto in messages:
            step = steps[message.sequence]
            nanos = round(step.sim_time * 1e9)
            assert message.log_time == message.publish_time == nanos
            if channel.topic == "/robot/step":
                assert len(proto.observation) == 39 and list(proto.proprio) == list(proto.observation[:4])
                assert len(proto.action) == 4 and all(-1.0 <= a <= 1.0 for a in proto.action)
            else:
                assert type(proto).DESCRIPTOR.full_name == "foxglove.RawImage"
                assert channel.topic == f"/camera/{proto.frame_id}/image"
                assert (proto.width, proto.height, proto.encoding, proto.step) == (SIZE, SIZE, "rgb8", 3 * SIZE)
                assert len(proto.data) == SIZE * SIZE * 3
                assert proto.timestamp.seconds * 10**9 + proto.timestamp.nanos == nanos

        # MetaWorld's reset advances the simulation; steps are env_dt apart.
        assert steps[0].sim_time > 0
        assert np.allclose(np.diff([s.sim_time for s in steps]), float(episode["env_dt"]))
        # Ends two steps after the first success.
        successes = [s.index for s in steps if s.success]
        assert outcome["success"] == "true" and successes
        assert outcome["first_success_step"] == str(successes[0]) and length == successes[0] + 3
