"""Configuration of the gamma-probe policy and its training: plain typed dataclasses and presets.

LeRobot-style split: this file holds only configuration; the network is in modeling_gamma.py.
The built-in presets are one registry, `PRESETS` (name, one-line summary, builder); recipe
files under configs/ start from one of them (training/config_file.py).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable
from typing import Any

from gammapilot.contract.spec import DONE_WITHIN_M

STOP_LABELS = ("window", "soft")  # GammaPolicyConfig.stop_label


@dataclasses.dataclass
class GammaPolicyConfig:
    """The network and its loss.

    Images enter at `input_height` x `input_width`; the dataset/camera image (spec size) must be
    an integer multiple of it and is average-pooled down (inside the ONNX graph too).
    `encoder_width_mult`/`encoder_depth_mult` scale ResNet-34's channels/blocks (1/1 is
    torchvision's resnet34, the only shape ImageNet weights fit). `decoder_scale` multiplies the
    widths of the pose MLP and the ResNeXt decoder (the paper scaled its network up four times).
    Loss = huber_weight * Huber(mean) + nll_weight * GaussianNLL(mean, exp(logvar))
    + quat_norm_weight * mean((|q_t + dq| - 1)^2), the first two on normalised actions.
    """

    input_height: int = 128
    input_width: int = 128
    action_horizon: int = 10  # N: label dp = p_{t+N} - p_t
    encoder_width_mult: float = 1.0
    encoder_depth_mult: float = 1.0
    decoder_scale: float = 1.0
    pose_hidden: int = 64  # pose MLP width before decoder_scale
    decoder_channels: int = 64  # ResNeXt channels before decoder_scale
    decoder_length: int = 8  # length of the 1-D sequence the fused feature is reshaped into
    decoder_blocks: int = 2
    cardinality: int = 8  # groups of the grouped 1-D convolutions
    huber_weight: float = 1.0
    huber_delta: float = 1.0  # in normalised action units
    nll_weight: float = 0.1
    quat_norm_weight: float = 1.0
    logvar_min: float = -10.0
    logvar_max: float = 5.0
    # Draw the probe into the image: two extra encoder channels with Gaussian blobs (sigma in
    # network-input pixels) where the tip and the point probe_reach_m along its axis project.
    probe_channels: bool = False
    probe_sigma_px: float = 1.5
    probe_reach_m: float = 0.03
    # > 0: the encoder sees a window this wide [m] centred where the probe axis meets the tissue
    # (resampled from the image), instead of the whole image.
    probe_crop_m: float = 0.0
    # the image size the crop (and the probe channels) read from, 0: input_height/width; the
    # wire image is average-pooled to it, so a crop can read finer detail than the network's
    # input size
    crop_source_height: int = 0
    crop_source_width: int = 0
    # which observation channels the encoder sees (the wire always carries all three)
    image_inputs: tuple[str, ...] = ("rgb", "depth", "mask")
    coord_channels: bool = False  # two more encoder channels: u, v in [-1, 1] (CoordConv)
    # three more encoder channels: each pixel's 3-D point (back-projected from depth with the
    # camera's K) minus the point where the probe looks, in cm, camera frame; 0 where the depth
    # has no return. The surface ahead and the target area's extent, in the units of the label.
    xyz_channels: bool = False
    encoder_pool: str = "avg"  # avg (torchvision's) | flatten (keeps where features are)
    # > 1: that many independently initialised networks, each trained on its own loss; the
    # policy predicts their mean (std: the mixture's), one graph in ONNX. Averaging members
    # that memorised the training scans differently cancels part of their errors.
    ensemble_size: int = 1
    # Scan memory: the policy also sees the tip's last `history_length` poses at a stride of
    # `history_stride` ticks (contract.spec.history_indices), drawn into the image inside the
    # graph as two more encoder channels: "visited" (the max over past look points of a
    # Gaussian `history_sigma_m` wide on the tissue) and "recent" (the same, weighted by
    # recency, so the direction of travel shows). Projects with the camera's K.
    history_length: int = 0
    history_stride: int = 3
    history_sigma_m: float = 0.004
    # A learned stop: one more output, the logit of "the scan is done" (label: less than
    # stop_within_m of the expert's path is left; the default is contract.spec.DONE_WITHIN_M,
    # the label DAgger's expert gives), trained with binary cross entropy times stop_weight.
    stop_head: bool = False
    stop_weight: float = 0.5
    stop_within_m: float = DONE_WITHIN_M
    # "window": the label is 1 where less than stop_within_m is left, else 0; "soft": a graded
    # target 0.5 ** (left / stop_within_m) (1 at the end, 0.5 at stop_within_m, 1/32 five times
    # as far), so every sample near the end says how near; above 0.5 where the window says 1.
    # DAgger's states keep the expert's 0/1 label.
    stop_label: str = "window"
    # What is left to scan (needs scan memory): from the whole image, the target pixels not
    # yet within coverage_radius_m of a past or the current look point (the metrics'
    # footprint: half the default 2.2 cm swath spacing) become one more encoder channel, and
    # their share, area and centroid eight numbers the decoder and the stop head read
    # (ProbeChannels.unscanned). The probe crop alone cannot see whether the area is done.
    coverage_input: bool = False
    coverage_radius_m: float = 0.011
    # How the probe stands on the tissue, from the whole depth image: the surface normal
    # where the probe axis meets it (a plane fitted to the depth within tilt_window_m), the
    # probe axis, their cross product (the rotation back to perpendicular) and cosine: ten
    # numbers the decoder and the stop head read (ProbeChannels.tilt). Demonstrations are
    # always perpendicular, so it is learned together with train.augment.pose_tilt_deg.
    tilt_input: bool = False
    tilt_window_m: float = 0.005
    # The probe's counts (needs scan memory): the mean count rate over the history_stride
    # ticks from each history entry's tick (contract.spec.count_rates, the wire's count_rate)
    # drawn as one more encoder channel, the max over the past look points of the same
    # Gaussian as "visited" scaled by log(1 + rate / count_scale_cps) / log(1 +
    # count_full_cps / count_scale_cps): where on the tissue the probe heard what. The
    # count-aware expert's moves (sim_harness.refine) go where its counts leave a node open.
    count_input: bool = False
    count_scale_cps: float = 100.0
    count_full_cps: float = 30000.0

    def __post_init__(self) -> None:
        for name in ("input_height", "input_width", "action_horizon", "pose_hidden",
                     "decoder_channels", "decoder_length", "decoder_blocks", "cardinality",
                     "ensemble_size", "history_stride"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: must be a positive integer, got {v!r}")
        if not isinstance(self.history_length, int) or self.history_length < 0:
            raise ValueError(f"history_length: an integer >= 0, got {self.history_length!r}")
        for name in ("encoder_width_mult", "encoder_depth_mult", "decoder_scale",
                     "probe_sigma_px", "probe_reach_m", "history_sigma_m", "stop_within_m",
                     "coverage_radius_m", "tilt_window_m", "count_scale_cps",
                     "count_full_cps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)!r}")
        if self.stop_label not in STOP_LABELS:
            raise ValueError(f"stop_label: one of {', '.join(STOP_LABELS)}, got "
                             f"{self.stop_label!r}")
        if self.coverage_input and not self.history_length:
            raise ValueError("coverage_input: needs scan memory (history_length > 0)")
        if self.count_input and not self.history_length:
            raise ValueError("count_input: needs scan memory (history_length > 0)")
        self.image_inputs = tuple(self.image_inputs)  # JSON gives a list
        v = self.image_inputs
        if not v or not set(v) <= {"rgb", "depth", "mask"} or len(set(v)) != len(v):
            raise ValueError(f"image_inputs: distinct names from rgb, depth, mask, got {v!r}")
        if self.encoder_pool not in ("avg", "flatten"):
            raise ValueError(f"encoder_pool: 'avg' or 'flatten', got {self.encoder_pool!r}")
        if (self.crop_source_height > 0) != (self.crop_source_width > 0) or min(
            self.crop_source_height, self.crop_source_width
        ) < 0:
            raise ValueError(
                "crop_source_height/width: both 0 or both positive, got "
                f"{self.crop_source_height}x{self.crop_source_width}"
            )
        if not self.probe_crop_m >= 0:
            raise ValueError(f"probe_crop_m: must be >= 0, got {self.probe_crop_m!r}")
        if self.scaled(self.decoder_channels) % self.cardinality:
            raise ValueError(
                f"decoder channels {self.scaled(self.decoder_channels)} must be a multiple of "
                f"cardinality {self.cardinality}"
            )

    @property
    def image_hw(self) -> tuple[int, int]:
        """The size images enter the policy at (wire image average-pooled to it)."""
        if self.probe_crop_m > 0 and self.crop_source_height:
            return self.crop_source_height, self.crop_source_width
        return self.input_height, self.input_width

    @property
    def needs_camera(self) -> bool:
        """Whether the policy projects with the camera's K (it draws into or crops the image)."""
        return bool(self.probe_channels or self.probe_crop_m > 0 or self.xyz_channels
                    or self.history_length or self.tilt_input)

    def spec_fields(self) -> dict[str, Any]:
        """Return what the served contract.spec.PolicySpec takes from the policy.

        Its scan memory, whether it reads the counts and whether it returns a stop.
        """
        return {"history_length": self.history_length, "history_stride": self.history_stride,
                "stop_output": self.stop_head, "count_input": self.count_input}

    def scaled(self, width: int) -> int:
        """Return a channel count scaled by decoder_scale (at least 1).

        Args:
            width: The unscaled number of channels.
        """
        return max(1, round(width * self.decoder_scale))


@dataclasses.dataclass
class AugmentConfig:
    """Training-time augmentation, applied per sample on the batch; never in evaluation.

    Brightness/contrast factors are drawn in [1 - x, 1 + x]; depth noise is Gaussian [m] on
    pixels with a return.
    """

    enabled: bool = True
    brightness: float = 0.2
    contrast: float = 0.2
    depth_noise_m: float = 0.002
    # policies with a probe crop: the window's centre moves by up to crop_shift of its half
    # width, its size by up to exp(+-crop_scale)
    crop_shift: float = 0.0
    crop_scale: float = 0.0
    # DART-style pose noise (the demonstrations never leave the plan, the learner does): a
    # share pose_noise_p of the samples sees its current pose turned about its tip by up to
    # pose_tilt_deg (uniform angle, random axis) and its tip moved by up to pose_shift_m per
    # axis; the label becomes the delta from that pose to the same target pose, so it
    # carries the way back (the image and the past poses stay as recorded)
    pose_tilt_deg: float = 0.0
    pose_shift_m: float = 0.0
    pose_noise_p: float = 0.5
    # what another camera and wet tissue look like (sim_harness.perturbation's rgb and depth
    # faults, for a policy that must hold up under them; all off by default): per-channel
    # gains within 1 +- colour_cast; a Gaussian blur of blur_px [px at the network's input]
    # on a share blur_p of the samples; white soft spots covering up to `glare` of the image;
    # depth lost (0, no return) in patches covering up to depth_holes of it
    colour_cast: float = 0.0
    blur_px: float = 0.0
    blur_p: float = 0.5
    glare: float = 0.0
    depth_holes: float = 0.0
    # a camera pose the robot believes that is off (sim_harness.perturbation's extrinsics): for
    # a share calib_p of the samples, the pose, the past poses and the label are told in a
    # camera frame moved by up to calib_mm and turned by up to calib_deg (random directions)
    # while the image stays: the policy learns to place the probe by what it sees
    calib_mm: float = 0.0
    calib_deg: float = 0.0
    calib_p: float = 0.5

    def __post_init__(self) -> None:
        for name in ("colour_cast", "glare", "depth_holes", "blur_p"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name}: must be in [0, 1], got {getattr(self, name)!r}")
        if not 0 <= self.blur_px <= 8:
            raise ValueError(f"blur_px: must be in [0, 8] px, got {self.blur_px!r}")
        if not 0 <= self.pose_tilt_deg <= 90 or not self.pose_shift_m >= 0:
            raise ValueError(f"pose_tilt_deg must be in [0, 90] and pose_shift_m >= 0, got "
                             f"{self.pose_tilt_deg!r}, {self.pose_shift_m!r}")
        if not 0 <= self.pose_noise_p <= 1:
            raise ValueError(f"pose_noise_p: must be in [0, 1], got {self.pose_noise_p!r}")
        if not 0 <= self.calib_mm <= 50 or not 0 <= self.calib_deg <= 10:
            raise ValueError(f"calib_mm must be in [0, 50] and calib_deg in [0, 10], got "
                             f"{self.calib_mm!r}, {self.calib_deg!r}")
        if not 0 <= self.calib_p <= 1:
            raise ValueError(f"calib_p: must be in [0, 1], got {self.calib_p!r}")


# AugmentConfig fields added after configs were shipped: left out of to_dict at their defaults
ADDED_AUGMENTS = ("colour_cast", "blur_px", "blur_p", "glare", "depth_holes", "calib_mm",
                  "calib_deg", "calib_p")
# GammaPolicyConfig fields added after configs were shipped: likewise
ADDED_POLICY = ("count_input", "count_scale_cps", "count_full_cps")
SELECT_BY = ("val_loss", "val_huber", "val_dist_cm")

# Policy options this version removed (off in every preset; the ablations that found no gain:
# docs/results/2026-12-cpu-preset-ablation.md), with the value that meant "off". A stored
# config may still carry them while off (they then shaped nothing) and they are dropped; one
# that was on is refused.
REMOVED_POLICY_SWITCHES: dict[str, Any] = {
    "context_crop_m": 0.0, "mirror_augment": False, "feature_dropout": 0.0,
}
# ... and the settings of the removed context window, which shaped nothing while
# context_crop_m was 0: dropped whatever their value
REMOVED_POLICY_SETTINGS = ("context_size", "context_inputs", "context_channels")


class RemovedOptionError(ValueError):
    """A stored config turns on an option this version of gammapilot no longer has."""

    def __init__(self, section: str, option: str, value: Any, off: Any) -> None:
        super().__init__(
            f"config {section}: option {option} = {value!r} was removed in this version of "
            f"gammapilot (only its off value {off!r} can still be read; docs/training.md "
            "says why it went)"
        )
        self.section, self.option, self.value, self.off = section, option, value, off


def drop_removed_options(policy: dict[str, Any]) -> dict[str, Any]:
    """Return a stored policy config without the options this version removed.

    Those are REMOVED_POLICY_*; raises RemovedOptionError for one that was on.

    Args:
        policy: The stored config's `policy` section.
    """
    out = dict(policy)
    for name, off in REMOVED_POLICY_SWITCHES.items():
        if name in out and out.pop(name) != off:
            raise RemovedOptionError("policy", name, policy[name], off)
    for name in REMOVED_POLICY_SETTINGS:
        out.pop(name, None)
    return out


@dataclasses.dataclass
class TrainConfig:
    """Optimiser, schedule and loop. lr in 1/step units of AdamW; grad_clip is a max L2 norm."""

    epochs: int = 200
    batch_size: int = 64
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup_epochs: int = 0
    grad_clip: float = 1.0
    seed: int = 0
    augment: AugmentConfig = dataclasses.field(default_factory=AugmentConfig)
    # Validation figure that picks the best checkpoint (lower is better). The loss includes the
    # NLL, which grows as the predicted variance turns overconfident; val_dist_cm is the task's.
    select_by: str = "val_loss"
    # validate every k-th epoch and the last; the best checkpoint is chosen among those (the
    # weights do not depend on it). A recipe whose last epoch is always its best can set its
    # epoch count here and pay for one validation instead of one per epoch
    validate_every: int = 1
    # > 0: keep an exponential moving average of the weights (decay per step, warmed up as
    # min(decay, (1 + step) / (10 + step))); validation, checkpoints' model and export use it
    ema_decay: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay: in [0, 1), got {self.ema_decay!r}")
        if self.select_by not in SELECT_BY:
            raise ValueError(f"select_by: one of {', '.join(SELECT_BY)}, got {self.select_by!r}")
        if not (isinstance(self.validate_every, int) and self.validate_every >= 1):
            raise ValueError(f"validate_every: an integer >= 1 (epochs), got "
                             f"{self.validate_every!r}")

    def validates(self, epoch: int) -> bool:
        """Whether epoch `epoch` (from 1) is validated: every `validate_every`-th, and the last."""
        return epoch % self.validate_every == 0 or epoch == self.epochs


@dataclasses.dataclass
class ExperimentConfig:
    """Everything a training run needs besides the data path: name, policy, training."""

    name: str = "paper"
    policy: GammaPolicyConfig = dataclasses.field(default_factory=GammaPolicyConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)

    def to_dict(self) -> dict[str, Any]:
        """Return the config as a plain dict (`dataclasses.asdict`).

        `train.validate_every`, the image augmentations of AugmentConfig and the policy's count
        input appear only when they are not at their defaults, so the configs written before
        they existed keep their text and `sha256` (the shipped model's card names them).
        """
        d = dataclasses.asdict(self)
        if self.train.validate_every == 1:
            del d["train"]["validate_every"]
        for part, out, names in ((self.train.augment, d["train"]["augment"], ADDED_AUGMENTS),
                                 (self.policy, d["policy"], ADDED_POLICY)):
            default = type(part)()
            for name in names:
                if getattr(part, name) == getattr(default, name):
                    del out[name]
        return d

    def to_json(self) -> str:
        """Return the config as JSON text with sorted keys."""
        return json.dumps(self.to_dict(), sort_keys=True)

    def sha256(self) -> str:
        """Return the SHA-256 of `to_json`, hex: the config's identity in checkpoints and cards."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ExperimentConfig:
        """Build the config a checkpoint stored.

        A key this version does not know (a checkpoint from a newer or a development version) is
        refused by name, options it removed are dropped while off (`drop_removed_options`). The
        result's `sha256` is that of the same config written by this version.

        Args:
            d: The stored config, as `to_dict` writes it.
        """

        def build(kind: type, section: str, values: dict[str, Any]) -> Any:
            unknown = sorted(set(values) - {f.name for f in dataclasses.fields(kind)})
            if unknown:
                raise ValueError(f"config {section}: unknown option(s) {', '.join(unknown)} "
                                 "(written by another version of gammapilot?)")
            return kind(**values)

        t = dict(d.get("train", {}))
        t["augment"] = build(AugmentConfig, "train.augment", t.get("augment", {}))
        return cls(
            name=d.get("name", "custom"),
            policy=build(GammaPolicyConfig, "policy", drop_removed_options(d.get("policy", {}))),
            train=build(TrainConfig, "train", t),
        )


@dataclasses.dataclass(frozen=True)
class Preset:
    """A built-in configuration: its name, one line for `--help` and the docs, and its builder."""

    name: str
    summary: str
    build: Callable[[], ExperimentConfig]


# The one registry of built-in presets: `gammapilot train --config`, its `--help`, the docs'
# preset table (tests/test_configs.py checks it) and the configs/ files' `base` all read it.
PRESETS: dict[str, Preset] = {}


def _register(name: str, summary: str):
    def wrap(build: Callable[[], ExperimentConfig]) -> Callable[[], ExperimentConfig]:
        PRESETS[name] = Preset(name, summary, build)
        return build
    return wrap


def preset(name: str) -> ExperimentConfig:
    """Return the named built-in preset, a fresh copy.

    Args:
        name: One of `PRESETS`: paper, cpu, memory, coverage, tiny.
    """
    if name not in PRESETS:
        raise ValueError(f"--config: unknown preset {name!r} (choose one of {', '.join(PRESETS)}, "
                         "or give a .toml/.json recipe file)")
    return PRESETS[name].build()


@_register("paper", "ResNet-34 at full width, head scaled x4, 200 epochs: the paper's network, "
           "for a GPU")
def _paper() -> ExperimentConfig:
    # ResNet-34 as published (ImageNet-compatible), head scaled up four times, 200 epochs.
    return ExperimentConfig(
        name="paper",
        policy=GammaPolicyConfig(decoder_scale=4.0),
        train=TrainConfig(epochs=200, batch_size=64, lr=3e-4),
    )


@_register("cpu", "a quarter-width ResNet-34 at 64 x 64 with a probe crop, three networks: "
           "one frame, fits an hour on 2 CPU cores")
def _cpu() -> ExperimentConfig:
    # Measured on a 2-core machine (benchmarks/bench_train_epoch.py): full-width ResNet-34 at
    # 128x128 costs ~100 ms per training sample, i.e. >10 min per epoch of the 120 training
    # demonstrations. A quarter width at 64x64 keeps all 34 layers and costs ~40 s per epoch
    # on one thread. With 120 scans the paper's network memorises the scenes (validation error
    # flat from epoch 3 at 80 % of the zero-action baseline), so this preset draws the probe
    # into the image, shows the encoder an 8 cm window centred where the probe looks (plus
    # coordinate channels, each pixel's 3-D point relative to the probe in cm, and a final map
    # that keeps where things are), averages the weights, keeps the checkpoint with the lowest
    # validation distance error and averages three such networks
    # (docs/results/2026-12-cpu-preset-ablation.md).
    return ExperimentConfig(
        name="cpu",
        policy=GammaPolicyConfig(
            input_height=64, input_width=64, encoder_width_mult=0.25, decoder_scale=1.0,
            probe_channels=True, probe_crop_m=0.08, coord_channels=True,
            xyz_channels=True, encoder_pool="flatten", ensemble_size=3,
        ),
        train=TrainConfig(epochs=12, batch_size=64, lr=1e-3, weight_decay=0.01,
                          ema_decay=0.999, select_by="val_dist_cm"),
    )


@_register("memory", "cpu with scan memory (48 past poses) and a learned stop, one network")
def _memory() -> ExperimentConfig:
    # The cpu policy with scan memory (48 past poses, 3 ticks apart: 14.4 s) and a learned
    # stop, one network: what closed loop needs (docs/closed_loop.md, "Scan memory").
    base = preset("cpu")
    return ExperimentConfig(
        name="memory",
        policy=dataclasses.replace(base.policy, ensemble_size=1, history_length=48,
                                   history_stride=3, stop_head=True),
        train=base.train,
    )


@_register("coverage", "memory that also sees what is left to scan (72 past poses, 5 ticks "
           "apart); the shipped policy's members start from it (configs/)")
def _coverage() -> ExperimentConfig:
    # The memory preset that also sees what is left to scan (coverage_input) over a history
    # long enough for the longest demonstration (72 poses, 5 ticks apart: 36 s).
    base = preset("memory")
    return ExperimentConfig(
        name="coverage",
        policy=dataclasses.replace(base.policy, history_length=72, history_stride=5,
                                   coverage_input=True),
        train=base.train,
    )


@_register("tiny", "a very small network and 3 epochs: for tests")
def _tiny() -> ExperimentConfig:
    return ExperimentConfig(
        name="tiny",
        policy=GammaPolicyConfig(
            input_height=32, input_width=32, encoder_width_mult=0.125,
            encoder_depth_mult=0.34, decoder_scale=0.5, pose_hidden=32,
            decoder_channels=32, decoder_length=4, decoder_blocks=1, cardinality=4,
        ),
        train=TrainConfig(epochs=3, batch_size=32, lr=3e-3),
    )
