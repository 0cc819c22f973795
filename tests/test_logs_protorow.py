"""logs.protorow: the struct-packed rows are protobuf messages the runtime reads back as written."""
from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from logs.protorow import RowCodec, message_name

KINDS = {"t": float, "step": int, "ok": bool, "name": str, "x": float, "note": str}
VALUES = {float: st.floats(allow_nan=False, allow_infinity=False), int: st.integers(-2**63, 2**63 - 1),
          bool: st.booleans(), str: st.text(max_size=300)}


@settings(max_examples=200, deadline=None)
@given(st.fixed_dictionaries({k: VALUES[v] for k, v in KINDS.items()}))
def test_pack_is_a_protobuf_message_of_the_row(row):
    codec = RowCodec("ddmr_hil.Row", KINDS)
    data = codec.pack(row)
    parsed = codec.message_class.FromString(data)  # the protobuf runtime, not our decoder
    assert {f.name: v for f, v in parsed.ListFields()} == row
    assert codec.decode(data) == row
    assert codec.decode(codec.encode(row)) == row  # the runtime's own bytes (field-number order) too


@settings(max_examples=100, deadline=None)
@given(st.dictionaries(st.sampled_from(sorted(KINDS)), st.none()).flatmap(
    lambda keys: st.fixed_dictionaries({k: VALUES[KINDS[k]] for k in keys})))
def test_a_row_with_fields_left_out_reads_back_without_them(row):
    codec = RowCodec("ddmr_hil.Row", KINDS)
    assert codec.decode(codec.encode(row)) == row


def test_nonfinite_floats_read_back_as_none_like_json_null():
    codec = RowCodec("ddmr_hil.Row", {"a": float, "b": float, "s": str})
    for data in (codec.pack({"a": math.nan, "b": math.inf, "s": "x"}), codec.encode({"a": math.nan, "b": -math.inf})):
        row = codec.decode(data)
        assert row["a"] is None and row["b"] is None


def test_schema_round_trip_and_names():
    codec = RowCodec(message_name("/can/TorqueCommand"), {"t": float, "counter": int})
    assert codec.full_name == "ddmr_hil.CanTorqueCommand"
    again = RowCodec.from_schema(codec.full_name, codec.schema_data)
    assert again.kinds == codec.kinds
    assert again.json_schema()["properties"] == {"t": {"type": "number"}, "counter": {"type": "integer"}}
    assert message_name("/mavlink/ODOMETRY") == "ddmr_hil.MavlinkODOMETRY"
    assert message_name("/2x") == "ddmr_hil.T2x"
