"""Configuration: presets, stored configs read back, unknown and removed options."""

from __future__ import annotations

import hashlib
import json

import pytest

from gammapilot.training.configuration_gamma import (
    PRESETS,
    REMOVED_POLICY_SETTINGS,
    REMOVED_POLICY_SWITCHES,
    ExperimentConfig,
    RemovedOptionError,
    preset,
)


def old_config_dict(name: str = "cpu", **on) -> dict:
    """A preset as a version before the removal wrote it: with the removed options, off unless
    given in `on`."""
    d = preset(name).to_dict()
    d["policy"].update(context_crop_m=0.0, context_size=32, context_inputs=["mask"],
                       context_channels=32, mirror_augment=False, feature_dropout=0.0)
    d["policy"].update(on)
    return d


def test_a_stored_config_with_an_unknown_option_is_refused_by_name():
    d = preset("cpu").to_dict()
    assert ExperimentConfig.from_dict(d) == preset("cpu")
    d["policy"]["warp_drive"] = 1
    with pytest.raises(ValueError, match=r"policy: unknown option.*warp_drive"):
        ExperimentConfig.from_dict(d)
    d = preset("cpu").to_dict()
    d["train"]["augment"]["sparkle"] = 0.5
    with pytest.raises(ValueError, match=r"train\.augment: unknown option.*sparkle"):
        ExperimentConfig.from_dict(d)


@pytest.mark.parametrize("name", PRESETS)
def test_an_old_config_with_the_removed_options_off_reads_as_the_same_config(name):
    old = old_config_dict(name)
    old_sha = hashlib.sha256(json.dumps(old, sort_keys=True).encode()).hexdigest()
    cfg = ExperimentConfig.from_dict(old)
    assert cfg == preset(name)
    # the hash is this version's for that config (the old one hashed the removed keys too)
    assert cfg.sha256() == preset(name).sha256() != old_sha
    assert not set(REMOVED_POLICY_SWITCHES) & set(cfg.to_dict()["policy"])
    assert not set(REMOVED_POLICY_SETTINGS) & set(cfg.to_dict()["policy"])


@pytest.mark.parametrize("option, value", [("context_crop_m", 0.16), ("mirror_augment", True),
                                           ("feature_dropout", 0.3)])
def test_an_old_config_with_a_removed_option_on_is_refused_by_name(option, value):
    with pytest.raises(RemovedOptionError, match=f"{option} = .* was removed") as err:
        ExperimentConfig.from_dict(old_config_dict(**{option: value}))
    assert (err.value.section, err.value.option, err.value.value) == ("policy", option, value)


def test_the_removed_context_windows_settings_are_dropped_while_the_window_was_off():
    # they shaped only that window: with context_crop_m 0 the network did not depend on them
    cfg = ExperimentConfig.from_dict(old_config_dict(context_size=16, context_channels=8))
    assert cfg == preset("cpu")


def test_flags_and_overrides_can_no_longer_set_a_removed_option():
    import gammapilot
    from gammapilot.training.cli import apply_overrides

    with pytest.raises(ValueError, match="no such config field"):
        apply_overrides(preset("cpu"), ["policy.mirror_augment=false"])
    with pytest.raises(SystemExit):
        gammapilot.build_parser().parse_args(["train", "d.h5", "--context-crop-cm", "16"])


def test_every_preset_validates_and_says_whether_it_needs_the_camera():
    needs = {name: preset(name).policy.needs_camera for name in PRESETS}
    assert needs == {"paper": False, "cpu": True, "memory": True, "coverage": True,
                     "tiny": False}
