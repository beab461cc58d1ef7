"""common.zenoh_config: the one builder of every session's Zenoh configuration - defaults,
--zenoh-config FILE over them, the command line over both, and the TLS flags' checks."""

import pytest
import zenoh

from gammapilot.common.zenoh_config import (
    ZenohSettings,
    client_defaults,
    config_value,
    read_config_file,
)
from gammapilot.common.zenoh_flags import split_endpoints


def test_zenoh_reads_the_file_as_zenoh_files_are_written(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("""
    // a comment
    {
      mode: 'client', /* block */ connect: { endpoints: ["tcp/host:7447",], },
      "queries_default_timeout": 0x10, scouting: {multicast: {enabled: true,},},
    }
    """)
    conf = ZenohSettings(config_file=str(f)).build()
    assert config_value(conf, "mode") == "client"
    assert config_value(conf, "connect/endpoints") == ["tcp/host:7447"]
    assert config_value(conf, "queries_default_timeout") == 16
    assert config_value(conf, "scouting/multicast/enabled") is True  # the file's, not ours


@pytest.mark.parametrize("text, where", [("{mode: }", "line 1 column 8"),
                                          ("{\n a: 1,\n b 2}", r"line \d+ column \d+"),
                                          ("[1, 2", r"line 1 column \d+"),
                                          ("{} x", "line 1 column 4: expected EOI"),
                                          ("{mode: 'bogus'}", "line 1 column 8: unknown variant")])
def test_a_file_zenoh_refuses_is_one_line_naming_it_and_where(tmp_path, text, where):
    f = tmp_path / "z.json5"
    f.write_text(text)
    with pytest.raises(ValueError, match=rf"^--zenoh-config .*z.json5: Zenoh refuses this "
                                         rf"configuration: {where}") as info:
        read_config_file(str(f))
    assert "\n" not in str(info.value) and ".rs:" not in str(info.value)


@pytest.mark.parametrize("name, message", [("absent.json5", "file not found"),
                                           ("folder", "is a folder"),
                                           ("z.conf", "Unsupported file type '.conf'")])
def test_a_file_zenoh_cannot_read_is_named(tmp_path, name, message):
    (tmp_path / "folder").mkdir()
    (tmp_path / "z.conf").write_text("{mode: 'peer'}")
    with pytest.raises(ValueError, match=rf"^--zenoh-config {tmp_path}/{name}: .*{message}"):
        ZenohSettings(config_file=str(tmp_path / name)).build()


def test_a_yaml_file_wins_where_it_differs_from_zenohs_defaults(tmp_path):
    f = tmp_path / "z.yaml"
    f.write_text("mode: client\nscouting:\n  multicast:\n    enabled: true\n")
    conf = ZenohSettings(config_file=str(f)).build("peer", [], [])
    assert config_value(conf, "mode") == "client"
    assert config_value(conf, "scouting/multicast/enabled") is True


def test_defaults_when_nothing_is_given():
    conf = ZenohSettings().build("peer", ["tcp/127.0.0.1:7447"], [])
    assert config_value(conf, "mode") == "peer"
    assert config_value(conf, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert config_value(conf, "scouting/multicast/enabled") is False
    assert config_value(conf, "connect/retry")["period_max_ms"] == 500


def test_the_service_has_shared_memory_off_unless_its_file_turns_it_on(tmp_path):
    from gammapilot.service.config import ServiceConfig

    def shm(**kw):
        conf = ServiceConfig(**kw).zenoh_settings().build("peer", [], [])
        return config_value(conf, "transport/shared_memory/enabled")

    assert shm() is False
    f = tmp_path / "z.json5"
    f.write_text("{transport: {shared_memory: {enabled: true}}}")  # Zenoh's default, said
    assert shm(zenoh_config=str(f)) is True
    default = config_value(zenoh.Config(), "transport/shared_memory/enabled")
    assert config_value(ZenohSettings().build(), "transport/shared_memory/enabled") is default


def test_the_file_wins_over_defaults_and_the_command_line_over_the_file(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("{mode: 'client', connect: {endpoints: ['tcp/10.0.0.1:7447']}, "
                 "scouting: {multicast: {enabled: true}}, transport: {link: {tls: "
                 "{root_ca_certificate: 'file-ca.pem'}}}}")
    conf = ZenohSettings(config_file=str(f)).build("peer", [], ["tcp/127.0.0.1:7447"])
    assert config_value(conf, "mode") == "client"
    assert config_value(conf, "connect/endpoints") == ["tcp/10.0.0.1:7447"]
    assert config_value(conf, "scouting/multicast/enabled") is True  # the file's, not ours
    ca = tmp_path / "ca.pem"
    ca.write_text("x")
    conf = ZenohSettings(config_file=str(f), mode="peer", connect=("tls/localhost:1",),
                         tls_ca=str(ca)).build("peer", [], ["tcp/127.0.0.1:7447"])
    assert config_value(conf, "mode") == "peer"
    assert config_value(conf, "connect/endpoints") == ["tls/localhost:1"]
    assert config_value(conf, "transport/link/tls/root_ca_certificate") == str(ca)


def test_tls_flags_fill_both_sides(tmp_path):
    for name in ("ca.pem", "me.pem", "me.key"):
        (tmp_path / name).write_text("x")
    s = ZenohSettings(listen=("tls/127.0.0.1:0",), connect=("tls/localhost:7447",),
                      tls_ca=str(tmp_path / "ca.pem"), tls_cert=str(tmp_path / "me.pem"),
                      tls_key=str(tmp_path / "me.key"), mtls=True)
    tls = {k: v for k, v in config_value(s.build(), "transport/link/tls").items()
           if v is not None}
    assert tls == {"root_ca_certificate": str(tmp_path / "ca.pem"),
                   "listen_certificate": str(tmp_path / "me.pem"),
                   "listen_private_key": str(tmp_path / "me.key"),
                   "connect_certificate": str(tmp_path / "me.pem"),
                   "connect_private_key": str(tmp_path / "me.key"), "enable_mtls": True}
    assert isinstance(s.build(), zenoh.Config)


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
        ZenohSettings(**kwargs).build()


def test_zenoh_refusing_the_file_is_one_line_naming_it(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("{mode: 'peer', no_such_section: {x: 1}}")
    with pytest.raises(ValueError, match=r"--zenoh-config .*z.json5: Zenoh refuses .*"
                                         r"unknown field `no_such_section`") as info:
        ZenohSettings(config_file=str(f)).build()
    assert "\n" not in str(info.value)


def test_client_side_sessions_listen_in_the_protocol_they_connect_with():
    assert client_defaults(ZenohSettings())["listen"] == ("tcp/127.0.0.1:0",)
    tls = ZenohSettings(connect=("tls/localhost:7447",))
    assert client_defaults(tls)["listen"] == ("tls/127.0.0.1:0",)
    assert split_endpoints("a/b:1, c/d:2") == ("a/b:1", "c/d:2")
    assert split_endpoints(None) is None and split_endpoints("") == ()
    assert config_value(ZenohSettings().build(), "listen/endpoints") == []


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
