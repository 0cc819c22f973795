"""CAN frames: DBC coding, saturation at the DBC range, CRC and counter."""
import can
import cantools
import pytest
from hypothesis import given, settings, strategies as st

from hil.frames import DBC_PATH, FEEDBACK_ID, SYNC_ID, TORQUE_ID, FrameCodec, answered_step, counter_delta, crc8

codec = FrameCodec()


def test_crc8_is_sae_j1850():
    # the catalogued check value of CRC-8/SAE-J1850 over "123456789"
    from crc import Calculator, Crc8

    ref = Calculator(Crc8.SAEJ1850)
    assert ref.checksum(b"123456789") == 0x4B
    # the project's table version equals the reference on random frames
    import random

    rnd = random.Random(1)
    for _ in range(500):
        fid, data = rnd.randrange(0x800), bytes(rnd.randrange(256) for _ in range(8))
        assert crc8(fid, data) == ref.checksum(fid.to_bytes(2, "little") + data[:7])
    # the frame CRC covers the id: the same data under another id differs
    assert crc8(TORQUE_ID, bytes(7)) != crc8(FEEDBACK_ID, bytes(7))


def test_dbc_is_readable_by_plain_cantools():
    db = cantools.database.load_file(str(DBC_PATH))
    assert {m.frame_id: m.name for m in db.messages} == {SYNC_ID: "Sync", TORQUE_ID: "TorqueCommand",
                                                          FEEDBACK_ID: "WheelFeedback"}
    msg = codec.torque_command(1.5, -2.25, enable=True, step=7)
    plain = db.decode_message(msg.arbitration_id, msg.data)
    assert plain["tau_L"] == pytest.approx(1.5) and plain["tau_R"] == pytest.approx(-2.25)
    assert plain["enable"] == 1 and plain["step"] == 7


@given(st.floats(-10.4, 10.4), st.floats(-10.4, 10.4), st.booleans(), st.integers(0, 100_000))
def test_torque_roundtrip_within_one_lsb(tau_L, tau_R, enable, step):
    dec = codec.decode(codec.torque_command(tau_L, tau_R, enable=enable, step=step))
    assert dec.name == "TorqueCommand" and dec.crc_ok
    assert abs(dec.signals["tau_L"] - tau_L) <= 0.5e-5 + 1e-12
    assert abs(dec.signals["tau_R"] - tau_R) <= 0.5e-5 + 1e-12
    assert dec.signals["enable"] == int(enable) and dec.signals["step"] == step % 4096


@given(st.floats(10.5, 1e9) | st.floats(-1e9, -10.5))
def test_out_of_range_torque_saturates_at_the_dbc_range(tau):
    dec = codec.decode(codec.torque_command(tau, 0.0, enable=True, step=0))
    limit = 10.48575 if tau > 0 else -10.48576
    assert dec.signals["tau_L"] == pytest.approx(limit)


@given(st.floats(-800, 800), st.floats(-800, 800), st.integers(0, 15), st.booleans(), st.booleans())
def test_feedback_roundtrip(oL, oR, counter, timeout, disabled):
    dec = codec.decode(codec.wheel_feedback(oL, oR, counter=counter, fault_timeout=timeout, fault_disabled=disabled))
    assert dec.crc_ok and abs(dec.signals["omega_L"] - oL) <= 0.5e-4 + 1e-9
    assert abs(dec.signals["omega_R"] - oR) <= 0.5e-4 + 1e-9
    assert dec.signals["fault_timeout"] == int(timeout) and dec.signals["fault_disabled"] == int(disabled)


@given(st.integers(0, 55), st.integers(0, 7))
def test_any_single_bit_flip_fails_the_crc(byte_bit, _):
    msg = codec.torque_command(1.0, 2.0, enable=True, step=3)
    data = bytearray(msg.data)
    data[byte_bit // 8] ^= 1 << (byte_bit % 8)
    msg.data = data
    assert not codec.decode(msg).crc_ok


def test_sync_carries_step_and_time():
    dec = codec.decode(codec.sync(123456, 1234.56))
    assert dec.signals["step"] == 123456 and dec.signals["sim_time_us"] == 1234560000


def test_answered_step_unwraps_the_12_bit_echo():
    assert codec.step_modulo == 4096  # from the DBC: TorqueCommand.step is 12 bits
    assert answered_step(5000, 5000 % 4096, 4096) == 5000
    assert answered_step(5000, 4990 % 4096, 4096) == 4990  # 10 steps late: a 4-bit counter said +6
    assert answered_step(4100, 4095, 4096) == 4095  # across the wrap
    assert answered_step(5000, 5001 % 4096, 4096) == 5001 - 4096  # "ahead" is 4095 behind


def test_counter_delta():
    assert counter_delta(None, 5) == 1
    assert counter_delta(15, 0) == 1
    assert counter_delta(3, 3) == 0
    assert counter_delta(3, 6) == 3
    assert counter_delta(3, 2) == 15  # an older frame


def test_unknown_or_short_frame_is_not_decoded():
    import can

    assert codec.decode(can.Message(arbitration_id=0x7FF, data=bytes(8))) is None
    assert codec.decode(can.Message(arbitration_id=TORQUE_ID, data=bytes(3))) is None


reference = FrameCodec(reference=True)
_DB = cantools.database.load_file(str(DBC_PATH))


def _random_values(m, data):
    values = {}
    for sig in m.signals:
        if sig.scale == 1 and sig.offset == 0:
            values[sig.name] = data.draw(st.integers(int(sig.minimum), int(sig.maximum)), sig.name)
        else:  # beyond the range too: both saturate at it
            span = sig.maximum - sig.minimum
            values[sig.name] = data.draw(st.floats(sig.minimum - span, sig.maximum + span), sig.name)
    return values


@settings(deadline=None)
@given(st.sampled_from(["Sync", "TorqueCommand", "WheelFeedback"]), st.data())
def test_the_generated_codec_equals_cantools_bit_for_bit(name, data):
    m = _DB.get_message_by_name(name)
    values = _random_values(m, data)
    clipped = {k: min(max(v, m.get_signal_by_name(k).minimum), m.get_signal_by_name(k).maximum)
               for k, v in values.items()}
    fast = codec.encode(m.frame_id, values)
    assert type(codec.codecs[m.frame_id]).__name__ == "_GeneratedCodec"
    assert fast == reference.encode(m.frame_id, values)
    clipped.pop("crc", None)  # the codec sets it
    plain = m.encode({**clipped, **({"crc": 0} if "crc" in values else {})}, strict=False)
    if "crc" in values:
        assert fast[:7] == plain[:7] and fast[7] == crc8(m.frame_id, fast)
    else:
        assert fast == plain
    msg = can.Message(arbitration_id=m.frame_id, data=fast, is_extended_id=False)
    assert codec.decode(msg) == reference.decode(msg)
    raw = bytes(data.draw(st.binary(min_size=m.length, max_size=m.length), "raw"))
    msg = can.Message(arbitration_id=m.frame_id, data=raw, is_extended_id=False)
    got, want = codec.decode(msg), reference.decode(msg)
    assert got == want and got.signals == m.decode(raw, decode_choices=False)
    assert all(type(got.signals[k]) is type(v) for k, v in want.signals.items())  # int stays int


# Layouts the project's DBC does not have (yet): the generator reads them from the DBC
_OTHER_DBC = """VERSION ""
BU_: A B
BO_ 273 Other: 8 A
 SG_ speed : 7|16@0- (0.01,-5) [-300|300] "m/s" B
 SG_ mode : 23|3@0+ (1,2) [2|9] "" B
 SG_ temp : 20|13@0+ (0.5,-40) [-40|4055.5] "C" B
 SG_ step : 39|24@0+ (1,0) [0|16777215] "" B
 SG_ flag : 63|1@0+ (1,0) [0|1] "" B
BO_ 274 Little: 6 A
 SG_ a : 3|11@1- (0.25,1.5) [-250|250] "" B
 SG_ b : 14|20@1+ (1e-3,0) [0|1048.575] "" B
 SG_ c : 34|9@1+ (1,-100) [-100|411] "" B
 SG_ d : 43|5@1- (1,0) [-16|15] "" B
"""


@settings(deadline=None)
@given(st.sampled_from(["Other", "Little"]), st.data())
def test_the_generator_follows_any_integer_layout_of_a_dbc(tmp_path_factory, name, data):
    path = tmp_path_factory.getbasetemp() / "other.dbc"
    if not path.exists():
        path.write_text(_OTHER_DBC)
    db = cantools.database.load_file(str(path))
    m = db.get_message_by_name(name)
    from hil.frames import _GeneratedCodec

    gen = _GeneratedCodec(m)
    values = _random_values(m, data)
    clipped = {k: min(max(v, m.get_signal_by_name(k).minimum), m.get_signal_by_name(k).maximum)
               for k, v in values.items()}
    assert gen.encode(**values) == m.encode(clipped, strict=False)
    raw = bytes(data.draw(st.binary(min_size=m.length, max_size=m.length), "raw"))
    assert gen.decode(raw) == (m.decode(raw, decode_choices=False), True)


def test_the_cantools_path_is_selectable(monkeypatch):
    monkeypatch.setenv("DDMR_HIL_CAN_CODEC", "cantools")
    c = FrameCodec()
    assert c.reference and all(type(x).__name__ == "_CantoolsCodec" for x in c.codecs.values())
    monkeypatch.setenv("DDMR_HIL_CAN_CODEC", "fast")
    with pytest.raises(ValueError, match="DDMR_HIL_CAN_CODEC"):
        FrameCodec()


def test_an_extended_frame_with_a_dbc_id_is_another_frame():
    codec = FrameCodec()
    std = codec.torque_command(1.0, -1.0, enable=True, step=3)
    ext = can.Message(arbitration_id=TORQUE_ID, data=std.data, is_extended_id=True)
    assert codec.decode(std) is not None
    assert codec.decode(ext) is None  # 29-bit 0x110 is not the DBC's 11-bit TorqueCommand


def test_repeated_decodes_follow_the_bytes():
    codec = FrameCodec()
    a = codec.torque_command(1.0, -1.0, enable=True, step=3)
    b = codec.torque_command(-2.0, 0.5, enable=False, step=4)
    first = codec.decode(a)
    assert codec.decode(can.Message(arbitration_id=TORQUE_ID, data=bytes(a.data), is_extended_id=False)) == first
    got_b = codec.decode(b)
    assert got_b.signals["step"] == 4 and got_b.signals["enable"] == 0
    assert got_b.signals["tau_L"] == pytest.approx(-2.0, abs=1e-3) and got_b.signals["tau_R"] == pytest.approx(0.5, abs=1e-3)
    assert codec.decode(a).signals == first.signals  # back to a's bytes: a's values
    corrupt = bytearray(a.data)
    corrupt[0] ^= 0x01
    assert codec.decode(can.Message(arbitration_id=TORQUE_ID, data=bytes(corrupt), is_extended_id=False)).crc_ok is False


def test_cycle_times_and_e2e_layout_come_from_the_dbc_attributes():
    from hil.frames import COUNTER_MODULO, E2ELayout

    codec = FrameCodec()
    assert codec.cycle_times == {SYNC_ID: 0.01, TORQUE_ID: 0.01, FEEDBACK_ID: 0.01}
    assert codec.e2e[FEEDBACK_ID] == E2ELayout("P01", "counter", "crc", COUNTER_MODULO, 7)
    # TorqueCommand's sequence is the answered Sync's step, 12 bits of it
    assert codec.e2e[TORQUE_ID] == E2ELayout("P01", "step", "crc", codec.step_modulo, 7)
    assert codec.step_modulo == 4096
    assert SYNC_ID not in codec.e2e


def test_a_dbc_whose_e2e_layout_the_codec_cannot_code_is_refused(tmp_path):
    text = DBC_PATH.read_text().replace('BA_ "E2ECRCSignal" BO_ 288 "crc";', 'BA_ "E2ECRCSignal" BO_ 288 "omega_L";')
    (tmp_path / "bad.dbc").write_text(text)
    with pytest.raises(ValueError, match="WheelFeedback: E2E layout"):
        FrameCodec(tmp_path / "bad.dbc")


def _dbc_by_hand(text: str) -> dict:
    """Frame ids by name and signal lengths, read from the DBC's text with a regex: an
    independent reading of what hil.frames takes from it through cantools."""
    import re

    ids = {name: int(fid) for fid, name in re.findall(r"^BO_ (\d+) (\w+):", text, re.M)}
    lengths = {}
    for block in re.split(r"^BO_ ", text, flags=re.M)[1:]:
        name = block.split()[1].rstrip(":")
        for sig, length in re.findall(r"SG_ (\w+) : \d+\|(\d+)@", block):
            lengths[name, sig] = int(length)
    starts = {(b.split()[1].rstrip(":"), s): int(st) for b in re.split(r"^BO_ ", text, flags=re.M)[1:]
              for s, st in re.findall(r"SG_ (\w+) : (\d+)\|", b)}
    return {"ids": ids, "lengths": lengths, "starts": starts}


def test_frame_ids_counter_moduli_and_crc_byte_are_the_dbcs():
    import hil.frames as frames

    dbc = _dbc_by_hand(DBC_PATH.read_text())
    assert (SYNC_ID, TORQUE_ID, FEEDBACK_ID) == (dbc["ids"]["Sync"], dbc["ids"]["TorqueCommand"],
                                                 dbc["ids"]["WheelFeedback"]) == (0x080, 0x110, 0x120)
    assert frames.COUNTER_MODULO == 2 ** dbc["lengths"]["WheelFeedback", "counter"] == 16
    assert frames.STEP_MODULO == 2 ** dbc["lengths"]["TorqueCommand", "step"] == codec.step_modulo
    assert frames.CRC_BYTE == dbc["starts"]["WheelFeedback", "crc"] // 8 == dbc["starts"]["TorqueCommand", "crc"] // 8


def test_an_edited_dbc_gives_other_ids_moduli_and_crc_byte(tmp_path):
    from hil.frames import wire_constants

    text = (DBC_PATH.read_text().replace("BO_ 128 Sync", "BO_ 129 Sync").replace(" 128 ", " 129 ")
            .replace("SG_ counter : 48|4@1+ (1,0) [0|15]", "SG_ counter : 48|3@1+ (1,0) [0|7]")
            .replace("SG_ step : 44|12@1+ (1,0) [0|4095]", "SG_ step : 44|10@1+ (1,0) [0|1023]"))
    (tmp_path / "edited.dbc").write_text(text)
    got = wire_constants(tmp_path / "edited.dbc")
    assert (got.sync_id, got.torque_id, got.feedback_id) == (129, 0x110, 0x120)
    assert (got.counter_modulo, got.step_modulo, got.crc_byte) == (8, 1024, 7)
    # a 7-byte frame with the CRC in byte 6: the CRC covers bytes 0..5, as the DBC says
    short = (DBC_PATH.read_text().replace("BO_ 272 TorqueCommand: 8", "BO_ 272 TorqueCommand: 7")
             .replace("BO_ 288 WheelFeedback: 8", "BO_ 288 WheelFeedback: 7")
             .replace("SG_ crc : 56|8@1+", "SG_ crc : 48|8@1+")
             .replace("SG_ step : 44|12@1+ (1,0) [0|4095]", "SG_ step : 44|4@1+ (1,0) [0|15]")
             .replace("SG_ counter : 48|4@1+", "SG_ counter : 44|4@1+")
             .replace("SG_ fault_timeout : 52|", "SG_ fault_timeout : 40|")
             .replace("SG_ fault_disabled : 53|", "SG_ fault_disabled : 41|")
             .replace("SG_ fault_bad_command : 54|", "SG_ fault_bad_command : 42|")
             .replace("SG_ fault_saturated : 55|", "SG_ fault_saturated : 43|")
             .replace("SG_ omega_L : 0|24@1-", "SG_ omega_L : 0|20@1-").replace("SG_ omega_R : 24|24@1-", "SG_ omega_R : 20|20@1-"))
    (tmp_path / "short.dbc").write_text(short)
    assert wire_constants(tmp_path / "short.dbc").crc_byte == 6


def test_a_dbc_without_a_frame_the_code_needs_names_file_message_and_what_it_has(tmp_path):
    from ddmr_errors import UserError
    from hil.frames import wire_constants

    (tmp_path / "renamed.dbc").write_text(DBC_PATH.read_text().replace("BO_ 128 Sync:", "BO_ 128 Synch:"))
    with pytest.raises(UserError) as e:
        wire_constants(tmp_path / "renamed.dbc")
    assert str(e.value).startswith(f"{tmp_path / 'renamed.dbc'}: BO_ = 'Sync': no such message")
    assert "Synch" in str(e.value)
    no_e2e = DBC_PATH.read_text().replace('BA_ "E2EProfile" BO_ 288 "P01";', "")
    (tmp_path / "no_e2e.dbc").write_text(no_e2e)
    with pytest.raises(UserError, match=r"WheelFeedback\.E2EProfile = '': the frame needs E2E protection"):
        wire_constants(tmp_path / "no_e2e.dbc")
