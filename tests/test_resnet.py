"""The in-project ResNet-34 matches torchvision's names/shapes and loads local weights."""

from __future__ import annotations

import pytest
import torch

from gammapilot.training.resnet import (
    PretrainedWeightsError,
    ResNetEncoder,
    inflate_conv1,
    load_torchvision_weights,
)


def torchvision_resnet34_shapes() -> dict[str, tuple[int, ...]]:
    """torchvision.models.resnet34().state_dict() names and shapes, written out from its source."""
    out: dict[str, tuple[int, ...]] = {"conv1.weight": (64, 3, 7, 7)}

    def bn(prefix: str, c: int) -> None:
        for k in ("weight", "bias", "running_mean", "running_var"):
            out[f"{prefix}.{k}"] = (c,)
        out[f"{prefix}.num_batches_tracked"] = ()

    bn("bn1", 64)
    inp = 64
    for li, (planes, n) in enumerate(zip((64, 128, 256, 512), (3, 4, 6, 3), strict=True), 1):
        for b in range(n):
            p = f"layer{li}.{b}"
            cin = inp if b == 0 else planes
            out[f"{p}.conv1.weight"] = (planes, cin, 3, 3)
            bn(f"{p}.bn1", planes)
            out[f"{p}.conv2.weight"] = (planes, planes, 3, 3)
            bn(f"{p}.bn2", planes)
            if b == 0 and li > 1:
                out[f"{p}.downsample.0.weight"] = (planes, inp, 1, 1)
                bn(f"{p}.downsample.1", planes)
        inp = planes
    out["fc.weight"] = (1000, 512)
    out["fc.bias"] = (1000,)
    return out


def fake_imagenet_state() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {
        k: (torch.randn(s, generator=g) if s else torch.tensor(7))
        for k, s in torchvision_resnet34_shapes().items()
    }


def test_parameter_names_and_shapes_match_torchvision_resnet34():
    enc = ResNetEncoder(in_channels=3)
    want = {k: s for k, s in torchvision_resnet34_shapes().items() if not k.startswith("fc.")}
    got = {k: tuple(v.shape) for k, v in enc.state_dict().items()}
    assert got == want
    # torchvision's resnet34 has 21,797,672 parameters, 513,000 of them in fc
    assert sum(p.numel() for p in enc.parameters()) == 21_797_672 - 513_000


def test_encoder_output_features_and_width_scaling():
    x = torch.randn(2, 5, 64, 64)
    assert ResNetEncoder(5)(x).shape == (2, 512)
    half = ResNetEncoder(5, width_mult=0.5, depth_mult=0.34)
    assert half(x).shape == (2, 256)
    assert half.blocks == [2, 2, 3, 2]


@pytest.mark.parametrize("suffix", [".safetensors", ".pth"])
def test_loads_local_torchvision_weights_and_inflates_conv1(tmp_path, suffix):
    sd = fake_imagenet_state()
    path = tmp_path / f"resnet34{suffix}"
    if suffix == ".safetensors":
        from safetensors.torch import save_file

        save_file(sd, str(path))
    else:
        torch.save(sd, path)
    enc = ResNetEncoder(in_channels=5)
    ignored = load_torchvision_weights(enc, path)
    assert ignored == ["fc.bias", "fc.weight"]
    w = enc.conv1.weight.detach()
    assert w.shape == (64, 5, 7, 7)
    torch.testing.assert_close(w[:, :3], sd["conv1.weight"] * 0.6)
    torch.testing.assert_close(w[:, 3], sd["conv1.weight"].mean(1) * 0.6)
    torch.testing.assert_close(enc.layer4[2].conv2.weight.detach(), sd["layer4.2.conv2.weight"])


def test_inflated_conv1_keeps_response_to_grey_input():
    w = torch.randn(8, 3, 7, 7)
    x3 = torch.ones(1, 3, 7, 7)
    x5 = torch.ones(1, 5, 7, 7)
    r3 = torch.nn.functional.conv2d(x3, w)
    r5 = torch.nn.functional.conv2d(x5, inflate_conv1(w, 5))
    torch.testing.assert_close(r5, r3)


def test_weights_for_another_width_are_refused(tmp_path):
    from safetensors.torch import save_file

    path = tmp_path / "w.safetensors"
    save_file(fake_imagenet_state(), str(path))
    with pytest.raises(PretrainedWeightsError, match="width_mult=1"):
        load_torchvision_weights(ResNetEncoder(5, width_mult=0.5), path)


class _NotATensor:
    pass


def test_pickled_objects_are_not_loaded(tmp_path):
    path = tmp_path / "evil.pth"
    torch.save({"conv1.weight": _NotATensor()}, path)
    with pytest.raises(PretrainedWeightsError, match="not a readable weights file"):
        load_torchvision_weights(ResNetEncoder(5), path)
    with pytest.raises(PretrainedWeightsError, match="not found"):
        load_torchvision_weights(ResNetEncoder(5), tmp_path / "missing.pth")


@pytest.mark.parametrize("hw", [(64, 64), (32, 48), (33, 33)])
def test_flatten_pooling_keeps_every_cell_of_the_final_map(hw):
    enc = ResNetEncoder(9, width_mult=0.125, depth_mult=0.34, pool="flatten", input_hw=hw)
    out = enc(torch.rand(2, 9, *hw))
    assert out.shape == (2, enc.out_features)
    cells = enc.out_features // enc.widths[-1]
    assert cells == {(64, 64): 4, (32, 48): 2, (33, 33): 4}[hw]
    with pytest.raises(ValueError, match="pool"):
        ResNetEncoder(5, pool="max")
    with pytest.raises(ValueError, match="input_hw"):
        ResNetEncoder(5, pool="flatten")


def test_a_padded_stem_gives_the_same_features():
    """pad_stem (export only) appends zero channels and zero weights: the same output."""
    torch.manual_seed(0)
    enc = ResNetEncoder(in_channels=15, width_mult=0.25, depth_mult=0.25).eval()
    x = torch.randn(2, 15, 64, 64)
    with torch.no_grad():
        before = enc(x)
        enc.pad_stem()
        after = enc(x)
    assert enc.conv1.in_channels == 16 and enc.stem_pad == 1
    torch.testing.assert_close(after, before, rtol=1e-5, atol=1e-6)
    enc.pad_stem()  # once only
    assert enc.conv1.in_channels == 16
    aligned = ResNetEncoder(in_channels=8, width_mult=0.25, depth_mult=0.25)
    aligned.pad_stem()
    assert aligned.conv1.in_channels == 8 and aligned.stem_pad == 0
