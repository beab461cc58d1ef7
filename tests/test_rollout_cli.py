"""`gammapilot rollout`'s model check: a model trained for another camera, image size or
standoff is refused with one line naming both values; a spec that assumes nothing fits. Its
telemetry check: no subscriber is a warning, or with --require-metrics a refusal."""

import dataclasses

import pytest

from gammapilot.contract.spec import PolicySpec
from gammapilot.sim_harness.camera import intrinsics_from_fov
from gammapilot.sim_harness.collect import CameraRule, GeneratorConfig
from gammapilot.sim_harness.expert import ExpertConfig
from gammapilot.sim_harness.rollout_cli import (
    ModelMismatchError,
    check_model_fits,
    wait_for_subscriber,
)

GEN = GeneratorConfig(image_height=64, image_width=64)


def spec(**kw):
    return PolicySpec(height=64, width=64, **kw)


def test_a_model_that_assumes_nothing_or_the_episodes_camera_fits():
    check_model_fits(spec(), GEN)
    K = intrinsics_from_fov(GEN.camera.fov_deg, 64, 64)
    check_model_fits(spec(camera_K=K.tolist(), standoff_m=0.03), GEN)


def test_camera_k_is_compared_at_the_render_size():
    K128 = intrinsics_from_fov(GEN.camera.fov_deg, 128, 128)  # the same lens at 128 x 128
    model = PolicySpec(height=128, width=128, camera_K=K128.tolist())
    check_model_fits(model, dataclasses.replace(GEN, image_height=128, image_width=128))
    with pytest.raises(ModelMismatchError, match=r"image size 128x128.*64x64"):
        check_model_fits(model, GEN)  # the lens fits once scaled; the size does not
    wide = dataclasses.replace(GEN, camera=CameraRule(fov_deg=75.0))
    with pytest.raises(ModelMismatchError, match="camera_K") as e:
        check_model_fits(model, wide)
    assert "at 64x64" in str(e.value)  # both shown at the render size


def test_another_field_of_view_is_refused_naming_both_intrinsics():
    wide = dataclasses.replace(GEN, camera=CameraRule(fov_deg=75.0))
    K = intrinsics_from_fov(60.0, 64, 64)
    with pytest.raises(ModelMismatchError) as e:
        check_model_fits(spec(camera_K=K.tolist()), wide)
    assert e.value.field == "camera_K"
    msg = str(e.value)
    assert f"fx={K[0, 0]:.2f}" in msg and f"fx={intrinsics_from_fov(75.0, 64, 64)[0, 0]:.2f}" in msg
    assert "\n" not in msg and isinstance(e.value, ValueError)


def test_another_standoff_is_refused():
    far = dataclasses.replace(GEN, expert=ExpertConfig(standoff_m=0.04))
    with pytest.raises(ModelMismatchError, match=r"standoff_m 0\.03 m, the episodes have 0\.04 m"):
        check_model_fits(spec(standoff_m=0.03), far)


class _Publisher:
    """What wait_for_subscriber reads of a zenoh publisher."""

    def __init__(self, matching: bool) -> None:
        self.matching_status = dataclasses.make_dataclass("S", ["matching"])(matching)


def test_no_telemetry_subscriber_is_a_warning_after_a_wait(capsys):
    assert not wait_for_subscriber([_Publisher(True), _Publisher(False)], 0.01, False, "k/step")
    err = capsys.readouterr().err
    assert err.startswith("gammapilot rollout: warning: no telemetry subscriber on k/step")
    assert wait_for_subscriber([_Publisher(True)] * 2, 0.01, True, "k/step")
    assert capsys.readouterr().err == ""


def test_no_telemetry_subscriber_with_require_metrics_is_refused():
    with pytest.raises(RuntimeError, match="--require-metrics: no telemetry subscriber on k/st"):
        wait_for_subscriber([_Publisher(False)], 0.0, True, "k/step")
