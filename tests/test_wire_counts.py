"""Wire protocol 3: the request tensor count_rate, its checks, its versions, and a service that
serves a model reading it (docs/wire.md, "What changed from version 2")."""

from __future__ import annotations

import json
import struct

import numpy as np
import onnx
import pytest
import safetensors.numpy
from onnx import TensorProto, helper, numpy_helper

import gammapilot
from gammapilot.client import PolicyClient, ServerError
from gammapilot.contract import wire
from gammapilot.contract.errors import ContractError, ErrorCode
from gammapilot.contract.spec import (
    PolicySpec,
    _check_observation,
    _plainly_valid,
    count_rates,
    example_observation,
    plain_sizes,
    validate_observation,
)
from gammapilot.contract.wire import decode_request, decode_response, encode_request
from gammapilot.service.config import ServiceConfig
from gammapilot.service.model import ModelLoadError, PolicyModel
from gammapilot.service.server import PolicyService, needs
from tests.onnx_fixtures import build_policy_model, reference_done, reference_outputs
from tests.service_fixtures import endpoint, free_port
from tests.test_wire import _as_json_dumps_writes

H, W, L = 12, 16, 4
COUNTS = PolicySpec(H, W, history_length=L, history_stride=5, stop_output=True,
                    count_input=True)
MEMORY = PolicySpec(H, W, history_length=L, history_stride=5, stop_output=True)
PLAIN = PolicySpec(H, W)


def cobs(batch=2, seed=0, length=L):
    """A valid observation with history and count_rate, batched."""
    return example_observation(batch, H, W, seed, history_length=length, counts=True)


def single(o):
    return {k: v[0] for k, v in o.items()}


def without_counts(o):
    return {k: v for k, v in o.items() if k != "count_rate"}


def raw(tensors, protocol):
    """A request as the safetensors library writes it, in `protocol`."""
    return safetensors.numpy.save(
        {k: np.ascontiguousarray(v) for k, v in tensors.items()},
        metadata={"protocol": protocol, "kind": "request", "request_id": "c1"})


def refused(fn, code, field):
    with pytest.raises(ContractError) as info:
        fn()
    assert (info.value.code, info.value.field) == (code, field), info.value
    return info.value


def header_of(data: bytes) -> dict:
    return json.loads(data[8 : 8 + struct.unpack("<Q", data[:8])[0]])


# --- round trips --------------------------------------------------------------------------


@pytest.mark.parametrize("batch", [1, 3])
@pytest.mark.parametrize("spec", [COUNTS, None])
def test_a_v3_request_with_count_rate_round_trips_batched(batch, spec):
    o = cobs(batch, seed=batch)
    data = encode_request(o, request_id="c3", spec=spec)
    header = header_of(data)
    assert header["__metadata__"]["protocol"] == "3"
    assert header["count_rate"] == {**header["count_rate"], "dtype": "F32", "shape": [batch, L]}
    for decode_spec in (COUNTS, None):
        req = decode_request(data, decode_spec)
        assert (req.protocol, req.request_id, req.batch_size) == ("3", "c3", batch)
        assert list(req.obs) == list(COUNTS.obs_keys)
        assert req.obs["count_rate"].dtype == np.float32
        for k, v in o.items():
            np.testing.assert_array_equal(req.obs[k], v)
    loaded = safetensors.numpy.load(data)  # what any safetensors reader sees
    np.testing.assert_array_equal(loaded["count_rate"], o["count_rate"])


def test_a_single_v3_observation_omits_the_batch_axis_on_count_rate_too():
    one = single(cobs(1, seed=4))
    assert one["count_rate"].shape == (L,)
    for data in (encode_request(one, request_id="s1", spec=COUNTS), raw(one, "3")):
        req = decode_request(data, COUNTS)
        assert req.obs["count_rate"].shape == (1, L) and req.obs["pose"].shape == (1, 7)
        np.testing.assert_array_equal(req.obs["count_rate"][0], one["count_rate"])


@pytest.mark.parametrize("spec", [COUNTS, None])
def test_the_fast_encoder_writes_the_documented_layout_with_count_rate(spec):
    # again after other layouts: the header entries kept per layout never serve another
    for batch, length in [(1, L), (3, L), (2, 2), (1, L)]:
        if spec is not None and length != L:
            continue
        o = cobs(batch, seed=batch, length=length)
        forms = [o, {**o, "count_rate": np.asfortranarray(o["count_rate"])}]
        if batch == 1:
            forms += [single(form) for form in forms]
        for form in forms:
            meta = {"protocol": "3", "kind": "request", "request_id": "f1"}
            assert encode_request(form, request_id="f1", spec=spec) == _as_json_dumps_writes(
                {k: v.reshape(o[k].shape) for k, v in form.items()}, meta)
    sizes = plain_sizes(o, spec)
    assert sizes == (1, H, W, L, True)
    assert plain_sizes(without_counts(o), spec if spec is None else MEMORY) == (1, H, W, L, False)


# --- versions ----------------------------------------------------------------------------


def test_a_request_goes_out_in_the_lowest_version_that_carries_it():
    o = cobs(2)
    assert wire.request_protocol(o) == "3"
    assert wire.request_protocol(without_counts(o)) == "2"
    assert wire.request_protocol(example_observation(1, H, W)) == "2"
    assert header_of(encode_request(o))["__metadata__"]["protocol"] == "3"
    assert header_of(encode_request(without_counts(o)))["__metadata__"]["protocol"] == "2"
    assert header_of(encode_request(without_counts(o), protocol="3"))["__metadata__"][
        "protocol"] == "3"


@pytest.mark.parametrize("spec", [PLAIN, MEMORY, None])
def test_v1_and_v2_requests_without_counts_are_unchanged(spec):
    """A client that sends no count_rate writes, and reads back, what it did before version 3."""
    length = 0 if spec is PLAIN else L
    o = example_observation(2, H, W, 3, history_length=length)
    data = encode_request(o, request_id="u1", spec=spec)
    meta = {"protocol": "2", "kind": "request", "request_id": "u1"}
    assert data == _as_json_dumps_writes(o, meta)
    assert decode_request(data, spec).protocol == "2"
    if not length:
        one = encode_request(o, request_id="u1", spec=spec, protocol="1")
        assert decode_request(one, spec).protocol == "1"
    d = np.arange(14, dtype=np.float32).reshape(2, 7)
    res = decode_response(wire.encode_response(d, d, "u1", "m", done=d[:, 0]))
    assert res.protocol == "2" and res.done is not None


def test_a_service_that_speaks_only_1_and_2_reads_what_a_client_without_counts_writes(
        monkeypatch):
    o = cobs(1)
    old = encode_request(without_counts(o))
    new = encode_request(o)
    monkeypatch.setattr(wire, "SUPPORTED_PROTOCOLS", ("1", "2"))
    assert decode_request(old, MEMORY).protocol == "2"
    err = refused(lambda: decode_request(new), ErrorCode.BAD_VERSION, "protocol")
    assert "'3'" in err.message


def test_version_3_responses_are_version_2_s():
    d = np.arange(21, dtype=np.float32).reshape(3, 7) / 100
    done = np.array([0.1, 0.5, 0.9], np.float32)
    v2 = wire.encode_response(d, d, "r", "m", done=done, protocol="2")
    v3 = wire.encode_response(d, d, "r", "m", done=done, protocol="3")
    assert v3 == v2.replace(b'"protocol":"2"', b'"protocol":"3"')
    res = decode_response(v3)
    assert res.protocol == "3"
    np.testing.assert_array_equal(res.done, done)


# --- refusals ----------------------------------------------------------------------------


@pytest.mark.parametrize("protocol", ["1", "2"])
def test_protocols_1_and_2_refuse_count_rate_on_encode(protocol):
    for o in (cobs(2), single(cobs(1))):
        for spec in (None, COUNTS):
            err = refused(lambda o=o, spec=spec: encode_request(o, spec=spec, protocol=protocol),
                          ErrorCode.UNKNOWN_FIELD, "count_rate")
            assert f"protocol {protocol}" in err.message and "protocol 3" in err.message


@pytest.mark.parametrize("protocol", ["1", "2"])
def test_protocols_1_and_2_refuse_count_rate_on_decode(protocol):
    o = cobs(2) if protocol == "2" else {k: v for k, v in cobs(2).items() if k != "history"}
    for spec, says in [(None, "send it in protocol 3"), (COUNTS, "send it in protocol 3"),
                       (MEMORY, "does not read the probe's counts"),
                       (PLAIN, "does not read the probe's counts")]:
        err = refused(lambda spec=spec: decode_request(raw(o, protocol), spec),
                      ErrorCode.UNKNOWN_FIELD, "count_rate")
        assert f"protocol {protocol} has no count_rate" in err.message and says in err.message


def test_a_count_model_without_count_rate_is_missing_field_saying_what_to_send():
    o = without_counts(cobs(2))
    err = refused(lambda: decode_request(raw(o, "2"), COUNTS), ErrorCode.MISSING_FIELD,
                  "count_rate")
    assert f"count_rate [B, {L}]" in err.message and "5 ticks" in err.message
    assert "send protocol 3" in err.message
    err = refused(lambda: decode_request(raw(o, "3"), COUNTS), ErrorCode.MISSING_FIELD,
                  "count_rate")
    assert f"count_rate [B, {L}]" in err.message and "protocol" not in err.message
    # protocol 1 carries neither: history is named first, and the version that carries both
    plain = example_observation(2, H, W, 0)
    err = refused(lambda: decode_request(raw(plain, "1"), COUNTS), ErrorCode.MISSING_FIELD,
                  "history")
    assert "send protocol 3" in err.message
    # a model with memory alone still says protocol 2
    err = refused(lambda: decode_request(raw(plain, "1"), MEMORY), ErrorCode.MISSING_FIELD,
                  "history")
    assert "send protocol 2" in err.message
    for spec in (COUNTS, None):  # the encoder names it too (the spec's check)
        if spec is not None:
            refused(lambda spec=spec: encode_request(o, spec=spec), ErrorCode.MISSING_FIELD,
                    "count_rate")
            refused(lambda spec=spec: validate_observation(o, spec), ErrorCode.MISSING_FIELD,
                    "count_rate")


@pytest.mark.parametrize("spec", [MEMORY, PLAIN])
def test_count_rate_to_a_model_that_reads_no_counts_is_unknown_field(spec):
    o = cobs(2) if spec is MEMORY else {k: v for k, v in cobs(2).items() if k != "history"}
    err = refused(lambda: decode_request(raw(o, "3"), spec), ErrorCode.UNKNOWN_FIELD,
                  "count_rate")
    assert "does not read the probe's counts" in err.message
    if spec is MEMORY:
        refused(lambda: encode_request(o, spec=spec), ErrorCode.UNKNOWN_FIELD, "count_rate")
        refused(lambda: validate_observation(o, spec), ErrorCode.UNKNOWN_FIELD, "count_rate")


def test_without_a_spec_count_rate_comes_only_beside_history():
    o = {k: v for k, v in cobs(2).items() if k != "history"}
    for check in (lambda: validate_observation(o), lambda: encode_request(o),
                  lambda: decode_request(raw(o, "3")),
                  lambda: validate_observation(single({k: v[:1] for k, v in o.items()}))):
        err = refused(check, ErrorCode.UNKNOWN_FIELD, "count_rate")
        assert "beside history" in err.message
    assert "count_rate" not in validate_observation(without_counts(cobs(2)))  # optional


def test_count_rate_of_the_wrong_length_rank_or_dtype():
    o = cobs(2)
    o["count_rate"] = o["count_rate"][:, :3].copy()
    for check in (lambda: decode_request(raw(o, "3"), COUNTS), lambda: encode_request(o)):
        err = refused(check, ErrorCode.BAD_SHAPE, "count_rate")
        assert "expected shape [2, 4], got [2, 3]" in err.message
    one = single(cobs(1))
    one["count_rate"] = one["count_rate"][:3].copy()
    err = refused(lambda: validate_observation(one, COUNTS), ErrorCode.BAD_SHAPE, "count_rate")
    assert "expected shape [4], got [3]" in err.message
    one = single(cobs(1))
    one["count_rate"] = cobs(1)["count_rate"]  # batched count_rate beside an unbatched pose
    refused(lambda: decode_request(raw(one, "3"), COUNTS), ErrorCode.BAD_SHAPE, "count_rate")
    o = cobs(2)
    o["count_rate"] = o["count_rate"][None].copy()
    err = refused(lambda: decode_request(raw(o, "3"), COUNTS), ErrorCode.BAD_SHAPE, "count_rate")
    assert "rank" in err.message
    o = cobs(2)
    o["count_rate"] = o["count_rate"].astype(np.float64)
    refused(lambda: validate_observation(o, COUNTS), ErrorCode.BAD_DTYPE, "count_rate")
    o["count_rate"] = o["count_rate"].astype(np.uint8)
    refused(lambda: decode_request(raw(o, "3"), COUNTS), ErrorCode.BAD_DTYPE, "count_rate")
    # another history length than the spec's: history is named first
    refused(lambda: decode_request(raw(cobs(2, length=3), "3"), COUNTS), ErrorCode.BAD_SHAPE,
            "history")


@pytest.mark.parametrize("value, code", [(np.nan, ErrorCode.NON_FINITE),
                                         (np.inf, ErrorCode.NON_FINITE),
                                         (-np.inf, ErrorCode.NON_FINITE),
                                         (-1.0, ErrorCode.BAD_VALUE),
                                         (-1e-30, ErrorCode.BAD_VALUE)])
def test_count_rate_must_be_finite_and_not_negative(value, code):
    o = cobs(2)
    o["count_rate"][1, 2] = value
    for spec in (COUNTS, None):
        err = refused(lambda spec=spec: decode_request(raw(o, "3"), spec), code, "count_rate")
        if code is ErrorCode.BAD_VALUE:
            assert ">= 0 counts/s" in err.message
        refused(lambda spec=spec: encode_request(o, spec=spec), code, "count_rate")


def test_zero_and_minus_zero_count_rates_are_valid():
    o = cobs(2)
    o["count_rate"][:] = 0.0
    o["count_rate"][0, 1] = -0.0
    assert validate_observation(o, COUNTS)["count_rate"].shape == (2, L)
    assert decode_request(encode_request(o, spec=COUNTS), COUNTS).protocol == "3"
    # the client's own rates: 0 at the scan's first tick
    rates = count_rates(np.array([3.0, 5.0]), 0, L, 5, 0.1)
    np.testing.assert_array_equal(rates, np.zeros(L, np.float32))
    one = single(cobs(1))
    one["count_rate"] = rates
    validate_observation(one, COUNTS)


def test_count_rates_worked_example_of_docs_wire_md():
    """L = 4, S = 5 at 10 Hz, c_k = k counts at tick k: the windows of docs/wire.md's table."""
    c = np.arange(40, dtype=np.float64)
    for t, want in [(0, [0, 0, 0, 0]), (3, [10, 10, 10, 10]), (7, [20, 20, 20, 40]),
                    (30, [120, 170, 220, 270])]:
        np.testing.assert_allclose(count_rates(c, t, 4, 5, 0.1), want, rtol=1e-6)


def test_a_count_header_seen_before_is_checked_again_for_another_spec():
    message = encode_request(cobs(1), request_id="h1")
    for spec, field in [(COUNTS, None), (MEMORY, "count_rate"), (None, None), (PLAIN, "count_rate"),
                        (COUNTS, None), (PolicySpec(H, W, history_length=L + 1,
                                                    count_input=True), "history")]:
        try:
            req = decode_request(message, spec)
        except ContractError as e:
            assert e.field == field
        else:
            assert field is None and req.request_id == "h1"


# --- the fast path and the reference agree -------------------------------------------------


def _count_variants(spec):
    """Observations with count_rate on and just past its limits, single and batched, and a few
    with it where it does not belong: what the fast path must accept or leave to the full check.
    """
    h, w = (spec.height, spec.width) if spec is not None else (H, W)
    length = spec.history_length if spec is not None and spec.history_length else 3
    for batch in (1, 3):
        base = example_observation(batch, h, w, seed=batch, history_length=length, counts=True)
        yield base
        yield single(base) if batch == 1 else base
        for change in [
            lambda a: a.__setitem__((0, 0), 0.0),  # the limit: valid
            lambda a: a.__setitem__((0, 1), -0.0),  # valid; the fast path leaves it
            lambda a: a.__setitem__((0, 1), np.finfo(np.float32).max),  # finite: valid
            lambda a: a.__setitem__((0, 1), np.finfo(np.float32).tiny / 4),  # subnormal: valid
            lambda a: a.__setitem__((0, 1), -np.finfo(np.float32).tiny / 4),
            lambda a: a.__setitem__((0, 0), -1.0),
            lambda a: a.__setitem__((0, -1), np.nan),
            lambda a: a.__setitem__((0, -1), np.inf),
            lambda a: a.__setitem__((0, -1), -np.inf),
        ]:
            obs = {k: v.copy() for k, v in base.items()}
            change(obs["count_rate"])
            yield obs
            yield single(obs) if batch == 1 else obs
        yield without_counts(base)
        yield {k: v for k, v in base.items() if k != "history"}
        yield {**base, "count_rate": base["count_rate"][:, :-1]}
        yield {**base, "count_rate": base["count_rate"][None]}
        yield {**base, "count_rate": base["count_rate"].astype(">f4")}
        yield {**base, "count_rate": base["count_rate"].astype(np.float64)}
        yield {**base, "count_rate": base["count_rate"].tolist()}
        yield {**base, "count_rate": np.asfortranarray(base["count_rate"])}
        yield {**base, "count_rate": base["count_rate"][:, ::-1]}  # not contiguous: valid
        yield {**base, "count_rate": np.broadcast_to(base["count_rate"][:1], (batch, length))}
        yield {**base, "history": base["history"][:, :-1]}


@pytest.mark.parametrize("spec", [None, COUNTS, MEMORY, PLAIN,
                                  PolicySpec(8, 8, history_length=2, count_input=True)])
def test_the_fast_path_accepts_only_what_the_full_check_accepts_with_counts(spec):
    taken = accepted = 0
    for obs in _count_variants(spec):
        fast = _plainly_valid(obs, spec)
        taken += fast is not None
        try:
            full = _check_observation(obs, spec)
        except ContractError:
            assert fast is None
            continue
        accepted += 1
        if fast is not None:
            assert list(fast) == list(full)
            for k in full:
                assert fast[k].dtype == full[k].dtype and np.array_equal(fast[k], full[k])
    if spec is None or spec.count_input:
        assert taken >= 10 and accepted > taken  # the plain ones took it; -0.0 did not
    else:
        # only the observations without count_rate pass: those of the memory spec's shapes
        assert taken == accepted == (2 if spec is MEMORY else 0)


# --- the command line ---------------------------------------------------------------------


def test_wire_example_with_counts_is_protocol_3_and_checks(tmp_path, capsys):
    args = ["wire", "example", "--out-dir", str(tmp_path), "--batch", "2", "--history", "4",
            "--counts"]
    assert gammapilot.main(args) == 0
    data = (tmp_path / "request.safetensors").read_bytes()
    req = decode_request(data, PolicySpec(history_length=4, count_input=True))
    assert req.protocol == "3" and req.obs["count_rate"].shape == (2, 4)
    assert np.all(req.obs["count_rate"] >= 0)
    capsys.readouterr()
    assert gammapilot.main(["wire", "check", str(tmp_path / "request.safetensors")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["protocol"] == "3" and out["tensors"]["count_rate"] == "float32[2, 4]"
    assert gammapilot.main(["wire", "check", str(tmp_path / "response.safetensors")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["protocol"] == "3" and out["done"] == [0.25, 0.25]
    # without --counts the example is written as before: protocol 2
    assert gammapilot.main(["wire", "example", "--out-dir", str(tmp_path), "--history", "4"]) == 0
    assert decode_request((tmp_path / "request.safetensors").read_bytes()).protocol == "2"


def test_wire_check_refuses_a_version_2_message_carrying_count_rate(tmp_path, capsys):
    path = tmp_path / "old.safetensors"
    path.write_bytes(raw(cobs(1), "2"))
    assert gammapilot.main(["wire", "check", str(path)]) == 1
    err = capsys.readouterr().err
    assert "[unknown_field]" in err and "count_rate" in err and "protocol 3" in err


@pytest.mark.parametrize("extra, says", [
    ([], "--counts needs --history L"),
    (["--history", "4", "--protocol", "2"], "--counts needs protocol 3"),
    (["--history", "4", "--protocol", "1"], "--counts needs protocol 3"),
])
def test_wire_example_counts_needs_history_and_protocol_3(tmp_path, capsys, extra, says):
    assert gammapilot.main(["wire", "example", "--out-dir", str(tmp_path / "w"), "--counts",
                            *extra]) == 1
    assert says in capsys.readouterr().err
    assert not (tmp_path / "w").exists()


def test_spec_with_counts(capsys):
    assert gammapilot.main(["spec", "--history", "4", "--counts"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["count_input"] is True and d["observation"]["count_rate"]["shape"] == ["B", 4]
    assert gammapilot.main(["spec", "--counts"]) == 1
    assert "--counts needs --history" in capsys.readouterr().err


# --- the service ---------------------------------------------------------------------------


SPEC = PolicySpec(16, 16, history_length=L, history_stride=5, stop_output=True,
                  count_input=True)
C_COUNT = (np.arange(1, 8, dtype=np.float32) * 1e-5)  # delta += mean(count_rate) * C_COUNT


def count_model(spec: PolicySpec = SPEC) -> onnx.ModelProto:
    """The fixture policy (tests/onnx_fixtures) with the input count_rate [B, L] appended (the
    inputs in `spec.obs_keys` order) and mean(count_rate over L) * C_COUNT added to delta."""
    graph_spec = PolicySpec(spec.height, spec.width, history_length=spec.history_length,
                            history_stride=spec.history_stride, stop_output=spec.stop_output)
    model = build_policy_model(spec=spec, graph_spec=graph_spec)
    g = model.graph
    g.input.append(helper.make_tensor_value_info("count_rate", TensorProto.FLOAT,
                                                 ["batch", spec.history_length]))
    g.initializer.append(numpy_helper.from_array(C_COUNT, "c_count"))
    (at,) = [i for i, n in enumerate(g.node) if list(n.output) == ["delta"]]
    acc = g.node[at].input[0]
    new = [helper.make_node("ReduceMean", ["count_rate"], ["count_m"], axes=[1], keepdims=1),
           helper.make_node("Mul", ["count_m", "c_count"], ["count_t"]),
           helper.make_node("Add", [acc, "count_t"], ["acc_count"])]
    for j, node in enumerate(new):
        g.node.insert(at + j, node)
    g.node[at + len(new)].input[0] = "acc_count"
    onnx.checker.check_model(model)
    return model


def reference_with_counts(obs):
    delta, std = reference_outputs(obs)
    rates = np.asarray(obs["count_rate"], np.float32).reshape(delta.shape[0], -1)
    return delta + rates.mean(1, keepdims=True) * C_COUNT, std


def sobs(batch=2, seed=0):
    return example_observation(batch, 16, 16, seed, history_length=L, counts=True)


@pytest.fixture(scope="module")
def count_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("cm") / "counts.onnx"
    onnx.save(count_model(), str(path))
    return path


def test_the_service_model_feeds_count_rate_to_a_count_aware_graph(count_path):
    model = PolicyModel(count_path, intra_threads=1)
    assert model.spec == SPEC
    assert [i.name for i in model.session.get_inputs()] == list(SPEC.obs_keys)
    obs = sobs(3, seed=2)
    delta, _, done = model.run(obs)
    np.testing.assert_allclose(delta, reference_with_counts(obs)[0], atol=1e-6)
    np.testing.assert_allclose(done, reference_done(obs), atol=1e-6)
    more = {**obs, "count_rate": obs["count_rate"] + 100.0}  # the rates reach the output
    np.testing.assert_allclose(model.run(more)[0] - delta, np.broadcast_to(C_COUNT * 100, (3, 7)),
                               atol=1e-6)


def test_a_graph_without_count_rate_for_a_count_spec_does_not_load(tmp_path):
    path = tmp_path / "bad.onnx"
    onnx.save(build_policy_model(spec=SPEC, graph_spec=PolicySpec(
        16, 16, history_length=L, history_stride=5, stop_output=True)), str(path))
    with pytest.raises(ModelLoadError, match="count_input"):
        PolicyModel(path)
    wrong = count_model()
    for i in wrong.graph.input:
        if i.name == "count_rate":
            i.type.tensor_type.shape.dim[1].dim_value = L + 1
    onnx.save(wrong, str(path))
    with pytest.raises(ModelLoadError, match="input 'count_rate' has shape"):
        PolicyModel(path)


@pytest.fixture(scope="module")
def count_running(count_path):
    port = free_port()
    cfg = ServiceConfig(model=str(count_path), listen=(endpoint(port),), ort_intra_threads=1,
                        metrics_port=0)
    with (
        PolicyService(cfg) as svc,
        PolicyClient(connect=endpoint(port), timeout_s=5.0) as client,
    ):
        client.wait_ready(10)
        yield svc, client


def test_the_service_answers_a_v3_request_to_a_count_aware_model(count_running):
    _, client = count_running
    obs = sobs(3, seed=5)
    pred = client.predict_batch(obs)  # the client writes protocol 3: it carries count_rate
    np.testing.assert_allclose(pred.delta, reference_with_counts(obs)[0], atol=1e-6)
    np.testing.assert_allclose(pred.done, reference_done(obs), atol=1e-6)
    one = client.predict(single(sobs(1, seed=6)))
    np.testing.assert_allclose(one.delta, reference_with_counts(sobs(1, seed=6))[0][0],
                               atol=1e-6)
    res = decode_response(client.send_raw(encode_request(obs, request_id="v3")))
    assert (res.protocol, res.request_id) == ("3", "v3") and res.done.shape == (3,)
    np.testing.assert_allclose(res.delta, pred.delta, atol=1e-7)


def test_the_service_refuses_a_v2_request_to_a_count_aware_model(count_running):
    _, client = count_running
    old = without_counts(sobs(1))
    with pytest.raises(ServerError) as info:  # a client without count_rate writes protocol 2
        client.predict_batch(old)
    assert (info.value.code, info.value.field) == ("missing_field", "count_rate")
    assert "count_rate [B, 4]" in info.value.error.message
    assert "send protocol 3" in info.value.error.message
    with pytest.raises(ServerError) as info:
        client.send_raw(raw(sobs(1), "2"))
    assert (info.value.code, info.value.field) == ("unknown_field", "count_rate")
    with pytest.raises(ServerError) as info:
        client.send_raw(raw({**sobs(1), "count_rate": np.full((1, L), -5, np.float32)}, "3"))
    assert (info.value.code, info.value.field) == ("bad_value", "count_rate")
    assert client.predict_batch(sobs(1)).done.shape == (1,)  # and it still serves


def test_the_count_model_s_card_says_what_to_send(count_running):
    card = count_running[1].info()
    assert card["protocol"] == "3" and card["protocols"] == ["1", "2", "3"]
    assert card["needs"]["observation"] == ["rgb", "depth", "mask", "pose", "history",
                                            "count_rate"]
    assert card["needs"]["count_input"] is True and card["needs"]["history_length"] == L
    assert card["spec"]["observation"]["count_rate"] == {"dtype": "float32",
                                                         "shape": ["B", L]}
    assert needs(PLAIN)["count_input"] is False
