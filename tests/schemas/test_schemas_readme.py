"""Every example payload in docs/protocol.md decodes with the Struct its heading names (an
outside client is written from that page alone), and encodes back to the same message."""

from __future__ import annotations

import re

import pytest

from schemas import messages
from schemas.messages import JSON, decode, encode
from tests.conftest import REPO

TEXT = (REPO / "docs" / "protocol.md").read_text()
EXAMPLES = re.findall(r"^### `[^`]+` \([^,]+, (\w+)[^)]*\)\n(?:.*?\n)*?```json\n(.*?)\n```", TEXT, flags=re.M)


def test_the_readme_has_an_example_per_message():
    names = {name for name, _ in EXAMPLES}
    assert {"OperatingState", "MoveJp", "PlanRequestMsg", "PlanReply", "ResetRequest", "ResetStatus"} <= names


@pytest.mark.parametrize(("name", "payload"), EXAMPLES, ids=[n for n, _ in EXAMPLES])
def test_each_example_decodes_and_round_trips(name, payload):
    kind = getattr(messages, name)
    msg = decode(payload.encode(), kind, JSON)
    assert decode(encode(msg, JSON), kind, JSON) == msg
