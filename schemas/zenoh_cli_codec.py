"""A codec for the zenoh-cli package (PyPI): `zenoh subscribe --decoder msgpack` shows qspm's
MessagePack messages as one-line JSON, and `zenoh put --encoder msgpack -v '{...}'` sends
JSON text as MessagePack. Registered as the entry points `zenoh_cli.codecs.decoders` /
`zenoh_cli.codecs.encoders` named `msgpack` (pyproject.toml). Plain JSON (`--encoder json`)
needs no codec: the services read unlabelled JSON as JSON and answer in JSON."""

from __future__ import annotations

import json

import msgpack

from schemas.messages import JSON_WHITESPACE


def decode_msgpack(key: str, value: bytes) -> str:
    """MessagePack (or JSON) bytes -> one line of JSON."""
    if value.lstrip(JSON_WHITESPACE)[:1] == b"{":
        return json.dumps(json.loads(value))
    return json.dumps(msgpack.unpackb(value, raw=False, strict_map_key=False), default=repr)


def encode_msgpack(key: str, value: str) -> bytes:
    """JSON text -> MessagePack bytes."""
    return msgpack.packb(json.loads(value), use_bin_type=True)
