"""ResNet-34 vision encoder over a 5-channel image (RGB, depth, mask), torchvision-compatible.

Written here because torchvision cannot be installed beside the CPU torch build on this
project's machines; module and parameter names follow torchvision's `resnet34` exactly
(conv1, bn1, layer1.0.conv1, ..., layer4.2.bn2, downsample.0/1), so an ImageNet state dict in a
local file loads with `load_torchvision_weights`. No download ever happens at run time.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import nn

RESNET34_BLOCKS = (3, 4, 6, 3)
BASE_WIDTH = 64


class PretrainedWeightsError(ValueError):
    """A local pretrained-weights file cannot be used for this encoder."""


class BasicBlock(nn.Module):
    """torchvision's BasicBlock: two 3x3 convs with batch norm and an identity/projection skip."""

    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample: nn.Module | None = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(
                nn.Conv2d(inplanes, planes, 1, stride=stride, bias=False), nn.BatchNorm2d(planes)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the block to a feature map [B, C, H, W]."""
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNetEncoder(nn.Module):
    """ResNet (BasicBlock) trunk without the classifier: image [B, C, H, W] -> feature [B, F].

    `width_mult` scales every stage's channels (1.0 = torchvision's 64/128/256/512, the only
    width ImageNet weights fit); `depth_mult` scales the blocks per stage (1.0 = ResNet-34's
    3/4/6/3, at least one block each).
    """

    def __init__(
        self,
        in_channels: int = 5,
        width_mult: float = 1.0,
        depth_mult: float = 1.0,
        pool: str = "avg",
        input_hw: tuple[int, int] | None = None,
    ) -> None:
        super().__init__()
        if width_mult <= 0 or depth_mult <= 0:
            raise ValueError(f"width_mult and depth_mult must be > 0: {width_mult}, {depth_mult}")
        if pool not in ("avg", "flatten") or (pool == "flatten" and input_hw is None):
            raise ValueError(f"pool must be 'avg' or 'flatten' (with input_hw), got {pool!r}")
        widths = [max(8, round(BASE_WIDTH * width_mult * 2**i)) for i in range(4)]
        blocks = [max(1, math.ceil(b * depth_mult - 1e-9)) for b in RESNET34_BLOCKS]
        self.in_channels = in_channels
        self.widths = widths
        self.blocks = blocks
        self.conv1 = nn.Conv2d(in_channels, widths[0], 7, stride=2, padding=3, bias=False)
        self.stem_pad = 0  # zero channels appended before conv1 (pad_stem, for export)
        self.bn1 = nn.BatchNorm2d(widths[0])
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        inplanes = widths[0]
        for i, (planes, n) in enumerate(zip(widths, blocks, strict=True)):
            stride = 1 if i == 0 else 2
            layer = [BasicBlock(inplanes, planes, stride)]
            layer += [BasicBlock(planes, planes) for _ in range(n - 1)]
            setattr(self, f"layer{i + 1}", nn.Sequential(*layer))
            inplanes = planes
        # avg: torchvision's global average (translation invariant); flatten: every cell of the
        # final map, so the feature says where in the image something is
        self.pool = pool
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.out_features = widths[-1]
        if pool == "flatten":
            fh, fw = (_final_size(n) for n in input_hw)
            self.out_features = widths[-1] * fh * fw
        for m in self.modules():  # torchvision's initialisation
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def pad_stem(self, multiple: int = 8) -> None:
        """Pad the stem's input channels with zeros up to a multiple of `multiple`, for export.

        Not for training: the stem's weights are extended with zeros to match, so the values stay
        the same; onnxruntime's blocked (NCHWc) convolution then takes the stem, which it does not
        at an odd channel count: a 15-channel 64 x 64 stem ran 0.86 ms, padded to 16 0.45 ms (one
        thread).
        """
        extra = -self.conv1.in_channels % multiple
        if not extra or self.stem_pad:
            return
        old = self.conv1
        new = nn.Conv2d(old.in_channels + extra, old.out_channels, old.kernel_size,
                        stride=old.stride, padding=old.padding, bias=False)
        with torch.no_grad():
            new.weight.zero_()
            new.weight[:, : old.in_channels] = old.weight
        self.conv1, self.stem_pad = new.to(old.weight.device), extra

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Encode images [B, C, H, W] into features [B, F]."""
        if self.stem_pad:
            x = nn.functional.pad(x, (0, 0, 0, 0, 0, self.stem_pad))
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return torch.flatten(x if self.pool == "flatten" else self.avgpool(x), 1)


def _final_size(n: int) -> int:
    """Side of the final feature map: conv1, max pool and layers 2-4 each halve (rounding up)."""
    for _ in range(5):
        n = (n - 1) // 2 + 1
    return n


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Tensors from a local safetensors file, or a .pth/.pt read with torch.load(weights_only=True).

    weights_only=True refuses arbitrary pickled objects, so a weights file cannot run code.
    """
    path = Path(path)
    if not path.is_file():
        raise PretrainedWeightsError(f"{path}: pretrained weights file not found")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    try:
        sd = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for a bad or non-weights file
        raise PretrainedWeightsError(f"{path}: not a readable weights file ({e})") from e
    if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise PretrainedWeightsError(f"{path}: expected a state dict of tensors")
    return sd


def inflate_conv1(weight_rgb: torch.Tensor, in_channels: int) -> torch.Tensor:
    """Inflate conv1 from 3 to `in_channels` inputs.

    RGB filters kept, extra channels get the mean of the RGB filters, and the whole kernel is
    rescaled by 3/in_channels so the response to an input of similar statistics keeps its
    magnitude.
    """
    if weight_rgb.shape[1] != 3:
        raise PretrainedWeightsError(
            f"conv1.weight: expected 3 input channels, got {tuple(weight_rgb.shape)}"
        )
    extra = weight_rgb.mean(dim=1, keepdim=True).expand(-1, in_channels - 3, -1, -1)
    return torch.cat([weight_rgb, extra], dim=1) * (3.0 / in_channels)


def load_torchvision_weights(encoder: ResNetEncoder, path: str | Path) -> list[str]:
    """Load a torchvision resnet34 state dict (ImageNet) into `encoder`; returns ignored keys.

    conv1 is inflated to the encoder's channel count; the classifier (fc.*) is dropped. Raises
    PretrainedWeightsError if any encoder parameter is missing or has another shape (e.g. a
    width_mult other than 1).
    """
    sd = read_state_dict(path)
    own = encoder.state_dict()
    if "conv1.weight" in sd and sd["conv1.weight"].shape[1] == 3 and encoder.in_channels != 3:
        sd = dict(sd)
        sd["conv1.weight"] = inflate_conv1(sd["conv1.weight"], encoder.in_channels)
    missing = [k for k in own if k not in sd]
    if missing:
        raise PretrainedWeightsError(
            f"{path}: {len(missing)} encoder tensors missing (first: {missing[0]}); "
            "expected a torchvision resnet34 state dict"
        )
    bad = [k for k in own if tuple(sd[k].shape) != tuple(own[k].shape)]
    if bad:
        k = bad[0]
        raise PretrainedWeightsError(
            f"{path}: {k} has shape {tuple(sd[k].shape)}, encoder expects {tuple(own[k].shape)} "
            "(ImageNet weights need width_mult=1 and depth_mult=1)"
        )
    encoder.load_state_dict({k: sd[k].to(own[k].dtype) for k in own}, strict=True)
    return sorted(k for k in sd if k not in own)
