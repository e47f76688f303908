"""The protobuf message classes, built at run time from a FileDescriptorSet.

The `.proto` files in `schemas/` are the single source of truth: the Rust build
compiles them (protox) into a binary FileDescriptorSet, embeds it, and hands it
to this recorder as `--descriptor-set FILE` (or `pvrkit schema export`). Building
the classes from that set, instead of from generated `_pb2` modules, means the
recorder cannot drift from the reader. A private descriptor pool keeps these
classes apart from any other copy of the same names (foxglove-schemas-protobuf
registers its own `foxglove.RawImage` in the default pool).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.message import DecodeError
from mcap_protobuf.schema import build_file_descriptor_set

#: Fully qualified names, as they appear in MCAP schema records (data/README.md).
STEP = "pvrkit.Step"
RAW_IMAGE = "foxglove.RawImage"


class SchemaError(Exception):
    """The descriptor set is missing, unreadable, or lacks a message we write."""


@dataclass(frozen=True)
class Schemas:
    """Message classes plus the bytes each MCAP schema record holds.

    `*_schema` is the FileDescriptorSet of the message's file and its transitive
    dependencies, built exactly as mcap-protobuf-support builds it, so that any
    MCAP reader can decode the messages from the file alone.
    """

    step: type
    raw_image: type
    step_schema: bytes
    raw_image_schema: bytes

    @classmethod
    def load(cls, path: str | Path) -> "Schemas":
        try:
            data = Path(path).read_bytes()
        except OSError as error:
            raise SchemaError(f"cannot read --descriptor-set {path}: {error.strerror}") from None
        try:
            file_set = descriptor_pb2.FileDescriptorSet.FromString(data)
            classes = message_factory.GetMessages(file_set.file, pool=descriptor_pool.DescriptorPool())
        except (DecodeError, TypeError, KeyError) as error:
            raise SchemaError(f"--descriptor-set {path} is not a valid FileDescriptorSet: {error}") from None
        missing = [name for name in (STEP, RAW_IMAGE) if name not in classes]
        if missing:
            raise SchemaError(
                f"--descriptor-set {path} lacks {', '.join(missing)} "
                f"(it has: {', '.join(sorted(classes)) or 'no messages'})"
            )
        step, raw_image = classes[STEP], classes[RAW_IMAGE]
        return cls(
            step=step,
            raw_image=raw_image,
            step_schema=build_file_descriptor_set(step).SerializeToString(),
            raw_image_schema=build_file_descriptor_set(raw_image).SerializeToString(),
        )
