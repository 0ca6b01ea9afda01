"""Decoding Foxglove protobuf messages with the schema that came with them (an MCAP schema record, or a
channel advertised by the WebSocket server): the FileDescriptorSet is loaded into a fresh pool and the message
class is built from it, so nothing of the writer's own code is used to read its output."""

from __future__ import annotations

from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory


class ProtobufDecoder:
    def __init__(self) -> None:
        self._classes: dict[tuple[str, bytes], Any] = {}

    def message_class(self, schema_name: str, descriptor_set: bytes) -> Any:
        key = (schema_name, descriptor_set)
        if key not in self._classes:
            fds = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
            pool = descriptor_pool.DescriptorPool()
            for fd in fds.file:
                pool.Add(fd)
            self._classes[key] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))
        return self._classes[key]

    def decode(self, schema_name: str, descriptor_set: bytes, data: bytes) -> Any:
        return self.message_class(schema_name, descriptor_set).FromString(data)
