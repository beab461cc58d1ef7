"""Wire format: round trips, and every kind of broken message rejected with a ContractError."""

import functools
import json
import struct

import numpy as np
import pytest
import safetensors.numpy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gammapilot.contract import wire
from gammapilot.contract.errors import ContractError, ErrorCode
from gammapilot.contract.spec import PolicySpec, example_observation
from gammapilot.contract.wire import (
    decode_request,
    decode_response,
    encode_request,
    encode_response,
)

H, W = 12, 16


def obs(batch=2, seed=0):
    return example_observation(batch, H, W, seed)


def raw_message(tensors, metadata=None):
    meta = {"protocol": "1", "kind": "request", "request_id": "r1"}
    if metadata is not None:
        meta = metadata
    return safetensors.numpy.save(tensors, metadata=meta)


def rejects(data, code=None, field=None, **kw):
    with pytest.raises(ContractError) as info:
        wire.decode_request(data, **kw)
    if code is not None:
        assert info.value.code == code, info.value
    if field is not None:
        assert info.value.field == field, info.value
    return info.value


@given(st.integers(1, 4), st.integers(0, 2**31), st.text(max_size=40))
@settings(max_examples=30, deadline=None)
def test_request_round_trip(batch, seed, rid):
    o = obs(batch, seed)
    req = wire.decode_request(wire.encode_request(o, request_id=rid))
    assert req.request_id == rid and req.batch_size == batch
    for k, v in o.items():
        assert req.obs[k].dtype == v.dtype
        np.testing.assert_array_equal(req.obs[k], v)


def test_single_observation_may_omit_batch_axis():
    single = {k: v[0] for k, v in obs(1).items()}
    data = raw_message(single)
    req = wire.decode_request(data)
    assert req.batch_size == 1 and req.obs["rgb"].shape == (1, H, W, 3)


def test_response_round_trip_and_error_round_trip():
    delta = np.arange(14, dtype=np.float32).reshape(2, 7) / 100
    std = np.full((2, 7), 0.01, np.float32)
    res = wire.decode_response(wire.encode_response(delta, std, "abc", "m1"))
    np.testing.assert_array_equal(res.delta, delta)
    np.testing.assert_array_equal(res.std, std)
    assert (res.request_id, res.model_version) == ("abc", "m1")
    err = ContractError(ErrorCode.BAD_SHAPE, "expected shape [4], got [5]", "pose")
    back = wire.decode_error(wire.encode_error(err, "abc"))
    assert (back.code, back.field, back.request_id) == ("bad_shape", "pose", "abc")
    assert "expected shape" in back.message
    assert json.loads(wire.encode_error(err))["protocol"] == wire.PROTOCOL_VERSION


def test_peek_kind():
    assert wire.peek_kind(wire.encode_request(obs())) == "request"
    d = wire.encode_response(np.zeros((1, 7), np.float32), np.zeros((1, 7), np.float32), "", "")
    assert wire.peek_kind(d) == "response"
    assert wire.peek_kind(b'{"code": "busy"}') == "error"
    assert wire.peek_kind(b"\x00") == "unknown"


def test_request_matching_the_spec_size_is_enforced():
    rejects(wire.encode_request(obs()), ErrorCode.BAD_SHAPE, "rgb", spec=PolicySpec(16, 16))


def test_truncated_messages_are_malformed():
    data = wire.encode_request(obs())
    for cut in (0, 3, 8, 20, len(data) // 2, len(data) - 1):
        rejects(data[:cut], ErrorCode.MALFORMED)


def test_oversized_payload():
    data = wire.encode_request(obs())
    err = rejects(data, ErrorCode.TOO_LARGE, max_bytes=len(data) - 1)
    assert str(len(data)) in err.message


def test_absurd_header_length_is_malformed_without_allocating():
    rejects(struct.pack("<Q", 2**63) + b"{}", ErrorCode.MALFORMED)


def test_wrong_dtype_is_named_before_loading():
    o = {k: v.copy() for k, v in obs().items()}
    o["depth"] = o["depth"].astype(np.float64)
    rejects(raw_message(o), ErrorCode.BAD_DTYPE, "depth")
    o = {k: v.copy() for k, v in obs().items()}
    o["rgb"] = o["rgb"].astype(np.int8)
    rejects(raw_message(o), ErrorCode.BAD_DTYPE, "rgb")


def test_wrong_shape_and_rank():
    o = obs()
    o["mask"] = o["mask"][:, :, :5].copy()
    rejects(raw_message(o), ErrorCode.BAD_SHAPE, "mask")
    o = obs()
    o["rgb"] = o["rgb"][None].copy()
    rejects(raw_message(o), ErrorCode.BAD_SHAPE, "rgb")


def test_nan_in_pose_and_inf_in_depth():
    o = obs()
    o["pose"][0, 2] = np.nan
    rejects(raw_message(o), ErrorCode.NON_FINITE, "pose")
    o = obs()
    o["depth"][1, 2, 3] = np.inf
    rejects(raw_message(o), ErrorCode.NON_FINITE, "depth")


def test_missing_and_unknown_tensors():
    o = obs()
    del o["mask"]
    rejects(raw_message(o), ErrorCode.MISSING_FIELD, "mask")
    rejects(raw_message({**obs(), "weights": np.zeros(2, np.float32)}), ErrorCode.UNKNOWN_FIELD)


def test_protocol_version_checks():
    o = obs()
    rejects(raw_message(o, {"kind": "request"}), ErrorCode.BAD_VERSION, "protocol")
    err = rejects(raw_message(o, {"protocol": "4", "kind": "request"}), ErrorCode.BAD_VERSION)
    assert "'4'" in err.message and "'1', '2', '3'" in err.message
    rejects(raw_message(o, {"protocol": "1", "kind": "response"}), ErrorCode.MALFORMED, "kind")
    assert wire.PROTOCOL_VERSION == "3" and wire.SUPPORTED_PROTOCOLS == ("1", "2", "3")


def test_response_decoder_rejects_a_request_and_garbage():
    with pytest.raises(ContractError):
        wire.decode_response(wire.encode_request(obs()))
    with pytest.raises(ContractError):
        wire.decode_response(b"not a message at all")


def test_non_bytes_payload():
    rejects("a string", ErrorCode.MALFORMED)
    rejects(None, ErrorCode.MALFORMED)


def test_unstructured_error_reply_still_decodes():
    e = wire.decode_error(b"\xff\xfe not json")
    assert e.code == "internal" and "unstructured" in e.message


@given(st.binary(max_size=2048))
@settings(max_examples=400, deadline=None)
def test_random_bytes_are_rejected_cleanly(data):
    with pytest.raises(ContractError):
        wire.decode_request(data)
    with pytest.raises(ContractError):
        wire.decode_response(data)


@given(st.data())
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_mutated_valid_messages_never_escape_as_other_exceptions(data):
    good = bytearray(wire.encode_request(obs(1)))
    n_header = struct.unpack("<Q", bytes(good[:8]))[0] + 8
    for _ in range(data.draw(st.integers(1, 8))):
        # Bias mutations towards the header, where structure lives.
        pos = data.draw(st.integers(0, n_header + 64))
        good[pos] = data.draw(st.integers(0, 255))
    try:
        req = wire.decode_request(bytes(good))
    except ContractError:
        return
    # A mutation that still decodes must still be a valid observation.
    assert set(req.obs) == {"rgb", "depth", "mask", "pose"}
    assert np.all(np.isfinite(req.obs["pose"]))


# --- protocol 2: history in, done out -------------------------------------------------------

L = 4
MEMORY = PolicySpec(H, W, history_length=L, history_stride=5, stop_output=True)


def hobs(batch=2, seed=0, length=L):
    return example_observation(batch, H, W, seed, history_length=length)


def v2(tensors, **meta):
    return raw_message(tensors, {"protocol": "2", "kind": "request", "request_id": "r2", **meta})


def test_v2_request_with_history_round_trips():
    o = hobs(3, seed=4)
    data = wire.encode_request(o, request_id="h1", spec=MEMORY)
    header = json.loads(data[8 : 8 + struct.unpack("<Q", data[:8])[0]])
    assert header["__metadata__"]["protocol"] == "2"
    assert header["history"] == {**header["history"], "dtype": "F32", "shape": [3, L, 7]}
    for spec in (MEMORY, None):  # without a spec, history is optional and kept
        req = wire.decode_request(data, spec=spec)
        assert (req.protocol, req.request_id, req.batch_size) == ("2", "h1", 3)
        np.testing.assert_array_equal(req.obs["history"], o["history"])
        assert req.obs["history"].dtype == np.float32


def test_single_v2_observation_may_carry_history_without_batch_axis():
    single = {k: v[0] for k, v in hobs(1).items()}
    assert single["history"].shape == (L, 7)
    req = wire.decode_request(v2(single), spec=MEMORY)
    assert req.obs["history"].shape == (1, L, 7) and req.obs["pose"].shape == (1, 7)


def test_v1_request_still_decodes_and_says_so():
    req = wire.decode_request(raw_message(obs()), spec=PolicySpec(H, W))
    assert req.protocol == "1" and "history" not in req.obs
    req = wire.decode_request(wire.encode_request(obs(), protocol="1"))
    assert req.protocol == "1"


def test_v1_request_carrying_history_is_unknown_field():
    o = hobs()
    for spec in (None, MEMORY, PolicySpec(H, W)):
        err = rejects(raw_message(o), ErrorCode.UNKNOWN_FIELD, "history", spec=spec)
        assert "protocol 1" in err.message
    with pytest.raises(ContractError) as info:
        wire.encode_request(o, protocol="1")
    assert (info.value.code, info.value.field) == (ErrorCode.UNKNOWN_FIELD, "history")


def test_memory_model_without_history_is_missing_field_in_either_protocol():
    err = rejects(raw_message(obs()), ErrorCode.MISSING_FIELD, "history", spec=MEMORY)
    assert f"[B, {L}, 7]" in err.message and "protocol 2" in err.message
    err = rejects(v2(obs()), ErrorCode.MISSING_FIELD, "history", spec=MEMORY)
    assert f"[B, {L}, 7]" in err.message and "stride 5" in err.message
    with pytest.raises(ContractError) as info:
        wire.encode_request(obs(), spec=MEMORY)
    assert (info.value.code, info.value.field) == (ErrorCode.MISSING_FIELD, "history")


def test_history_sent_to_a_memoryless_model_is_unknown_field():
    err = rejects(v2(hobs()), ErrorCode.UNKNOWN_FIELD, "history", spec=PolicySpec(H, W))
    assert "no scan memory" in err.message
    # and without history, protocol 2 to a memory-less model is fine
    assert wire.decode_request(v2(obs()), spec=PolicySpec(H, W)).protocol == "2"


def test_history_of_the_wrong_length_rank_or_dtype():
    err = rejects(v2(hobs(length=3)), ErrorCode.BAD_SHAPE, "history", spec=MEMORY)
    assert "[2, 4, 7]" in err.message and "[2, 3, 7]" in err.message
    o = hobs()
    o["history"] = o["history"][..., :6].copy()
    rejects(v2(o), ErrorCode.BAD_SHAPE, "history", spec=MEMORY)
    o = hobs()
    o["history"] = o["history"][None].copy()
    rejects(v2(o), ErrorCode.BAD_SHAPE, "history", spec=MEMORY)
    o = hobs()
    o["history"] = o["history"].astype(np.float64)
    rejects(v2(o), ErrorCode.BAD_DTYPE, "history", spec=MEMORY)
    single = {k: v[0] for k, v in hobs(1).items()}
    single["history"] = hobs(1)["history"]  # batched history with an unbatched pose
    rejects(v2(single), ErrorCode.BAD_SHAPE, "history", spec=MEMORY)


def test_history_with_nan_or_a_bad_quaternion():
    o = hobs()
    o["history"][1, 2, 0] = np.nan
    rejects(v2(o), ErrorCode.NON_FINITE, "history", spec=MEMORY)
    o = hobs()
    o["history"][0, 0, 3:] *= 2.0
    rejects(v2(o), ErrorCode.BAD_VALUE, "history", spec=MEMORY)


def test_v2_response_with_done_round_trips():
    delta = np.arange(21, dtype=np.float32).reshape(3, 7) / 100
    std = np.full((3, 7), 0.01, np.float32)
    done = np.array([0.1, 0.5, 0.97], np.float32)
    res = wire.decode_response(wire.encode_response(delta, std, "d1", "m2", done=done))
    assert (res.protocol, res.request_id, res.model_version) == ("2", "d1", "m2")
    np.testing.assert_array_equal(res.done, done)
    np.testing.assert_array_equal(res.delta, delta)
    res = wire.decode_response(wire.encode_response(delta, std, "d1", "m2"))
    assert res.protocol == "2" and res.done is None


def test_v1_response_has_no_done():
    delta = np.zeros((2, 7), np.float32)
    res = wire.decode_response(wire.encode_response(delta, delta, "a", "m", protocol="1"))
    assert res.protocol == "1" and res.done is None
    with pytest.raises(ContractError) as info:
        wire.encode_response(delta, delta, "a", "m", done=np.zeros(2, np.float32), protocol="1")
    assert (info.value.code, info.value.field) == (ErrorCode.UNKNOWN_FIELD, "done")
    raw = safetensors.numpy.save(
        {"delta": delta, "std": delta, "done": np.zeros(2, np.float32)},
        metadata={"protocol": "1", "kind": "response", "request_id": "a"},
    )
    with pytest.raises(ContractError) as info:
        wire.decode_response(raw)
    assert (info.value.code, info.value.field) == (ErrorCode.UNKNOWN_FIELD, "done")


def test_done_of_the_wrong_shape_or_dtype_is_refused():
    delta = np.zeros((2, 7), np.float32)
    for bad in (np.zeros(3, np.float32), np.zeros((2, 1), np.float32), np.float32(0.5)):
        with pytest.raises(ContractError) as info:
            wire.encode_response(delta, delta, "a", "m", done=bad)
        assert (info.value.code, info.value.field) == (ErrorCode.BAD_SHAPE, "done")
    meta = {"protocol": "2", "kind": "response", "request_id": "a"}
    raw = safetensors.numpy.save({"delta": delta, "std": delta, "done": np.zeros(3, np.float32)},
                                 metadata=meta)
    with pytest.raises(ContractError) as info:
        wire.decode_response(raw)
    assert (info.value.code, info.value.field) == (ErrorCode.BAD_SHAPE, "done")
    raw = safetensors.numpy.save({"delta": delta, "std": delta, "done": np.zeros(2, np.uint8)},
                                 metadata=meta)
    with pytest.raises(ContractError) as info:
        wire.decode_response(raw)
    assert (info.value.code, info.value.field) == (ErrorCode.BAD_DTYPE, "done")


def test_unsupported_protocol_on_encode():
    with pytest.raises(ContractError) as info:
        wire.encode_request(obs(), protocol="4")
    assert info.value.code == ErrorCode.BAD_VERSION
    z = np.zeros((1, 7), np.float32)
    with pytest.raises(ContractError):
        wire.encode_response(z, z, "", "", protocol="0")
    err = ContractError(ErrorCode.BAD_SHAPE, "x", "history")
    assert json.loads(wire.encode_error(err))["protocol"] == "3"  # the newest this side speaks


# --- the codec's own layout checks (it reads and writes safetensors without the library) ----


def _message(header: dict, data: bytes) -> bytes:
    text = json.dumps({"__metadata__": {"protocol": "2", "kind": "request",
                                        "request_id": "r"}, **header}).encode()
    return struct.pack("<Q", len(text)) + text + data


def _layout(pose_offsets=(0, 28), pose_shape=(1, 7), extra=b"", pose_dtype="F32") -> bytes:
    """A request with pose placed by hand after rgb, depth and mask of one 4 x 4 sample."""
    header, parts, off = {}, [], 0
    for key, dtype, shape, size in (("rgb", "U8", [1, 4, 4, 3], 48),
                                    ("depth", "F32", [1, 4, 4], 64),
                                    ("mask", "U8", [1, 4, 4], 16)):
        header[key] = {"dtype": dtype, "shape": shape, "data_offsets": [off, off + size]}
        parts.append(np.zeros(size, np.uint8).tobytes() if key != "depth"
                     else np.full(16, 0.1, np.float32).tobytes())
        off += size
    header["pose"] = {"dtype": pose_dtype, "shape": list(pose_shape),
                      "data_offsets": [off + pose_offsets[0], off + pose_offsets[1]]}
    parts.append(np.array([0, 0, 0.07, 1, 0, 0, 0], np.float32).tobytes())
    return _message(header, b"".join(parts) + extra)


def test_encoded_messages_read_the_same_with_the_safetensors_library():
    obs = example_observation(3, 16, 16, 5, history_length=2)
    loaded = safetensors.numpy.load(encode_request(obs))
    assert sorted(loaded) == sorted(obs)
    for k, v in obs.items():
        np.testing.assert_array_equal(loaded[k], v)
    delta = np.arange(21, dtype=np.float32).reshape(3, 7)
    out = safetensors.numpy.load(encode_response(delta, delta + 1, "r", "v", done=delta[:, 0]))
    np.testing.assert_array_equal(out["std"], delta + 1)
    np.testing.assert_array_equal(out["done"], delta[:, 0])


def test_a_hand_placed_layout_decodes_and_the_arrays_are_views_of_the_payload():
    data = _layout()
    req = decode_request(data)
    assert req.obs["pose"].tolist() == [[0.0, 0.0, pytest.approx(0.07), 1.0, 0.0, 0.0, 0.0]]
    whole = np.frombuffer(data, np.uint8)
    assert all(np.shares_memory(whole, a) for a in req.obs.values())  # no tensor copied
    assert not req.obs["rgb"].flags.writeable
    res = decode_response(encode_response(np.zeros((1, 7), np.float32),
                                          np.ones((1, 7), np.float32), "r", "v"))
    assert res.delta.flags.writeable  # a response is copied out: the caller may change it


@pytest.mark.parametrize("data, says", [
    (_layout(pose_offsets=(0, 24)), "do not match the shape"),
    (_layout(pose_offsets=(4, 32), extra=b"\0" * 4), "overlap or leave a gap"),
    (_layout(pose_offsets=(-28, 0)), "overlap or leave a gap"),
    (_layout(extra=b"\0" * 8), "cover 156 of the 164 data bytes"),
    (_layout(pose_offsets=(0, 28))[:-4], "cover 156 of the 152"),
    (_layout(pose_shape=(1, -7), pose_offsets=(0, -28)), "whole numbers"),
    (_layout(pose_shape=(1, 7.0)), "whole numbers"),
])
def test_tensor_layout_errors_are_malformed(data, says):
    with pytest.raises(ContractError) as e:
        decode_request(data)
    assert e.value.code is ErrorCode.MALFORMED
    assert says in e.value.message


def _as_json_dumps_writes(tensors, meta):
    """The message as the encoder wrote it before it kept header entries per layout:
    json.dumps of the whole header, then every tensor's bytes in key order (docs/wire.md)."""
    header, offset = {"__metadata__": meta}, 0
    for k in sorted(tensors):
        a = np.ascontiguousarray(tensors[k])
        st = {np.dtype(np.uint8): "U8", np.dtype(np.float32): "F32"}[a.dtype]
        header[k] = {"dtype": st, "shape": list(a.shape),
                     "data_offsets": [offset, offset + a.nbytes]}
        offset += a.nbytes
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    return struct.pack("<Q", len(text)) + text + b"".join(
        np.ascontiguousarray(tensors[k]).tobytes() for k in sorted(tensors))


@pytest.mark.parametrize("batch, size, rid", [(1, 12, "r1"), (3, 12, "r1"), (1, 8, "é\"x")])
def test_requests_are_byte_for_byte_what_the_documented_layout_gives(batch, size, rid):
    # again after another layout: the entries kept for one layout never serve another
    for b, s in [(batch, size), (2, 6), (batch, size)]:
        o = example_observation(b, s, s, seed=b, history_length=2)
        meta = {"protocol": "2", "kind": "request", "request_id": rid}
        assert encode_request(o, request_id=rid) == _as_json_dumps_writes(o, meta)
    d = np.arange(14, dtype=np.float32).reshape(2, 7)
    meta = {"protocol": "2", "kind": "response", "request_id": rid, "model_version": "m"}
    assert encode_response(d, d + 1, rid, "m", done=d[:, 0]) == _as_json_dumps_writes(
        {"delta": d, "std": d + 1, "done": d[:, 0]}, meta)


def _response(entries, body):
    meta = {"protocol": "2", "kind": "response", "request_id": "r"}
    return _message({"__metadata__": meta, **entries}, body)


@pytest.mark.parametrize("change", [
    lambda e: e["delta"].__setitem__("shape", [1, 7.0]),
    lambda e: e["delta"].__setitem__("shape", [True, 7]),
    lambda e: e["std"].__setitem__("data_offsets", [28, 56.0]),
    lambda e: e["std"].__setitem__("data_offsets", [True, 56]),
])
def test_a_response_entry_equal_to_the_usual_one_only_by_number_is_malformed(change):
    entries = {"delta": {"dtype": "F32", "shape": [1, 7], "data_offsets": [0, 28]},
               "std": {"dtype": "F32", "shape": [1, 7], "data_offsets": [28, 56]}}
    assert decode_response(_response(entries, b"\0" * 56)).delta.shape == (1, 7)
    change(entries)
    with pytest.raises(ContractError) as e:
        decode_response(_response(entries, b"\0" * 56))
    assert e.value.code is ErrorCode.MALFORMED


def test_a_response_with_bytes_past_its_tensors_is_malformed():
    entries = {"delta": {"dtype": "F32", "shape": [1, 7], "data_offsets": [0, 28]},
               "std": {"dtype": "F32", "shape": [1, 7], "data_offsets": [28, 56]}}
    for body, says in [(b"\0" * 60, "cover 56 of the 60"), (b"\0" * 57, "cover 56 of the 57")]:
        with pytest.raises(ContractError, match=says):
            decode_response(_response(entries, body))


# --- the encoder's and the decoder's fast paths give what the full paths give ----------------


@pytest.mark.parametrize("spec", [None, PolicySpec(H, W), MEMORY])
def test_a_plainly_valid_request_is_written_as_the_batched_observation_would_be(spec):
    length = spec.history_length if spec is not None else 2
    for batch in (1, 3):
        o = example_observation(batch, H, W, seed=batch, history_length=length)
        forms = [o, {**o, "rgb": np.asfortranarray(o["rgb"])}]  # not C-contiguous: valid
        if batch == 1:
            forms += [{k: v[0] for k, v in form.items()} for form in forms]
        for form in forms:
            meta = {"protocol": "2", "kind": "request", "request_id": "r9"}
            assert encode_request(form, request_id="r9", spec=spec) == _as_json_dumps_writes(
                {k: v.reshape(o[k].shape) for k, v in form.items()}, meta)


def test_a_bad_observation_is_refused_by_the_encoder_as_the_full_check_says():
    o = hobs(1)
    o["mask"][0, 0, 0] = 2
    with pytest.raises(ContractError) as e:
        encode_request(o, request_id="x" * 500)  # the observation's fault is named first
    assert (e.value.code, e.value.field) == (ErrorCode.BAD_VALUE, "mask")
    with pytest.raises(ContractError) as e:
        encode_request(hobs(1), request_id="x" * 500)
    assert e.value.field == "request_id"


def _with_id(message: bytes, rid: bytes) -> bytes | None:
    """The message with the value after its first `"request_id":"` replaced (its header's
    length fixed), or None when it has none."""
    (n,) = struct.unpack("<Q", message[:8])
    text = message[8 : 8 + n]
    i = text.find(b'"request_id":"')
    if i < 0:
        return None
    i += len(b'"request_id":"')
    j = text.find(b'"', i)
    if j < 0:
        return None
    text = text[:i] + rid + text[j:]
    return struct.pack("<Q", len(text)) + text + message[8 + n :]


def _outcome(decode, data):
    try:
        got = decode(data)
    except ContractError as e:
        return ("error", e.code, e.field, str(e))
    if isinstance(got, wire.Request):
        return ("request", got.request_id, got.protocol,
                {k: (v.dtype.str, v.shape, v.tobytes()) for k, v in got.obs.items()})
    return ("response", got.request_id, got.model_version, got.protocol,
            {k: None if v is None else (v.dtype.str, v.shape, v.tobytes())
             for k, v in (("delta", got.delta), ("std", got.std), ("done", got.done))})


def _same_as_parsed_afresh(decode, message, rid=b"f00d"):
    """Decode `message`, then the same with another request id (its header as seen before
    but for the id): what each gives, and the second is what a fresh parse gives."""
    first = _outcome(decode, message)
    other = _with_id(message, rid)
    if other is None:
        return first, None
    seen = _outcome(decode, other)
    wire._HEADERS._known.clear()
    assert seen == _outcome(decode, other)
    return first, seen


def test_a_header_seen_before_takes_each_message_s_own_request_id():
    d = np.arange(7, dtype=np.float32).reshape(1, 7)
    for rid in ("a1", "b22", "c" * 128):
        message = encode_response(d, d, rid, "m", done=np.zeros(1, np.float32))
        assert decode_response(message).request_id == rid
    with pytest.raises(ContractError) as e:  # the id's own checks still hold
        decode_response(_with_id(message, b"d" * 129))
    assert e.value.field == "request_id"
    with pytest.raises(ContractError) as e:
        decode_request(encode_request(obs(), request_id="a1")[:-1])  # same header, short data
    assert e.value.code is ErrorCode.MALFORMED
    for rid in ("r1", "r2", "r-3"):
        assert decode_request(encode_request(obs(), request_id=rid)).request_id == rid


@pytest.mark.parametrize("meta_json, rid", [
    # the metadata's last request_id is the one: never the first's place
    ('{"protocol":"2","kind":"response","request_id":"a1","request_id":"zz"}', "zz"),
    # a second __metadata__ replaces the first
    ('{"protocol":"2","kind":"response","request_id":"a1"},"__metadata__":{"protocol":"2",'
     '"kind":"response"}', ""),
    # an escape elsewhere: the text is not split, and its value is read as JSON reads it
    ('{"protocol":"2","kind":"response","request_id":"a1","model_version":"m\\u00e9"}', "a1"),
    ('{"protocol":"2","kind":"response","request_\\u0069d":"q","request_id":"a1"}', "a1"),
])
def test_a_header_whose_request_id_is_not_plainly_in_its_place_reads_as_json_does(meta_json,
                                                                                   rid):
    entries = ('"delta":{"dtype":"F32","shape":[1,7],"data_offsets":[0,28]},'
               '"std":{"dtype":"F32","shape":[1,7],"data_offsets":[28,56]}')
    text = ('{"__metadata__":' + meta_json + "," + entries + "}").encode()
    message = struct.pack("<Q", len(text)) + text + b"\0" * 56
    first, seen = _same_as_parsed_afresh(decode_response, message)
    assert first[1] == rid
    assert seen is not None and seen[1] == (rid if rid != "a1" else "f00d")
    assert decode_response(message).request_id == rid


def test_the_header_cache_starts_again_when_full():
    d = np.zeros((1, 7), np.float32)
    for i in range(wire._HeaderCache.MAX * 2 + 3):
        res = decode_response(encode_response(d, d, f"r{i}", f"model{i}"))
        assert (res.request_id, res.model_version) == (f"r{i}", f"model{i}")
    assert len(wire._HEADERS._known) <= wire._HeaderCache.MAX


@given(st.data())
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_mutated_headers_seen_before_decode_as_a_fresh_parse_does(data):
    d = np.arange(14, dtype=np.float32).reshape(2, 7)
    kind = data.draw(st.sampled_from(["request", "response"]))
    good = bytearray(wire.encode_request(hobs(1), request_id="abc123") if kind == "request"
                     else wire.encode_response(d, d, "abc123", "m", done=d[:, 0]))
    n_header = struct.unpack("<Q", bytes(good[:8]))[0] + 8
    for _ in range(data.draw(st.integers(0, 4))):
        pos = data.draw(st.integers(8, n_header - 1))
        good[pos] = data.draw(st.sampled_from(b'"\\:,{}[]0123456789abcdefghijklmnopqrstuvwxyz '))
    spec = data.draw(st.sampled_from([None, MEMORY, PolicySpec(H, W)]))
    decode = (functools.partial(wire.decode_request, spec=spec) if kind == "request"
              else wire.decode_response)
    _same_as_parsed_afresh(decode, bytes(good))


def test_a_request_header_seen_before_is_checked_again_for_another_spec():
    message = encode_request(hobs(1), request_id="a1")
    for spec, field in [(MEMORY, None), (PolicySpec(H, W), "history"), (None, None),
                        (PolicySpec(H, W), "history"), (MEMORY, None),
                        (PolicySpec(H, W, history_length=L + 1), "history")]:
        try:
            req = decode_request(message, spec)
        except ContractError as e:
            assert e.field == field
        else:
            assert field is None and req.request_id == "a1"
    with pytest.raises(ContractError, match="tensors cover"):
        decode_request(message + b"\0" * 4, MEMORY)  # a header kept: the data still checked
