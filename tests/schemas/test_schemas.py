"""The schemas' edge: a refused payload still names its own request where it can."""

from __future__ import annotations

import json

import msgpack
from hypothesis import given
from hypothesis import strategies as st

from schemas.messages import JSON, MSGPACK, ResetRequest, SchemaError, decode, request_id_of

IDS = st.from_regex(r"\A[A-Za-z0-9_.:-]{1,64}\Z")
INT64 = st.integers(-(2**63), 2**63 - 1)  # what MessagePack can carry
JUNK = st.one_of(INT64, st.text(max_size=8), st.lists(INT64, max_size=3), st.none())


@given(request_id=IDS, strategy=st.text(max_size=12).filter(lambda s: s not in ("paper", "synchronized")), junk=JUNK)
def test_a_refused_reset_keeps_its_well_formed_request_id(request_id, strategy, junk):
    body = {"request_id": request_id, "strategy": strategy, "target": junk}
    for data, mime in ((json.dumps(body).encode(), JSON), (msgpack.packb(body), MSGPACK)):
        try:
            decode(data, ResetRequest, mime)
        except SchemaError:
            pass
        else:
            raise AssertionError("the payload should have been refused")
        assert request_id_of(data, mime) == request_id


@given(payload=st.one_of(st.binary(max_size=40), st.builds(lambda v: json.dumps({"request_id": v}).encode(), JUNK)))
def test_no_request_id_is_invented(payload):
    got = request_id_of(payload, JSON)
    assert got is None or (isinstance(got, str) and json.loads(payload)["request_id"] == got)
    assert request_id_of(json.dumps({"request_id": "x" * 65}).encode(), JSON) is None
    assert request_id_of(json.dumps({"request_id": "no spaces"}).encode(), JSON) is None
