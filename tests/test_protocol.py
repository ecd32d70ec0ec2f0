"""The wire codec: CRCs, framing, the streaming decoder, payload layouts, chunking."""

from __future__ import annotations

import dataclasses
import struct
import zlib

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mpitof.errors import ProtocolError
from mpitof.protocol import (
    HEADER_SIZE,
    MAX_PACKET_BYTES,
    MAX_PAYLOAD_BYTES,
    REPLY_PAYLOADS,
    REQUEST_PAYLOADS,
    SYNC,
    TRAILER_SIZE,
    ChunkReply,
    DamagedPacket,
    Decoder,
    ErrorCode,
    ErrorReply,
    FrameAssembler,
    FrameHeader,
    IdentifyReply,
    Packet,
    PacketType,
    chunk_bounds,
    chunk_count,
    crc16_ccitt,
    encode_packet,
    parse_header,
    reply_type,
    split_frame,
)
from mpitof.protocol.messages import _Fixed

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

packet_types = st.sampled_from(list(PacketType))
seqs = st.integers(0, 0xFFFF)
small_payloads = st.binary(max_size=300)


def packets(payload=small_payloads):
    return st.builds(Packet, type=packet_types, seq=seqs, payload=payload)


def decode_all(data: bytes, splits: list[int] | None = None) -> tuple[list, Decoder]:
    decoder = Decoder()
    out = []
    pos = 0
    for cut in sorted(splits or []):
        out += decoder.feed(data[pos:cut])
        pos = cut
    out += decoder.feed(data[pos:])
    return out, decoder


def valid(items):
    return [p for p in items if isinstance(p, Packet)]


# -- CRCs and the header ---------------------------------------------------------------


def test_crc_check_values():
    assert crc16_ccitt(b"123456789") == 0x29B1
    assert zlib.crc32(b"123456789") == 0xCBF43926


def test_identify_request_bytes():
    # Spelled out in docs/protocol.md, section 13.
    assert encode_packet(PacketType.IDENTIFY, 1) == bytes.fromhex("a55a 0101 0100 0000 f57f d1c37743")


def test_header_layout():
    raw = encode_packet(PacketType.READ_CHUNK, 0x1234, b"abc")
    sync, version, ptype, seq, length, hcrc = struct.unpack_from("<2sBBHHH", raw)
    assert (sync, version, ptype, seq, length) == (SYNC, 1, 0x09, 0x1234, 3)
    assert hcrc == crc16_ccitt(raw[:8])
    assert struct.unpack_from("<I", raw, len(raw) - 4)[0] == zlib.crc32(raw[:-4])
    assert len(raw) == HEADER_SIZE + 3 + TRAILER_SIZE


def test_encode_refuses_out_of_range_fields():
    with pytest.raises(ProtocolError, match="exceeds the maximum of 61440"):
        encode_packet(PacketType.READ_CHUNK_REPLY, 1, bytes(MAX_PAYLOAD_BYTES + 1))
    with pytest.raises(ProtocolError, match="sequence number 65536"):
        encode_packet(PacketType.STATUS, 0x10000)
    with pytest.raises(ProtocolError, match="packet type 256"):
        encode_packet(256, 1)
    encode_packet(PacketType.READ_CHUNK_REPLY, 1, bytes(MAX_PAYLOAD_BYTES))  # the limit itself is fine


def test_bogus_length_is_rejected_without_waiting():
    raw = bytearray(encode_packet(PacketType.STATUS, 7, bytes(4)))
    raw[6:8] = (60000).to_bytes(2, "little")  # length corrupted, header check now fails
    assert parse_header(bytes(raw[:HEADER_SIZE])) is None
    decoder = Decoder()
    assert decoder.feed(bytes(raw)) == []
    assert decoder.header_errors == 1
    # Nothing is held back waiting for 60000 bytes: at most a trailing partial sync.
    assert decoder.buffered <= 1


def test_length_above_the_maximum_is_invalid_even_with_a_good_header_check():
    body = struct.pack("<2sBBHH", SYNC, 1, 0x89, 1, MAX_PAYLOAD_BYTES + 1)
    header = body + crc16_ccitt(body).to_bytes(2, "little")
    assert parse_header(header) is None


def test_reply_type():
    assert reply_type(PacketType.TRIGGER) == PacketType.TRIGGER_REPLY
    with pytest.raises(ValueError, match="not a request"):
        reply_type(PacketType.TRIGGER_REPLY)


# -- decoder properties --------------------------------------------------------------


@FAST
@given(st.binary(max_size=4000), st.lists(st.integers(0, 4000), max_size=8))
def test_random_bytes_never_crash_or_hang(data, splits):
    items, decoder = decode_all(data, [s for s in splits if s <= len(data)])
    for item in items:
        assert isinstance(item, (Packet, DamagedPacket))
    assert decoder.buffered <= MAX_PACKET_BYTES
    assert 1 <= decoder.bytes_needed() <= MAX_PACKET_BYTES


@FAST
@given(packets(st.binary(max_size=2000)))
def test_encode_then_decode_is_the_identity(packet):
    items, decoder = decode_all(packet.encode())
    assert items == [packet]
    assert decoder.skipped_bytes == 0 and decoder.buffered == 0


@FAST
@given(st.lists(packets(), min_size=1, max_size=6), st.data())
def test_any_split_of_a_stream_gives_the_same_packets(stream, data):
    raw = b"".join(p.encode() for p in stream)
    splits = data.draw(st.lists(st.integers(0, len(raw)), max_size=10))
    items, _ = decode_all(raw, splits)
    assert items == stream


@FAST
@given(st.lists(st.tuples(st.binary(max_size=80), packets()), min_size=1, max_size=5), st.binary(max_size=80))
def test_garbage_before_and_between_packets_is_skipped(pieces, tail):
    raw = b"".join(junk + p.encode() for junk, p in pieces) + tail
    items, decoder = decode_all(raw)
    found = valid(items)
    # Every packet is found, in order; garbage can only add packets of its own
    # (a forged header needs both a sync and a matching CRC-16 and CRC-32).
    expected = [p for _, p in pieces]
    it = iter(found)
    assert all(any(q == p for q in it) for p in expected)
    assert decoder.skipped_bytes >= 0


@FAST
@given(packets(st.binary(min_size=1, max_size=500)), packets(), st.data())
def test_garbage_inside_a_packet_damages_it_and_the_next_one_survives(first, second, data):
    raw = bytearray(first.encode())
    at = data.draw(st.integers(HEADER_SIZE, len(raw) - 1))
    junk = data.draw(st.binary(min_size=1, max_size=30))
    damaged = bytes(raw[:at]) + junk + bytes(raw[at:])
    items, _ = decode_all(damaged + second.encode())
    if damaged.startswith(bytes(raw)):  # the junk repeats the packet's tail: it is whole, the junk after it
        assert valid(items) == [first, second]
    else:
        assert valid(items) == [second]


@FAST
@given(packets(st.binary(min_size=1, max_size=500)), packets(), st.data())
def test_a_dropped_byte_loses_one_packet_only(first, second, data):
    raw = bytearray(first.encode())
    del raw[data.draw(st.integers(0, len(raw) - 1))]
    items, _ = decode_all(bytes(raw) + second.encode())
    if bytes(raw) + second.encode()[:1] == first.encode():
        # A byte of the trailing run was dropped and the next packet starts with the
        # same value: the first packet is whole again, and the second lost a byte.
        assert valid(items) == [first]
    else:
        assert valid(items) == [second]


@FAST
@given(packets(st.binary(min_size=1, max_size=500)), st.data())
def test_a_flipped_payload_bit_is_reported_as_damaged_with_its_header(packet, data):
    raw = bytearray(packet.encode())
    pos = data.draw(st.integers(HEADER_SIZE, len(raw) - 1))
    raw[pos] ^= 1 << data.draw(st.integers(0, 7))
    items, decoder = decode_all(bytes(raw))
    damaged = [i for i in items if isinstance(i, DamagedPacket)]
    assert damaged and damaged[0].header.seq == packet.seq and damaged[0].header.type == packet.type
    assert packet not in valid(items)
    assert decoder.crc_errors >= 1


@FAST
@given(st.lists(packets(st.binary(max_size=400)), min_size=1, max_size=5))
def test_reading_exactly_bytes_needed_never_reads_past_a_packet(stream):
    raw = b"".join(p.encode() for p in stream)
    decoder = Decoder()
    pos = 0
    found = []
    for _ in stream:
        while True:
            need = decoder.bytes_needed()
            chunk = raw[pos : pos + need]
            pos += len(chunk)
            got = decoder.feed(chunk)
            if got:
                found += got
                break
        assert decoder.buffered == 0
    assert found == stream and pos == len(raw)


def test_partial_sync_at_the_end_is_kept():
    raw = encode_packet(PacketType.IDENTIFY, 3)
    decoder = Decoder()
    assert decoder.feed(b"\x00\x00" + raw[:1]) == []
    assert decoder.buffered == 1 and decoder.skipped_bytes == 2
    assert decoder.feed(raw[1:]) == [Packet(PacketType.IDENTIFY, 3, b"")]
    assert decoder.resyncs == 1


def test_clear_forgets_a_partial_packet():
    decoder = Decoder()
    decoder.feed(encode_packet(PacketType.STATUS, 1, bytes(4))[:12])
    assert decoder.clear() == 12 and decoder.buffered == 0


# -- payload layouts -----------------------------------------------------------------


def _value_for(field: dataclasses.Field, fmt: str) -> st.SearchStrategy:
    limits = {"B": 0xFF, "H": 0xFFFF, "I": 0xFFFFFFFF, "Q": 2**64 - 1}
    if fmt == "d":
        return st.floats(allow_nan=False)
    if fmt == "i":
        return st.integers(-(2**31), 2**31 - 1)
    if fmt == "16s":
        return st.text(alphabet=st.characters(min_codepoint=33, max_codepoint=126), max_size=16)
    return st.integers(0, limits[fmt])


def _field_formats(cls) -> list[str]:
    import re

    tokens = re.findall(r"(\d*)([a-zA-Z])", cls._STRUCT.format.lstrip("<"))
    out = []
    for count, code in tokens:
        if code == "x":
            continue
        out.append(f"{count}{code}" if code == "s" else code)
    return out


FIXED_LAYOUTS = sorted(
    {c for c in (*REQUEST_PAYLOADS.values(), *REPLY_PAYLOADS.values()) if issubclass(c, _Fixed)},
    key=lambda c: c.__name__,
)


@pytest.mark.parametrize("cls", FIXED_LAYOUTS, ids=lambda c: c.__name__)
@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_every_fixed_layout_round_trips(cls, data):
    # FrameHeader's window (protocol 1.2) follows the fixed layout only when set: test_roi.py.
    fields = [f for f in dataclasses.fields(cls) if f.name != "window"]
    formats = _field_formats(cls)
    assert len(fields) == len(formats)
    values = {f.name: data.draw(_value_for(f, fmt)) for f, fmt in zip(fields, formats, strict=True)}
    message = cls(**values)
    payload = message.pack()
    assert len(payload) == cls.size()
    assert cls.unpack(payload) == message
    # Through a whole packet as well.
    (packet,) = Decoder().feed(encode_packet(PacketType.STATUS_REPLY, 9, payload))
    assert cls.unpack(packet.payload) == message


@pytest.mark.parametrize("cls", FIXED_LAYOUTS, ids=lambda c: c.__name__)
def test_wrong_payload_length_is_a_protocol_error(cls):
    with pytest.raises(ProtocolError, match=f"{cls.__name__} payload must be {cls.size()} bytes"):
        cls.unpack(bytes(cls.size() + 1))


def test_layout_sizes_are_the_documented_ones():
    sizes = {c.__name__: c.size() for c in FIXED_LAYOUTS}
    assert sizes == {
        "ChunkRequest": 8,
        "FrameHeader": 64,
        "FrameRequest": 4,
        "IdentifyReply": 64,
        "RegisterAddress": 4,
        "RegisterValue": 8,
        "SetFrequencyReply": 20,
        "SetFrequencyRequest": 4,
        "SetIntegrationReply": 16,
        "SetIntegrationRequest": 4,
        "StatusReply": 32,
        "StatusRequest": 4,
        "TriggerReply": 24,
    }


def test_identify_refuses_a_long_or_non_ascii_serial():
    base = IdentifyReply.unpack(bytes(64))
    with pytest.raises(ProtocolError, match="at most 16"):
        dataclasses.replace(base, serial_number="X" * 17).pack()
    with pytest.raises(ProtocolError, match="ASCII"):
        dataclasses.replace(base, serial_number="Ä").pack()


def test_a_field_that_does_not_fit_is_a_protocol_error():
    from mpitof.protocol import SetFrequencyRequest

    with pytest.raises(ProtocolError, match="cannot encode SetFrequencyRequest"):
        SetFrequencyRequest(70000).pack()


@FAST
@given(st.integers(0, 0xFFFFFFFF), st.integers(0, 0xFFFF), st.integers(0, 0xFFFFFFFF), st.binary(max_size=2000))
def test_chunk_reply_round_trips(counter, index, offset, data):
    message = ChunkReply(counter, index, offset, data)
    back = ChunkReply.unpack(message.pack())
    assert (back.frame_counter, back.chunk_index, back.offset_bytes, bytes(back.data)) == (
        counter,
        index,
        offset,
        data,
    )


def test_chunk_reply_limits():
    with pytest.raises(ProtocolError, match="exceeds the maximum"):
        ChunkReply(1, 0, 0, bytes(ChunkReply.MAX_DATA_BYTES + 1)).pack()
    with pytest.raises(ProtocolError, match="at least 12"):
        ChunkReply.unpack(b"short")


@FAST
@given(st.sampled_from(list(ErrorCode)), st.sampled_from(list(PacketType)), st.text(max_size=60))
def test_error_reply_round_trips(code, request, message):
    back = ErrorReply.unpack(ErrorReply(code, request, message).pack())
    assert (back.code, back.request_type, back.message) == (code, request, message)
    assert back.describe().startswith(f"{code.name} (0x{code:02X}) to {request.name}")


def test_error_reply_message_is_cut_at_240_bytes():
    payload = ErrorReply(ErrorCode.INTERNAL, 1, "é" * 200).pack()
    assert len(payload) == 4 + 240
    assert ErrorReply.unpack(payload).message.startswith("é" * 120)


# -- chunking --------------------------------------------------------------------------


def _header(data: bytes, chunk: int, width: int, height: int) -> FrameHeader:
    return FrameHeader(
        frame_counter=5,
        boot_id=1,
        frequency_index=3,
        chunk_count=chunk_count(len(data), chunk),
        chunk_size_bytes=chunk,
        total_bytes=len(data),
        frame_crc32=zlib.crc32(data),
        frequency_hz=1.0,
        integration_cycles=1,
        temperature_mc=0,
        timestamp_us=0,
        integration_time_us=1.0,
        width=width,
        height=height,
        buckets=4,
        bytes_per_sample=2,
    )


@FAST
@given(st.integers(1, 12), st.integers(1, 12), st.integers(1, 100), st.randoms(use_true_random=False), st.data())
def test_chunking_and_reassembly_round_trip(width, height, chunk, rng, data):
    frame = data.draw(st.binary(min_size=8 * width * height, max_size=8 * width * height))
    header = _header(frame, chunk, width, height)
    pieces = split_frame(frame, chunk)
    assert len(pieces) == header.chunk_count
    order = list(range(len(pieces))) * 2  # every chunk twice, as after retransmits
    rng.shuffle(order)
    assembler = FrameAssembler(header)
    for i in order:
        start, stop = chunk_bounds(i, len(frame), chunk)
        assembler.add(ChunkReply(5, i, start, pieces[i]))
    assert assembler.complete
    assert bytes(assembler.result()) == frame


def test_reassembly_errors_are_protocol_errors():
    frame = bytes(range(64))
    header = _header(frame, 24, 4, 2)
    assembler = FrameAssembler(header)
    with pytest.raises(ProtocolError, match=r"chunks \[0, 1, 2\] missing"):
        assembler.result()
    with pytest.raises(ProtocolError, match="chunk of frame 6 offered to frame 5"):
        assembler.add(ChunkReply(6, 0, 0, frame[:24]))
    with pytest.raises(ProtocolError, match="expected bytes 24..48"):
        assembler.add(ChunkReply(5, 1, 24, frame[24:40]))
    with pytest.raises(ProtocolError, match="chunk index 3 outside 0..2"):
        assembler.add(ChunkReply(5, 3, 72, b""))
    for i in range(3):
        assembler.add(ChunkReply(5, i, 24 * i, bytes(len(frame[24 * i : 24 * i + 24]))))
    with pytest.raises(ProtocolError, match="frame CRC-32"):
        assembler.result()


def test_inconsistent_headers_are_refused():
    frame = bytes(64)
    with pytest.raises(ProtocolError, match="make 64"):
        FrameAssembler(dataclasses.replace(_header(frame, 24, 4, 2), total_bytes=60))
    with pytest.raises(ProtocolError, match="header says 9 chunks"):
        FrameAssembler(dataclasses.replace(_header(frame, 24, 4, 2), chunk_count=9))
    with pytest.raises(ProtocolError, match="chunk size must be positive"):
        chunk_count(10, 0)
