"""contract.zenoh_config: the one builder of every session's Zenoh configuration - defaults,
--zenoh-config FILE over them, the command line over both, and the TLS flags' checks."""

import json

import pytest
import zenoh

from gammapilot.common.zenoh_flags import split_endpoints
from gammapilot.contract.zenoh_config import (
    ZenohSettings,
    client_defaults,
    parse_json5,
    read_config_file,
)


def test_json5_as_zenoh_files_write_it():
    text = """
    // a comment
    {
      mode: 'client', /* block */ connect: { endpoints: ["tls/host:7447",], },
      "quoted": "a\\"b", hex: 0x10, neg: -1.5e2, inf: +Infinity, t: true, n: null,
    }
    """
    assert parse_json5(text) == {
        "mode": "client", "connect": {"endpoints": ["tls/host:7447"]}, "quoted": 'a"b',
        "hex": 16, "neg": -150.0, "inf": float("inf"), "t": True, "n": None}


@pytest.mark.parametrize("text, where", [("{mode: }", "line 1"), ("{\n a: 1,\n b 2}", "line 3"),
                                          ("[1, 2", "expected .,. or .]"), ("{} x", "after")])
def test_bad_json5_names_where(tmp_path, text, where):
    f = tmp_path / "z.json5"
    f.write_text(text)
    with pytest.raises(ValueError, match=rf"--zenoh-config: .*z.json5: not JSON5 .*{where}"):
        read_config_file(str(f))


def test_defaults_when_nothing_is_given():
    conf = ZenohSettings().to_dict("peer", ["tcp/127.0.0.1:7447"], [])
    assert conf["mode"] == "peer" and conf["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert conf["scouting"]["multicast"]["enabled"] is False
    assert conf["connect"]["retry"]["period_max_ms"] == 500


def test_the_service_has_shared_memory_off_unless_its_file_turns_it_on(tmp_path):
    from gammapilot.service.config import ServiceConfig

    def shm(**kw):
        conf = ServiceConfig(**kw).zenoh_settings().to_dict("peer", [], [])
        return conf["transport"]["shared_memory"]["enabled"]

    assert shm() is False
    f = tmp_path / "z.json5"
    f.write_text("{transport: {shared_memory: {enabled: true}}}")
    assert shm(zenoh_config=str(f)) is True
    assert "shared_memory" not in ZenohSettings().to_dict().get("transport", {})  # clients: Zenoh's
    conf = ServiceConfig().zenoh_settings().build(zenoh.Config)  # Zenoh takes it
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False


def test_the_file_wins_over_defaults_and_the_command_line_over_the_file(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("{mode: 'client', connect: {endpoints: ['tcp/10.0.0.1:7447']}, "
                 "scouting: {multicast: {enabled: true}}, transport: {link: {tls: "
                 "{root_ca_certificate: 'file-ca.pem'}}}}")
    conf = ZenohSettings(config_file=str(f)).to_dict("peer", [], ["tcp/127.0.0.1:7447"])
    assert conf["mode"] == "client" and conf["connect"]["endpoints"] == ["tcp/10.0.0.1:7447"]
    assert conf["scouting"]["multicast"]["enabled"] is True  # the file's, not the default
    ca = tmp_path / "ca.pem"
    ca.write_text("x")
    conf = ZenohSettings(config_file=str(f), mode="peer", connect=("tls/localhost:1",),
                         tls_ca=str(ca)).to_dict("peer", [], ["tcp/127.0.0.1:7447"])
    assert conf["mode"] == "peer" and conf["connect"]["endpoints"] == ["tls/localhost:1"]
    assert conf["transport"]["link"]["tls"]["root_ca_certificate"] == str(ca)


def test_tls_flags_fill_both_sides(tmp_path):
    for name in ("ca.pem", "me.pem", "me.key"):
        (tmp_path / name).write_text("x")
    s = ZenohSettings(listen=("tls/127.0.0.1:0",), connect=("tls/localhost:7447",),
                      tls_ca=str(tmp_path / "ca.pem"), tls_cert=str(tmp_path / "me.pem"),
                      tls_key=str(tmp_path / "me.key"), mtls=True)
    tls = s.to_dict()["transport"]["link"]["tls"]
    assert tls == {"root_ca_certificate": str(tmp_path / "ca.pem"),
                   "listen_certificate": str(tmp_path / "me.pem"),
                   "listen_private_key": str(tmp_path / "me.key"),
                   "connect_certificate": str(tmp_path / "me.pem"),
                   "connect_private_key": str(tmp_path / "me.key"), "enable_mtls": True}
    assert isinstance(s.build(zenoh.Config), zenoh.Config)


@pytest.mark.parametrize("kwargs, message", [
    ({"tls_ca": "ca.pem", "connect": ("tcp/127.0.0.1:7447",)}, "no tls/ endpoint"),
    ({"tls_cert": "me.pem", "connect": ("tls/localhost:1",)}, "give both"),
    ({"tls_ca": "nothing.pem", "connect": ("tls/localhost:1",)}, "--tls-ca: .*no such file"),
    ({"listen": ("tls/127.0.0.1:0",), "tls_ca": "ca.pem"}, "a TLS listener needs"),
    ({"connect": ("tls/localhost:1",), "tls_ca": "ca.pem", "mtls": True}, "--mtls: connecting"),
    ({"connect": ("tls/localhost",)}, "--connect: .*host:port"),
])
def test_bad_tls_combinations_name_the_flag(tmp_path, monkeypatch, kwargs, message):
    monkeypatch.chdir(tmp_path)
    for name in ("ca.pem", "me.pem", "me.key"):
        (tmp_path / name).write_text("x")
    with pytest.raises(ValueError, match=message):
        ZenohSettings(**kwargs).to_dict()


def test_zenoh_refusing_the_file_is_one_line_naming_it(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("{mode: 'peer', no_such_section: {x: 1}}")
    with pytest.raises(ValueError, match=r"--zenoh-config .*z.json5: Zenoh refuses") as info:
        ZenohSettings(config_file=str(f)).build(zenoh.Config)
    assert "\n" not in str(info.value)


def test_client_side_sessions_listen_in_the_protocol_they_connect_with():
    assert client_defaults(ZenohSettings())["listen"] == ("tcp/127.0.0.1:0",)
    tls = ZenohSettings(connect=("tls/localhost:7447",))
    assert client_defaults(tls)["listen"] == ("tls/127.0.0.1:0",)
    assert split_endpoints("a/b:1, c/d:2") == ("a/b:1", "c/d:2")
    assert split_endpoints(None) is None and split_endpoints("") == ()
    assert json.dumps(ZenohSettings().to_dict()["listen"]) == '{"endpoints": []}'


@pytest.mark.parametrize("command", [["serve", "--model", "m.onnx"], ["health"], ["router"],
                                     ["metrics"], ["rollout"]], ids=lambda c: c[0])
def test_every_command_that_opens_a_session_takes_the_security_flags(command):
    import gammapilot

    args = gammapilot.build_parser().parse_args([
        *command, "--zenoh-config", "z.json5", "--tls-ca", "ca.pem", "--tls-cert", "me.pem",
        "--tls-key", "me.key", "--mtls"])
    assert (args.zenoh_config, args.tls_ca, args.tls_cert, args.tls_key, args.mtls) == (
        "z.json5", "ca.pem", "me.pem", "me.key", True)


def test_serve_flags_reach_the_service_config(tmp_path):
    import gammapilot
    from gammapilot.service.cli import config_from_args

    for name in ("ca.pem", "me.pem", "me.key"):
        (tmp_path / name).write_text("x")
    f = tmp_path / "z.json5"
    f.write_text("{listen: {endpoints: ['tls/127.0.0.1:7999']}}")
    args = gammapilot.build_parser().parse_args([
        "serve", "--model", "m.onnx", "--zenoh-config", str(f), "--tls-ca",
        str(tmp_path / "ca.pem"), "--tls-cert", str(tmp_path / "me.pem"), "--tls-key",
        str(tmp_path / "me.key"), "--mtls"])
    cfg = config_from_args(args)
    listen, connect = cfg.zenoh_settings().endpoints(("tcp/127.0.0.1:7447",), ())
    assert listen == ["tls/127.0.0.1:7999"] and connect == []  # the file's, not the default
    args.listen = ["tcp/127.0.0.1:7447"]
    with pytest.raises(ValueError, match="no tls/ endpoint"):
        config_from_args(args)  # TLS flags and only a plain endpoint: refused
