"""The HDF5 reader: splits, labels for any N, normalisation on train only, augmentation."""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import pytest
import torch

from gammapilot.contract.pose import n_step_delta
from gammapilot.training.configuration_gamma import AugmentConfig
from gammapilot.training.dataset import (
    DatasetFormatError,
    augment_batch,
    camera_intrinsics,
    demo_scenes,
    fit_normalization,
    read_split,
    read_wire_samples,
    select_scenes,
    spec_from_file,
    split_demos,
)


def test_splits_are_disjoint_and_in_natural_order(small_h5):
    parts = {s: split_demos(small_h5, s) for s in ("train", "valid", "test")}
    assert [len(v) for v in parts.values()] == [6, 2, 4]
    assert not set(parts["train"]) & set(parts["test"])
    assert parts["test"] == ["demo_8", "demo_9", "demo_10", "demo_11"]


@pytest.mark.parametrize("n", [10, 3])
def test_labels_are_n_step_deltas_of_the_pose_for_any_horizon(small_h5, n):
    data = read_split(small_h5, "train", n, (32, 32))
    assert len(data) == 6 * 20 and data.image.shape == (120, 5, 32, 32)
    with h5py.File(small_h5) as f:
        pose = f["data/demo_1/obs/pose"][()].astype(np.float64)
    sel = (data.demo == 1).numpy()
    np.testing.assert_allclose(data.action[sel].numpy(), n_step_delta(pose, n), atol=1e-7)
    # the end of a scan teaches "stop": the last label is zero, the one N before is not
    assert np.abs(data.action[sel][-1].numpy()).max() == 0
    assert np.linalg.norm(data.action[sel][-n - 1, :3].numpy()) > 0.01


def test_images_are_pooled_to_the_input_size(small_h5):
    full = read_split(small_h5, "valid", 10, (32, 32))
    half = read_split(small_h5, "valid", 10, (16, 16))
    pooled = torch.nn.functional.avg_pool2d(full.image[:4].float(), 2)
    torch.testing.assert_close(half.image[:4].float(), pooled, atol=0.07, rtol=1e-3)


def test_normalisation_is_fitted_on_the_training_split_only(small_h5):
    train = read_split(small_h5, "train", 10, (32, 32))
    stats = fit_normalization(train)
    img = train.image.double()
    np.testing.assert_allclose(stats["image_mean"], img.mean(dim=(0, 2, 3)).numpy(), rtol=1e-5)
    np.testing.assert_allclose(
        stats["action_std"][:2], train.action[:, :2].std(0, unbiased=False).numpy(), rtol=1e-5
    )
    assert stats["pose_std"][2] == pytest.approx(1e-3)  # constant z: floored, not zero
    with pytest.raises(ValueError, match="training split"):
        fit_normalization(read_split(small_h5, "valid", 10, (32, 32)))


def test_augmentation_jitters_colour_and_depth_only_when_enabled(small_h5):
    data = read_split(small_h5, "valid", 10, (32, 32))
    b = data.batch(torch.arange(8))
    g = torch.Generator().manual_seed(0)
    off = augment_batch(b, AugmentConfig(enabled=False), g)
    assert off["image"] is b["image"]
    on = augment_batch(b, AugmentConfig(), g)
    assert (on["image"][:, :3] - b["image"][:, :3]).abs().max() > 1.0
    assert 0 < (on["image"][:, 3] - b["image"][:, 3]).abs().max() < 0.02
    torch.testing.assert_close(on["image"][:, 4], b["image"][:, 4])  # mask untouched
    assert (on["image"][:, 3][b["image"][:, 3] == 0] == 0).all()  # no-return stays 0
    torch.testing.assert_close(on["action"], b["action"])
    assert "crop_jitter" not in on  # only asked for by policies with a probe crop
    j = augment_batch(b, AugmentConfig(crop_shift=0.3, crop_scale=0.1), g)["crop_jitter"]
    assert j.shape == (8, 3) and j[:, :2].abs().max() <= 0.3 and j[:, 2].abs().max() <= 0.1
    assert j[:, 0].std() > 0.05


def test_image_augmentations_for_another_camera_do_what_they_say(small_h5):
    data = read_split(small_h5, "valid", 10, (32, 32))
    b = data.batch(torch.arange(8))
    plain = AugmentConfig(brightness=0.0, contrast=0.0, depth_noise_m=0.0)
    g = torch.Generator().manual_seed(0)
    same = augment_batch(b, plain, g)
    torch.testing.assert_close(same["image"], b["image"])  # the new ones are off by default
    rgb, depth = b["image"][:, :3], b["image"][:, 3]
    cast = augment_batch(b, dataclasses.replace(plain, colour_cast=0.2), g)["image"][:, :3]
    gains = cast.sum(dim=(2, 3)) / rgb.sum(dim=(2, 3))  # [B, 3], each channel its own gain
    assert (gains - 1).abs().max() <= 0.2 + 1e-4 and gains.std(dim=1).min() > 1e-3
    glare = augment_batch(b, dataclasses.replace(plain, glare=0.1), g)["image"][:, :3]
    brighter = ((glare - rgb).mean(dim=1) > 0.5 * (255 - rgb.mean(dim=1)))  # half way to white
    assert 0 < brighter.float().mean() <= 0.1 + 0.02
    blurred = augment_batch(b, dataclasses.replace(plain, blur_px=1.5, blur_p=1.0), g)["image"]
    def rough(x):  # mean absolute difference between neighbouring pixels
        return (x[..., 1:] - x[..., :-1]).abs().mean()
    assert rough(blurred[:, :3]) < 0.7 * rough(rgb)
    torch.testing.assert_close(blurred[:, 3:], b["image"][:, 3:])  # depth and mask untouched
    holes = augment_batch(b, dataclasses.replace(plain, depth_holes=0.3), g)["image"]
    lost = ((holes[:, 3] == 0) & (depth > 0)).float().mean(dim=(1, 2))
    assert lost.max() <= 0.3 + 0.02 and lost.mean() > 0.02
    kept = holes[:, 3] > 0
    torch.testing.assert_close(holes[:, 3][kept], depth[kept])
    torch.testing.assert_close(holes[:, :3], rgb)


def test_the_new_augmentations_leave_a_config_hash_alone_at_their_defaults():
    from gammapilot.training.configuration_gamma import ExperimentConfig, TrainConfig

    base = ExperimentConfig()
    assert "glare" not in base.to_json()
    on = ExperimentConfig(train=TrainConfig(augment=AugmentConfig(glare=0.02)))
    assert '"glare": 0.02' in on.to_json() and on.sha256() != base.sha256()
    assert ExperimentConfig.from_dict(on.to_dict()).sha256() == on.sha256()
    with pytest.raises(ValueError, match="depth_holes: must be in"):
        AugmentConfig(depth_holes=1.5)


def test_wire_samples_have_the_wire_dtypes(small_h5):
    obs = read_wire_samples(small_h5, "test", 5)
    assert obs["rgb"].dtype == np.uint8 and obs["rgb"].shape == (5, 32, 32, 3)
    assert obs["depth"].dtype == np.float32 and obs["mask"].dtype == np.uint8
    assert obs["pose"].shape == (5, 7) and obs["action"].shape == (5, 7)
    spec = spec_from_file(small_h5)
    assert (spec.height, spec.width, spec.action_horizon) == (32, 32, 10)


def test_a_file_without_split_lists_is_refused(tmp_path, small_h5):
    bad = tmp_path / "bad.h5"
    with h5py.File(bad, "w") as f:
        f.create_group("data")
    with pytest.raises(DatasetFormatError, match="mask/train"):
        read_split(bad, "train", 10, (32, 32))
    with pytest.raises(ValueError, match="split must be"):
        split_demos(small_h5, "training")


def test_camera_intrinsics_are_the_one_k_every_demo_shares(small_h5, tmp_path):
    import shutil

    K = camera_intrinsics(small_h5)
    assert K.shape == (3, 3) and K[0, 0] == 32 and K[0, 2] == 15.5
    other = tmp_path / "two_cameras.h5"
    shutil.copy(small_h5, other)
    with h5py.File(other, "r+") as f:
        f["data/demo_3/camera/K"][0, 0] = 40.0
    with pytest.raises(DatasetFormatError, match="demo_3 has camera K"):
        camera_intrinsics(other)


@pytest.fixture
def three_scenes_h5(tmp_path, small_h5):
    """small_h5 with demo_i on built-in scene i % 3 (tissue_0..2)."""
    import shutil

    path = tmp_path / "three_scenes.h5"
    shutil.copy(small_h5, path)
    with h5py.File(path, "r+") as f:
        for name, g in f["data"].items():
            g.attrs["scene"] = f"tissue_{int(name.split('_')[1]) % 3}"
    return path


def test_a_scene_filter_keeps_exactly_the_demonstrations_of_those_scenes(three_scenes_h5):
    of = demo_scenes(three_scenes_h5)
    for split in ("train", "valid"):
        data = read_split(three_scenes_h5, split, 10, (32, 32), scenes=[0, "tissue_2"])
        want = [n for n in split_demos(three_scenes_h5, split) if of[n] != "tissue_1"]
        assert data.demos == want and len(want) > 0
        assert data.demo.max().item() == len(want) - 1
    every = read_split(three_scenes_h5, "train", 10, (32, 32))
    one = read_split(three_scenes_h5, "train", 10, (32, 32), scenes=["1"])
    assert {of[n] for n in one.demos} == {"tissue_1"} and len(one) < len(every)


def test_scene_selection_names_what_the_file_lacks(three_scenes_h5):
    assert select_scenes([three_scenes_h5]) is None
    assert select_scenes([three_scenes_h5], exclude=["2"]) == ["tissue_0", "tissue_1"]
    assert select_scenes([three_scenes_h5], scenes=[1, 2], exclude=[2]) == ["tissue_1"]
    with pytest.raises(ValueError, match=r"'tissue_4' is not in .*it has tissue_0, tissue_1"):
        select_scenes([three_scenes_h5], exclude=[4])
    with pytest.raises(ValueError, match="no scene left"):
        select_scenes([three_scenes_h5], scenes=[1], exclude=[1])
    with pytest.raises(DatasetFormatError, match="no demonstrations of scenes"):
        read_split(three_scenes_h5, "train", 10, (32, 32), scenes=["liver"])


@pytest.mark.parametrize("size, out_hw", [(128, (64, 64)), (128, (32, 32)), (32, (32, 32))])
def test_decoding_into_the_split_image_is_prepare_image_bit_for_bit(size, out_hw):
    from gammapilot.training.dataset import decode_into
    from gammapilot.training.modeling_gamma import prepare_image

    rng = np.random.default_rng(size)
    rgb = rng.integers(0, 256, (5, size, size, 3), dtype=np.uint8)
    depth = rng.uniform(0.05, 0.3, (5, size, size)).astype(np.float32)
    depth[:, :3] = 0.0  # no return
    mask = rng.integers(0, 2, (5, size, size), dtype=np.uint8)
    want = prepare_image(torch.from_numpy(rgb), torch.from_numpy(depth), torch.from_numpy(mask),
                         out_hw).to(torch.float16)
    got = torch.empty((5, 5, *out_hw), dtype=torch.float16)
    decode_into(got, rgb, depth, mask, out_hw)
    assert torch.equal(got.view(torch.int16), want.view(torch.int16))


def test_calibration_error_moves_the_past_poses_and_the_scan_memory_is_drawn_again(small_h5):
    data = read_split(small_h5, "valid", 10, (32, 32), history=(4, 2))
    b = data.batch(torch.arange(8))
    b["history_map"] = torch.zeros(8, 2, 32, 32)  # as cache_history_maps leaves it
    plain = AugmentConfig(brightness=0.0, contrast=0.0, depth_noise_m=0.0)
    g = torch.Generator().manual_seed(0)
    assert "history_map" in augment_batch(b, plain, g)  # off by default: the cache is kept
    out = augment_batch(b, dataclasses.replace(plain, calib_mm=5.0, calib_deg=1.0, calib_p=1.0),
                        g)
    assert "history_map" not in out
    assert (out["history"] != b["history"]).any(dim=-1).all()  # every past pose told anew
    assert (out["pose"] != b["pose"]).any(dim=1).all()
    torch.testing.assert_close(out["image"], b["image"])  # the image is the truth
