"""The flight log against Foxglove's maintained SDK (issue 22, part 3): each foxglove.* JSON Schema the log
writes (flight/log/schemas.py) field for field against foxglove-sdk's own message definitions (the
FileDescriptorSet each of its message types carries), and the shipped layout (docs/foxglove/) against the
generator it is built with (deploy/foxglove_layout.py, foxglove-sdk's typed layouts).

Why the schemas are checked and not imported: foxglove-sdk writes protobuf and reads nothing back, while the
flight log is JSON that dualtrack replay and the plots read; and its 54 MB wheel is not for a companion
computer's flight install. So the SDK is a dev dependency that keeps the hand-written schemas true."""

from __future__ import annotations

import json
import subprocess
import sys

import foxglove.messages as foxglove_messages  # the [dev] extra
import pytest
from google.protobuf import descriptor_pb2

from flight.log.schemas import foxglove_schemas
from tests.conftest import REPO

FD = descriptor_pb2.FieldDescriptorProto

NUMBER = {FD.TYPE_DOUBLE, FD.TYPE_FLOAT}
INTEGER = {
    FD.TYPE_INT32, FD.TYPE_INT64, FD.TYPE_UINT32, FD.TYPE_UINT64, FD.TYPE_FIXED32, FD.TYPE_FIXED64,
    FD.TYPE_SINT32, FD.TYPE_SINT64, FD.TYPE_SFIXED32, FD.TYPE_SFIXED64,
}  # fmt: skip
TIME_TYPES = {".google.protobuf.Timestamp": "time", ".google.protobuf.Duration": "duration"}


def sdk_messages(name: str) -> dict[str, object]:
    """Every message type of foxglove-sdk's definition of `name` (e.g. foxglove.PointCloud), by full name."""
    cls = getattr(foxglove_messages, name.split(".", 1)[1])
    files = descriptor_pb2.FileDescriptorSet.FromString(cls.get_schema().data)
    out = {}
    for f in files.file:
        for e in f.enum_type:
            out[f".{f.package}.{e.name}"] = {v.name: v.number for v in e.value}
        for m in f.message_type:
            out[f".{f.package}.{m.name}"] = m
            for nested in m.nested_type:
                out[f".{f.package}.{m.name}.{nested.name}"] = nested
            for e in m.enum_type:  # an enum's values, by name
                out[f".{f.package}.{m.name}.{e.name}"] = {v.name: v.number for v in e.value}
    return out


def check(schema: dict, message, types: dict, where: str) -> int:
    """Our JSON Schema `schema` against the SDK's `message`: the same fields, each of the matching JSON type;
    the number of fields checked."""
    props = schema.get("properties")
    assert props is not None, f"{where}: no properties"
    if not props:
        return 0  # a primitive the log never writes (arrows, models): named, its fields not spelt out
    fields = {f.name: f for f in message.field}
    assert set(props) == set(fields), (
        f"{where}: ours {sorted(set(props) - set(fields))}, theirs {sorted(set(fields) - set(props))}"
    )
    checked = 0
    for name, field in fields.items():
        ours, at = props[name], f"{where}.{name}"
        if field.label == FD.LABEL_REPEATED:
            assert ours.get("type") == "array", at
            ours = ours["items"]
        if field.type == FD.TYPE_MESSAGE:
            if field.type_name in TIME_TYPES:
                assert ours.get("title") == TIME_TYPES[field.type_name] and set(ours["properties"]) == {
                    "sec",
                    "nsec",
                }, at
            else:
                assert ours.get("title") == field.type_name.lstrip("."), at
                checked += check(ours, types[field.type_name], types, at)
        elif field.type in NUMBER:
            assert ours.get("type") == "number", at
        elif field.type == FD.TYPE_ENUM:  # the same names for the same numbers
            assert {o["title"]: o["const"] for o in ours["oneOf"]} == types[field.type_name], at
        elif field.type in INTEGER:
            assert ours.get("type") == "integer", at
        elif field.type in (FD.TYPE_STRING, FD.TYPE_BYTES):
            assert ours.get("type") == "string", at
        elif field.type == FD.TYPE_BOOL:
            assert ours.get("type") == "boolean", at
        else:
            raise AssertionError(f"{at}: an unexpected field type {field.type}")
        checked += 1
    return checked


@pytest.mark.parametrize("name", sorted(foxglove_schemas()))
def test_each_foxglove_schema_the_log_writes_is_the_sdks(name):
    types = sdk_messages(name)
    assert check(foxglove_schemas()[name], types[f".{name}"], types, name) >= 3


def test_the_shipped_layout_is_what_its_generator_builds():
    result = subprocess.run(
        [sys.executable, str(REPO / "deploy" / "foxglove_layout.py"), "--check"], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stdout + result.stderr
    layout = json.loads((REPO / "docs" / "foxglove" / "dualtrack-flight.json").read_text())
    assert layout["content"]["direction"] == "row"
