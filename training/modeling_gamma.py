"""The gamma-probe policy network: ResNet-34 image encoder + pose MLP -> 1-D ResNeXt decoder.

Narrow interface (as LeRobot / Diffusion Policy): `forward(batch) -> (loss, logs)` for training,
`loss_and_prediction(batch)` for validation (both from one forward), `predict(image, pose) ->
(delta [m], std)` for use. `build_policy(config)` gives one network (GammaPolicy) or an
ensemble of them (GammaEnsemble), with the same interface. Normalisation statistics (fitted on
the training split) live in buffers, so they travel with the weights and fold into the ONNX
graph.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from gammapilot.training.configuration_gamma import GammaPolicyConfig
from gammapilot.training.resnet import ResNetEncoder

IMAGE_CHANNELS = 5  # R, G, B, depth [m], mask
POSE_DIM = 7
COVERAGE_FEATURES = 8  # ProbeChannels.unscanned: 2 x (share, area), target area, centroid
TILT_FEATURES = 10  # ProbeChannels.tilt: surface normal, probe axis, their cross product, cosine
NORM_KEYS = ("image_mean", "image_std", "pose_mean", "pose_std", "action_mean", "action_std")


def pool_factor(h: int, w: int, out_hw: tuple[int, int]) -> int:
    """Return the factor an h x w image is average-pooled by to reach `out_hw` [px].

    ValueError unless both sides are the same integer multiple of the network input's.
    """
    oh, ow = out_hw
    if h % oh or w % ow or h // oh != w // ow:
        raise ValueError(
            f"image {h}x{w} is not an integer multiple (same in both axes) of the network "
            f"input {oh}x{ow}"
        )
    return h // oh


def prepare_image(
    rgb: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor, out_hw: tuple[int, int]
) -> torch.Tensor:
    """Wire observation -> raw 5-channel image [B, 5, h, w] (RGB 0..255, depth m, mask 0..1).

    rgb uint8 [B, H, W, 3] in R, G, B order; depth float32 [B, H, W]; mask uint8 [B, H, W].
    H, W must be integer multiples of out_hw; the image is average-pooled by that factor (the
    same op in training, evaluation and the ONNX graph, so the three agree exactly).
    """
    k = pool_factor(int(rgb.shape[1]), int(rgb.shape[2]), out_hw)
    x = torch.cat(
        [
            rgb.permute(0, 3, 1, 2).to(torch.float32),
            depth.to(torch.float32).unsqueeze(1),
            mask.to(torch.float32).unsqueeze(1),
        ],
        dim=1,
    )
    return F.avg_pool2d(x, kernel_size=k, stride=k) if k > 1 else x


def leading_run(history: torch.Tensor) -> torch.Tensor:
    """How many leading entries of each history [B, L, 7] are its first pose: int64 [B].

    Before a demonstration's first tick its history repeats that tick's pose
    (contract.spec.history_indices), so early in a scan most entries are one pose.
    """
    return (history == history[:, :1]).all(-1).to(torch.int64).cumprod(1).sum(1)


class ResNeXtBlock1d(nn.Module):
    """1-D ResNeXt bottleneck: 1x1 conv, grouped 3-tap conv, 1x1 conv, residual."""

    def __init__(self, channels: int, cardinality: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv1d(channels, channels, 1, bias=False)
        self.bn1 = nn.BatchNorm1d(channels)
        self.conv2 = nn.Conv1d(channels, channels, 3, padding=1, groups=cardinality, bias=False)
        self.bn2 = nn.BatchNorm1d(channels)
        self.conv3 = nn.Conv1d(channels, channels, 1, bias=False)
        self.bn3 = nn.BatchNorm1d(channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the block to features [B, channels, L]."""
        out = F.relu(self.bn1(self.conv1(x)))
        out = F.relu(self.bn2(self.conv2(out)))
        return F.relu(self.bn3(self.conv3(out)) + x)


def quat_z_axis(q: torch.Tensor) -> torch.Tensor:
    """Return the third column of the rotation of unit quaternions [..., 4]: the probe axis.

    Quaternions are (w, x, y, z). The torch twin of `contract.pose.quat_to_matrix(q)[..., :, 2]`,
    needed inside the graph.
    """
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], dim=-1
    )


class ProbeChannels(nn.Module):
    """Two image channels drawn from the pose, where the probe and its look point project.

    Gaussian blobs where the probe tip and the point `reach_m` along its axis (where it looks at
    the tissue) project into the image.

    The paper fuses pose and image only after global pooling, which throws away where in the
    image the probe is; on our data that policy memorises scenes (validation error flat from
    epoch 3). Drawing the probe into the image lets convolutions relate it to the target mask
    directly. No library offers this as a layer that exports to ONNX, so it is written here: a
    pinhole projection with the camera's K and two exp() maps, all standard ops.
    `K_net` is K at the network input's resolution (see `set_camera`).
    """

    COVERAGE_CHUNK = 4  # samples per product in `unscanned(chunked=True)`: 4.7 MB at 64 x 64

    def __init__(self, height: int, width: int, sigma_px: float, reach_m: float) -> None:
        super().__init__()
        self.sigma_px, self.reach_m = float(sigma_px), float(reach_m)
        self.register_buffer("K_net", torch.eye(3))
        self.register_buffer("grid_u", torch.arange(width, dtype=torch.float32), persistent=False)
        self.register_buffer("grid_v", torch.arange(height, dtype=torch.float32), persistent=False)

    def set_camera(self, K: np.ndarray, image_hw: tuple[int, int]) -> None:
        """Install the camera's K [3, 3] for images of `image_hw` (the dataset/wire size).

        The network sees them average-pooled by k, so pixel centre u maps to (u - (k - 1) / 2) / k.
        """
        K = np.asarray(K, np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"camera K must be a finite 3x3 with fx, fy > 0, got {K.tolist()}")
        k = image_hw[0] / len(self.grid_v)
        if k < 1 or image_hw[1] / len(self.grid_u) != k:
            raise ValueError(
                f"image {image_hw} is not an integer multiple of the network input "
                f"{(len(self.grid_v), len(self.grid_u))}"
            )
        Kn = K.copy()
        Kn[:2, :2] /= k
        Kn[:2, 2] = (K[:2, 2] - (k - 1) / 2) / k
        self.K_net.copy_(torch.as_tensor(Kn, dtype=torch.float32))

    def camera_K(self, image_hw: tuple[int, int]) -> np.ndarray:
        """Return the camera K [3, 3] for images of `image_hw` (wire size): set_camera undone."""
        k = image_hw[0] / len(self.grid_v)
        Kn = self.K_net.detach().cpu().double().numpy()
        K = Kn.copy()
        K[:2, :2] *= k
        K[:2, 2] = Kn[:2, 2] * k + (k - 1) / 2
        return K

    def _project(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Project points [B, 3] in the camera frame to pixel u, v [B] and depth z [B].

        A point behind the camera is projected from the 1 mm plane, far outside the image.
        """
        zc = p[:, 2].clamp(min=1e-3)
        u = self.K_net[0, 0] * p[:, 0] / zc + self.K_net[0, 2]
        v = self.K_net[1, 1] * p[:, 1] / zc + self.K_net[1, 2]
        return u, v, zc

    def _blob(self, p: torch.Tensor) -> torch.Tensor:
        """Points [B, 3] in the camera frame -> [B, h, w] Gaussian at their projections."""
        u, v, _ = self._project(p)
        du = (self.grid_u[None, None, :] - u[:, None, None]) ** 2
        dv = (self.grid_v[None, :, None] - v[:, None, None]) ** 2
        return torch.exp(-(du + dv) / (2 * self.sigma_px**2))

    def points(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Poses [B, 7] (camera frame, m) -> tip and axis point [B, 3] (camera frame, m)."""
        tip = pose[:, :3]
        axis = quat_z_axis(pose[:, 3:7] / pose[:, 3:7].norm(dim=1, keepdim=True).clamp(min=1e-6))
        return tip, tip + self.reach_m * axis

    def points_map(self, depth: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        """Map every pixel's 3-D point relative to the probe's axis point: [B, 3, h, w] [cm].

        From depth [B, h, w] (m, 0: no return) and poses [B, 7]: each point minus the axis point,
        camera frame; 0 where depth is 0.
        """
        _, look = self.points(pose)
        x = (self.grid_u[None, None, :] - self.K_net[0, 2]) / self.K_net[0, 0] * depth
        y = (self.grid_v[None, :, None] - self.K_net[1, 2]) / self.K_net[1, 1] * depth
        pts = torch.stack([x, y, depth], dim=1) - look[:, :, None, None]
        return pts * (100.0 * (depth > 0)[:, None])

    def pixel_points(self, depth: torch.Tensor) -> torch.Tensor:
        """Back-project depth [B, h, w] (m) with K: every pixel's 3-D point [B, h * w, 3] [m]."""
        x = (self.grid_u[None, None, :] - self.K_net[0, 2]) / self.K_net[0, 0] * depth
        y = (self.grid_v[None, :, None] - self.K_net[1, 2]) / self.K_net[1, 1] * depth
        return torch.stack([x, y, depth], dim=-1).flatten(1, 2)

    def history_map(self, history: torch.Tensor, sigma_m: float,
                    running_max: bool = False, counts: torch.Tensor | None = None
                    ) -> torch.Tensor:
        """Draw past poses [B, L, 7] (camera frame, oldest first) as maps [B, 2, h, w] in [0, 1].

        "visited", the max over the past look points of a Gaussian `sigma_m` wide on the tissue
        (its pixel width from K and each point's depth), and "recent", the same with entry j
        weighted (j + 1) / L, so the newest is brightest and the direction of travel shows.
        `counts` [B, L] in [0, 1] (GammaPolicy.count_weights): a third map, "counts", the same
        with entry j weighted by counts[:, j]: where the probe heard what.
        `running_max`: take the max point by point into [B, h, w] instead of over one
        [B, h, w, L] product: the same values bit for bit (a max of the same products), a
        third of the time in eager PyTorch (no 300 MB intermediate for 256 samples), but 2 L
        nodes in an exported graph, so only for computing maps outside one (training's cache).
        """
        b, n = history.shape[0], history.shape[1]
        _, look = self.points(history.reshape(b * n, 7))
        u, v, zc = self._project(look)
        sig = (self.K_net[0, 0] * sigma_m / zc).clamp(min=0.5).view(b, 1, n)
        # separable: exp(-(du + dv) / 2s^2) = exp(-du / 2s^2) * exp(-dv / 2s^2), h + w
        # exponentials per point instead of h * w (this map dominated a training step); the
        # past points on the last axis: onnxruntime reduces a last axis about 20 times faster
        # than a middle one (1.0 against 0.05 ms for these 72 x 64 x 64 on one thread)
        du = (self.grid_u[None, :, None] - u.view(b, 1, n)) ** 2  # [B, w, L]
        dv = (self.grid_v[None, :, None] - v.view(b, 1, n)) ** 2  # [B, h, L]
        ev, eu = torch.exp(-dv / (2 * sig**2)), torch.exp(-du / (2 * sig**2))
        w = torch.arange(1, n + 1, dtype=ev.dtype, device=ev.device).view(1, 1, n) / n
        weights = [w] if counts is None else [w, counts.to(ev.dtype).view(b, 1, n)]
        if running_max:
            return self._running_max(history, ev, eu, weights)
        maps = [(ev[:, :, None, :] * eu[:, None, :, :]).amax(dim=-1)]  # visited [B, h, w]
        maps += [((ev * wj)[:, :, None, :] * eu[:, None, :, :]).amax(dim=-1) for wj in weights]
        return torch.stack(maps, dim=1)

    @staticmethod
    def _running_max(history: torch.Tensor, ev: torch.Tensor, eu: torch.Tensor,
                     weights: list[torch.Tensor]) -> torch.Tensor:
        """history_map's maxima point by point, each row's repeated leading entries drawn once.

        Before a demonstration's first tick the history repeats its first pose
        (contract.spec.history_indices), so most of a row's L entries are one pose: its
        products are the same in "visited" and scaled by a smaller weight in "recent" (and by
        the same count weight in "counts": their count windows are the same ticks), so only
        the last of them can be a maximum and the others are skipped, which leaves every value
        the same bit for bit (a product of non-negative floats rounds monotonically in each
        factor). Rows are taken in the order of their first drawn entry, so the rows that draw
        entry j are a prefix.
        """
        b, n = history.shape[0], history.shape[1]
        first, order = torch.sort(leading_run(history) - 1, stable=True)  # its last entry
        draws = torch.searchsorted(first, torch.arange(n, device=first.device), right=True).tolist()
        ev, eu = ev[order], eu[order]
        scaled = [ev] + [ev * wj[order] if wj.shape[0] == b else ev * wj for wj in weights]
        maps = [ev.new_zeros((b, ev.shape[1], eu.shape[1])) for _ in scaled]  # products >= 0
        for j, m in enumerate(draws):
            if m:
                for e, out in zip(scaled, maps, strict=True):
                    torch.maximum(out[:m], e[:m, :, j, None] * eu[:m, None, :, j], out=out[:m])
        out = ev.new_empty((b, len(maps), *maps[0].shape[1:]))
        out[order] = torch.stack(maps, dim=1)
        return out

    def unscanned(
        self, depth: torch.Tensor, mask: torch.Tensor, pose: torch.Tensor,
        history: torch.Tensor, radius_m: float, soft_m: float = 0.002,
        chunked: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Return what of the target area is still to scan, from the whole image (not the crop).

        Depth [B, h, w] (m, 0: no return), mask [B, h, w] in [0, 1], the pose [B, 7] and the
        history [B, L, 7] -> (map [B, 1, h, w], features [B, COVERAGE_FEATURES]). A target pixel
        counts as scanned when its 3-D point (back-projected with K) lies within `radius_m` of
        a look point, past or current: the metrics' footprint, made soft by a sigmoid `soft_m`
        wide. The map is the target not yet scanned. The features: the share of the visible
        target not yet scanned and its area (cm^2), the same for 1.5 x radius_m (a swath's
        edge left by the raster's clipped line ends counts as done there, a missing line does
        not), the visible target's area (cm^2; the arm hides part of it), and the unscanned
        area's centroid relative to where the probe looks (cm, camera frame; 0 when nothing is
        left). A stop and a direction need the whole area, which the probe crop does not show.
        `chunked`: take the nearest look point's distance a few samples at a time: the same
        values bit for bit (each is the same 4-term product), a quarter of the time in eager
        PyTorch (the [B, hw, n] products stay in cache instead of 75 MB for 64 samples), but a
        loop an exported graph would unroll, so only for training and validation batches.
        """
        b, n = history.shape[0], history.shape[1] + 1
        _, look = self.points(torch.cat([history, pose[:, None]], dim=1).reshape(b * n, 7))
        look = look.view(b, n, 3)
        pts = self.pixel_points(depth)  # [B, hw, 3]
        # squared distances |p|^2 + |l|^2 - 2 p.l: the part that varies with the look point l
        # as one matmul of [p, 1] with [-2 l, |l|^2] ([B, hw, n], no [B, hw, n, 3] difference
        # and one pass over it besides the min), |p|^2 added after the min; the look points on
        # the last axis (reduced there: see history_map)
        ones = torch.ones_like(pts[:, :, :1])
        rhs = torch.cat([-2 * look, (look**2).sum(-1, keepdim=True)], dim=-1)  # [B, n, 4]
        lhs, rhs = torch.cat([pts, ones], dim=-1), rhs.transpose(1, 2)
        if chunked:
            near = lhs.new_empty(lhs.shape[:2])
            k = self.COVERAGE_CHUNK
            for s in range(0, b, k):
                torch.amin(torch.bmm(lhs[s:s + k], rhs[s:s + k]), dim=-1, out=near[s:s + k])
        else:
            near = (lhs @ rhs).amin(dim=-1)  # [B, hw, n] -> [B, hw]
        dmin = ((pts**2).sum(-1) + near).clamp(min=0).sqrt()  # [B, hw]
        target = (mask * (depth > 0)).flatten(1)
        pixel_m2 = (depth**2).flatten(1) / (self.K_net[0, 0] * self.K_net[1, 1])
        a_target = (target * pixel_m2).sum(1)
        feats, left = [], None
        for r in (radius_m, 1.5 * radius_m):
            rest = target * (1 - torch.sigmoid((r - dmin) / soft_m))
            a_rest = (rest * pixel_m2).sum(1)
            feats += [a_rest / (a_target + 1e-6), 1e4 * a_rest]
            if left is None:
                left, a_left = rest, a_rest
        rel = pts - look[:, -1:, :]  # from the current look point
        centroid = ((left * pixel_m2)[:, :, None] * rel).sum(1) / (a_left[:, None] + 1e-6)
        feats = torch.cat([torch.stack(feats + [1e4 * a_target], dim=1), 100 * centroid], dim=1)
        return left.view_as(depth)[:, None], feats

    def tilt(self, depth: torch.Tensor, pose: torch.Tensor, window_m: float) -> torch.Tensor:
        """Describe how the probe stands on the tissue: [B, TILT_FEATURES], camera frame.

        From depth [B, h, w] (m, 0: no return) and the pose [B, 7]: the unit surface normal into
        the tissue where the probe looks, the probe axis, their cross product (its length the sine
        of the tilt, its direction the axis to turn about) and their cosine.

        The normal is that of the plane z = a x + b y + c fitted (weighted least squares, a
        Gaussian window_m wide around the look point) to the back-projected depth: a 2 x 2
        system solved in closed form, because no linear-algebra solver exports to ONNX. With
        no depth return near the look point the normal falls back to the probe axis (tilt 0).
        """
        tip, look = self.points(pose)
        axis = (look - tip) / self.reach_m
        pts = self.pixel_points(depth)  # [B, hw, 3]
        d2 = ((pts - look[:, None, :]) ** 2).sum(-1)
        w = torch.exp(-d2 / (2 * window_m**2)) * (depth > 0).flatten(1)
        sw = w.sum(1, keepdim=True).clamp(min=1e-9)
        mean = (w[:, :, None] * pts).sum(1) / sw
        c = pts - mean[:, None, :]
        def cov(i: int, j: int) -> torch.Tensor:
            return (w * c[:, :, i] * c[:, :, j]).sum(1) / sw[:, 0]
        sxx, sxy, syy, sxz, syz = cov(0, 0), cov(0, 1), cov(1, 1), cov(0, 2), cov(1, 2)
        det = sxx * syy - sxy**2
        ok = (det > 1e-14) & (sw[:, 0] > 1.0)  # enough returns spread over the window
        det = torch.where(ok, det, torch.ones_like(det))
        a = (syy * sxz - sxy * syz) / det
        b = (sxx * syz - sxy * sxz) / det
        # z grows away from the camera: (a, b, -1) points out of the tissue, so into it is
        n = torch.stack([-a, -b, torch.ones_like(a)], dim=1)
        n = n / n.norm(dim=1, keepdim=True)
        n = torch.where(ok[:, None], n, axis)
        ax, ay, az = axis.unbind(1)
        nx, ny, nz = n.unbind(1)  # the cross product by hand: linalg_cross has no ONNX op
        cross = torch.stack([ay * nz - az * ny, az * nx - ax * nz, ax * ny - ay * nx], dim=1)
        return torch.cat([n, axis, cross, (axis * n).sum(1, keepdim=True)], dim=1)

    def forward(self, pose: torch.Tensor) -> torch.Tensor:
        """Poses [B, 7] (camera frame, m) -> [B, 2, h, w] in [0, 1]: tip, axis point."""
        tip, look = self.points(pose)
        return torch.stack([self._blob(tip), self._blob(look)], dim=1)

    def crop(
        self,
        image: torch.Tensor,
        pose: torch.Tensor,
        size_m: float,
        out_hw: tuple[int, int] | None = None,
        jitter: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Resample image [B, C, h, w] to a window `size_m` wide around where the probe looks.

        The output is `out_hw` (default h, w), the window measured at the axis point's depth and
        centred on where the probe axis meets the tissue; outside the image reads 0 (the
        normalised mean). Centring and metric scale make the mask's geometry relative to the probe
        the same wherever the camera stood. `jitter` [B, 3] (training augmentation): centre offset
        in fractions of the half window (u, v) and log scale.
        """
        _, look = self.points(pose)
        u, v, zc = self._project(look)
        h, w = len(self.grid_v), len(self.grid_u)
        half_u = self.K_net[0, 0] * (size_m / 2) / zc  # half window [px]
        half_v = self.K_net[1, 1] * (size_m / 2) / zc
        if jitter is not None:
            u, v = u + jitter[:, 0] * half_u, v + jitter[:, 1] * half_v
            scale = torch.exp(jitter[:, 2])
            half_u, half_v = half_u * scale, half_v * scale
        # the sampling grid of F.affine_grid with a scale-and-shift theta (align_corners=False:
        # output pixel i sits at (2i + 1) / n - 1; pixel centre u of the input at
        # (2u + 1) / w - 1), built separably: affine_grid's general [hw, 3] x [3, 2] product
        # exports as a broadcast multiply and sum that cost a tenth of the graph's time
        oh, ow = out_hw or (h, w)
        xs = (2 * torch.arange(ow, dtype=u.dtype, device=u.device) + 1) / ow - 1
        ys = (2 * torch.arange(oh, dtype=u.dtype, device=u.device) + 1) / oh - 1
        gx = (2 * half_u / w)[:, None] * xs[None, :] + ((2 * u + 1) / w - 1)[:, None]  # [B, ow]
        gy = (2 * half_v / h)[:, None] * ys[None, :] + ((2 * v + 1) / h - 1)[:, None]  # [B, oh]
        b = image.shape[0]
        grid = torch.stack([gx[:, None, :].expand(b, oh, ow), gy[:, :, None].expand(b, oh, ow)],
                           dim=-1)
        return F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros",
                             align_corners=False)


Heads = tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]  # mean, logvar, stop logit
Inputs = tuple[torch.Tensor, torch.Tensor | None]  # the encoder's input, the graph's features
Prediction = tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]  # delta, std, done prob.


class _SharedPolicy(nn.Module):
    """What one network and an ensemble share.

    The config, the normalisation statistics in buffers (fitted on the training split), the
    camera the probe channels project with, and the step from normalised heads to a prediction
    in metres.
    """

    def __init__(self, config: GammaPolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.probe: ProbeChannels | None = None
        if config.needs_camera:
            self.probe = ProbeChannels(*config.image_hw, config.probe_sigma_px,
                                       config.probe_reach_m)
        for k, n in zip(NORM_KEYS, (IMAGE_CHANNELS, IMAGE_CHANNELS, 7, 7, 7, 7), strict=True):
            self.register_buffer(k, torch.ones(n) if k.endswith("std") else torch.zeros(n))

    def set_normalization(self, stats: Mapping[str, np.ndarray | torch.Tensor]) -> None:
        """Install statistics from `training.dataset.fit_normalization` (train split only)."""
        for k in NORM_KEYS:
            v = torch.as_tensor(np.asarray(stats[k]), dtype=torch.float32)
            buf = getattr(self, k)
            if v.shape != buf.shape:
                raise ValueError(
                    f"normalisation {k}: expected shape {tuple(buf.shape)}, got {tuple(v.shape)}"
                )
            if k.endswith("std") and not bool(torch.all(v > 0)):
                raise ValueError(f"normalisation {k}: standard deviations must be > 0")
            buf.copy_(v)

    def set_camera(self, K: np.ndarray, image_hw: tuple[int, int]) -> None:
        """Install the camera the probe channels project with (needed when the config has them)."""
        if self.probe is None:
            raise ValueError("this policy's config has no probe channels or crop; it needs no "
                             "camera")
        self.probe.set_camera(K, image_hw)

    def normalization(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).tolist() for k in NORM_KEYS}

    def heads(
        self, image: torch.Tensor, pose: torch.Tensor, crop_jitter: torch.Tensor | None = None,
        history: torch.Tensor | None = None, count_rate: torch.Tensor | None = None,
    ) -> Heads:
        """(mean, logvar) [B, 7] in normalised units and the stop logit [B] or None."""
        raise NotImplementedError

    def forward_normalized(
        self, image: torch.Tensor, pose: torch.Tensor, crop_jitter: torch.Tensor | None = None,
        history: torch.Tensor | None = None, count_rate: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`heads` without the stop: (mean, logvar) [B, 7] in normalised units."""
        mean, logvar, _ = self.heads(image, pose, crop_jitter, history, count_rate=count_rate)
        return mean, logvar

    def _prediction(
        self, mean: torch.Tensor, logvar: torch.Tensor, done: torch.Tensor | None
    ) -> Prediction:
        """Turn normalised heads into a Prediction.

        delta [B, 7] (metres / quaternion units, camera frame), its standard deviation [B, 7] and
        the done probability [B] (None without a stop head).
        """
        delta = mean * self.action_std + self.action_mean
        std = torch.exp(0.5 * logvar) * self.action_std
        return delta, std, (torch.sigmoid(done) if done is not None else None)

    def predict_all(
        self, image: torch.Tensor, pose: torch.Tensor, history: torch.Tensor | None = None,
        count_rate: torch.Tensor | None = None,
    ) -> Prediction:
        """Predict from a raw image [B, 5, h, w], pose [B, 7] (and history, count_rate).

        history [B, L, 7] with scan memory, count_rate [B, L] [counts/s] for a policy that
        reads the counts. Returns delta [B, 7] (metres / quaternion units, camera frame), its
        standard deviation [B, 7] and the probability [B] that the scan is done (None without
        a stop head).
        """
        return self._prediction(*self.heads(image, pose, history=history, count_rate=count_rate))

    def predict(
        self, image: torch.Tensor, pose: torch.Tensor, history: torch.Tensor | None = None,
        count_rate: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`predict_all` without the stop: delta [B, 7] and its standard deviation [B, 7]."""
        delta, std, _ = self.predict_all(image, pose, history, count_rate)
        return delta, std

    def _loss_and_heads(
        self, batch: Mapping[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, float], Heads]:
        """Return the hybrid loss, its logs and the heads they were computed from."""
        raise NotImplementedError

    def forward(
        self, batch: Mapping[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Run a training step: return (loss, logs of its terms).

        The batch holds {"image", "pose", "action"} (with scan memory "history", with a stop head
        "done" [B] in {0, 1}).
        """
        loss, logs, _ = self._loss_and_heads(batch)
        return loss, logs

    def loss_and_prediction(
        self, batch: Mapping[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, float], Prediction]:
        """Return `forward`'s (loss, logs) and `predict_all`'s (delta, std, done) on the batch.

        From one forward over the batch's observations (validation).
        """
        loss, logs, heads = self._loss_and_heads(batch)
        return loss, logs, self._prediction(*heads)


class GammaPolicy(_SharedPolicy):
    """One network: observation (image, pose) -> Gaussian over the N-step pose delta.

    The Gaussian is per pose component (and with a stop head the network also gives the logit
    of "the scan is done").
    """

    def __init__(self, config: GammaPolicyConfig) -> None:
        if config.ensemble_size != 1:
            raise ValueError(f"GammaPolicy is one network; ensemble_size {config.ensemble_size} "
                             "is a GammaEnsemble (use build_policy)")
        super().__init__(config)
        c = config
        chans = {"rgb": [0, 1, 2], "depth": [3], "mask": [4]}
        picked = [i for name in c.image_inputs for i in chans[name]]
        self.register_buffer("image_inputs", torch.tensor(picked), persistent=False)
        self.all_inputs = picked == list(range(IMAGE_CHANNELS))
        in_ch = (len(picked) + 2 * c.probe_channels + 2 * c.coord_channels + 3 * c.xyz_channels
                 + 2 * bool(c.history_length) + c.coverage_input + c.count_input)
        self.encoder = ResNetEncoder(
            in_ch, c.encoder_width_mult, c.encoder_depth_mult, c.encoder_pool,
            (c.input_height, c.input_width),
        )
        if c.coord_channels:  # CoordConv: u, v in [-1, 1] across the (cropped) image
            v, u = torch.meshgrid(torch.linspace(-1, 1, c.input_height),
                                  torch.linspace(-1, 1, c.input_width), indexing="ij")
            self.register_buffer("coords", torch.stack([u, v])[None], persistent=False)
        hp = c.scaled(c.pose_hidden)
        self.pose_encoder = nn.Sequential(
            nn.Linear(POSE_DIM, hp), nn.ReLU(), nn.Linear(hp, hp), nn.ReLU()
        )
        ch = c.scaled(c.decoder_channels)
        self.channels, self.length = ch, c.decoder_length
        # the features computed in the graph (what is left to scan, how the probe stands)
        self.n_features = COVERAGE_FEATURES * c.coverage_input + TILT_FEATURES * c.tilt_input
        self.coverage_encoder: nn.Module | None = None
        hc = 0
        if self.n_features:
            hc = hp
            self.coverage_encoder = nn.Sequential(
                nn.Linear(self.n_features, hc), nn.ReLU(), nn.Linear(hc, hc), nn.ReLU()
            )
        self.fuse = nn.Linear(self.encoder.out_features + hp + hc, ch * c.decoder_length)
        self.decoder = nn.Sequential(
            *[ResNeXtBlock1d(ch, c.cardinality) for _ in range(c.decoder_blocks)]
        )
        self.translation_head = nn.Sequential(nn.Linear(ch, ch), nn.ReLU(), nn.Linear(ch, 6))
        self.rotation_head = nn.Sequential(nn.Linear(ch, ch), nn.ReLU(), nn.Linear(ch, 8))
        self.stop_head: nn.Module | None = None
        if c.stop_head:
            # with the coverage (and tilt) features the stop also reads them directly
            self.stop_head = nn.Sequential(
                nn.Linear(ch + self.n_features, ch), nn.ReLU(),
                nn.Linear(ch, 1),
            )

    def encoders(self) -> list[ResNetEncoder]:
        """Return the ResNet encoder (a list, as an ensemble's), for ImageNet weights."""
        return [self.encoder]

    def prepare(
        self, image: torch.Tensor, pose: torch.Tensor, crop_jitter: torch.Tensor | None = None,
        history: torch.Tensor | None = None, history_map: torch.Tensor | None = None,
        chunked: bool = False, count_rate: torch.Tensor | None = None,
    ) -> Inputs:
        """Turn a raw image [B, 5, h, w] into the encoder's input and the graph's features.

        The input: normalised, the chosen channels, the drawn probe, 3-D points, history and
        still-to-scan channels, the probe crop and the coordinates. The features computed in the
        graph [B, n_features]: coverage, then tilt; None without either. Nothing here has
        weights, so an ensemble's members share one (`GammaEnsemble.heads`).

        Args:
            image: The raw image [B, 5, h, w] (RGB 0..255, depth m, mask 0..1).
            pose: The tip pose [B, 7], camera frame.
            crop_jitter: The probe crop's training augmentation [B, 3], or None.
            history: The past poses [B, L, 7] (scan memory), or None.
            history_map: `history_map` of `history` (and `count_rate`), when computed
                beforehand (training caches it: no augmentation changes it); None computes it
                here.
            chunked: The coverage distances a few samples at a time
                (`ProbeChannels.unscanned`; `prepare_batch` does, an exported graph does not).
            count_rate: The probe's count rates [B, L] [counts/s] at the history's ticks
                (contract.spec.count_rates), for a policy with count_input; else None.
        """
        c = self.config
        if c.history_length and (history is None or history.shape[1:] != (c.history_length, 7)):
            got = None if history is None else tuple(history.shape)
            raise ValueError(f"this policy needs history [B, {c.history_length}, 7], got {got}")
        if c.count_input and history_map is None and (
                count_rate is None or count_rate.shape[1:] != (c.history_length,)):
            got = None if count_rate is None else tuple(count_rate.shape)
            raise ValueError(f"this policy reads the counts: it needs count_rate "
                             f"[B, {c.history_length}], got {got}")
        feats = None
        x = (image - self.image_mean[None, :, None, None]) / self.image_std[None, :, None, None]
        if not self.all_inputs:
            x = x.index_select(1, self.image_inputs)
        channels = [x]  # joined by one concatenation (each one copies every channel so far)
        if c.probe_channels:
            channels.append(self.probe(pose))
        if c.xyz_channels:
            channels.append(self.probe.points_map(image[:, 3], pose))
        if c.history_length:
            if history_map is None:
                history_map = self.history_map(history, count_rate=count_rate)
            channels.append(history_map)
        if c.coverage_input:
            left, raw = self.probe.unscanned(image[:, 3], image[:, 4], pose, history,
                                             c.coverage_radius_m, chunked=chunked)
            channels.append(left)
            # to O(1) scale: shares as they are, areas as log(1 + cm^2), the centroid in dm
            feats = torch.cat([raw[:, 0:1], torch.log1p(raw[:, 1:2]), raw[:, 2:3],
                               torch.log1p(raw[:, 3:5]), raw[:, 5:] / 10], dim=1)
        if c.tilt_input:  # O(1) already: unit vectors, a sine and a cosine
            tilt = self.probe.tilt(image[:, 3], pose, c.tilt_window_m)
            feats = tilt if feats is None else torch.cat([feats, tilt], dim=1)
        x = torch.cat(channels, dim=1) if len(channels) > 1 else x
        if c.probe_crop_m > 0:
            x = self.probe.crop(x, pose, c.probe_crop_m, (c.input_height, c.input_width),
                                crop_jitter)
        if c.coord_channels:
            x = torch.cat([x, self.coords.expand(x.shape[0], -1, -1, -1)], dim=1)
        return x, feats

    def history_map(self, history: torch.Tensor, running_max: bool = False,
                    count_rate: torch.Tensor | None = None) -> torch.Tensor:
        """Draw past poses [B, L, 7] as `prepare` does: the two scan-memory channels (three).

        With count_input the third is the counts channel, from `count_rate` [B, L]
        [counts/s]. `running_max`: see `ProbeChannels.history_map` (the same values, faster
        outside a graph).
        """
        c = self.config
        counts = self.count_weights(count_rate) if c.count_input else None
        return self.probe.history_map(history, c.history_sigma_m, running_max, counts)

    def count_weights(self, count_rate: torch.Tensor) -> torch.Tensor:
        """Count rates [B, L] [counts/s] -> the counts channel's weights, about [0, 1].

        log(1 + rate / count_scale_cps) / log(1 + count_full_cps / count_scale_cps): the
        background's few hundred counts/s low, a node's thousands high, on one O(1) scale.
        """
        c = self.config
        top = math.log1p(c.count_full_cps / c.count_scale_cps)
        return torch.log1p(count_rate.to(torch.float32).clamp(min=0.0) / c.count_scale_cps) / top

    def prepare_batch(self, batch: Mapping[str, torch.Tensor]) -> Inputs:
        """`prepare` a training or validation batch (its optional keys as they are; chunked)."""
        return self.prepare(batch["image"], batch["pose"], batch.get("crop_jitter"),
                            batch.get("history"), batch.get("history_map"), chunked=True,
                            count_rate=batch.get("count_rate"))

    def trunk(
        self, image: torch.Tensor, pose: torch.Tensor, crop_jitter: torch.Tensor | None = None,
        history: torch.Tensor | None = None, prepared: Inputs | None = None,
        count_rate: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Run everything before the heads.

        Returns the decoder's pooled output z [B, channels] and the features computed in the graph
        [B, n_features] (None without coverage or tilt input). `prepared`: `prepare`'s output
        for these inputs, when already computed (the image, crop_jitter and history are then
        not read).
        """
        x, feats = prepared if prepared is not None else self.prepare(
            image, pose, crop_jitter, history, count_rate=count_rate)
        p = (pose - self.pose_mean) / self.pose_std
        parts = [self.encoder(x), self.pose_encoder(p)]
        if self.coverage_encoder is not None:
            parts.append(self.coverage_encoder(feats))
        f = torch.cat(parts, dim=1)
        z = F.relu(self.fuse(f)).view(-1, self.channels, self.length)
        return self.decoder(z).mean(dim=2), feats

    @staticmethod
    def stop_input(z: torch.Tensor, feats: torch.Tensor | None) -> torch.Tensor:
        """Return what the stop head reads: z, and the graph's features when the policy has them."""
        return z if feats is None else torch.cat([z, feats], dim=1)

    def heads(
        self, image: torch.Tensor, pose: torch.Tensor, crop_jitter: torch.Tensor | None = None,
        history: torch.Tensor | None = None, prepared: Inputs | None = None,
        count_rate: torch.Tensor | None = None,
    ) -> Heads:
        """Return the heads for a raw image [B, 5, h, w], pose [B, 7] and history [B, L, 7].

        History only with scan memory. Returns (mean, logvar) [B, 7] in normalised units and the
        stop logit [B] (None without a stop head). crop_jitter: training augmentation of the probe
        crop (see ProbeChannels.crop). prepared: see `trunk`.
        """
        c = self.config
        z, feats = self.trunk(image, pose, crop_jitter, history, prepared, count_rate)
        t, r = self.translation_head(z), self.rotation_head(z)
        mean = torch.cat([t[:, :3], r[:, :4]], dim=1)
        logvar = torch.cat([t[:, 3:], r[:, 4:]], dim=1)
        logvar = logvar.clamp(c.logvar_min, c.logvar_max)
        done = None
        if self.stop_head is not None:
            done = self.stop_head(self.stop_input(z, feats))[:, 0]
        return mean, logvar, done

    def _loss_and_heads(
        self, batch: Mapping[str, torch.Tensor], prepared: Inputs | None = None,
    ) -> tuple[torch.Tensor, dict[str, float], Heads]:
        """Return the hybrid loss, its terms and the heads they were computed from.

        `prepared`: `prepare_batch(batch)` when already computed (an ensemble's members share it).
        """
        pose, action = batch["pose"], batch["action"]
        if prepared is None:
            prepared = self.prepare_batch(batch)
        mean, logvar, done = self.heads(batch["image"], pose, prepared=prepared)
        target = (action - self.action_mean) / self.action_std
        c = self.config
        huber = F.huber_loss(mean, target, delta=c.huber_delta)
        nll = F.gaussian_nll_loss(mean, target, torch.exp(logvar))
        dq = mean[:, 3:] * self.action_std[3:] + self.action_mean[3:]
        qnorm = ((pose[:, 3:] + dq).norm(dim=1) - 1.0).pow(2).mean()
        loss = c.huber_weight * huber + c.nll_weight * nll + c.quat_norm_weight * qnorm
        logs = {"loss": 0.0, "huber": float(huber.detach()),
                "nll": float(nll.detach()), "quat_norm": float(qnorm.detach())}
        if done is not None:
            stop = F.binary_cross_entropy_with_logits(done, batch["done"].to(done))
            loss = loss + c.stop_weight * stop
            logs["stop_bce"] = float(stop.detach())
        logs["loss"] = float(loss.detach())
        return loss, logs, (mean, logvar, done)


class GammaEnsemble(_SharedPolicy):
    """`ensemble_size` independently initialised GammaPolicy members, one graph in ONNX.

    Each member is trained on its own loss (so they stay different); the ensemble predicts their
    mean with the mixture's variance (mean of the members' variances plus the variance of their
    means).

    The statistics and the camera are installed here and in every member, so the state dict
    keeps the layout checkpoints have always had: these buffers at the top level, each member
    whole under `members.<i>.`.
    """

    def __init__(self, config: GammaPolicyConfig) -> None:
        if config.ensemble_size < 2:
            raise ValueError(f"an ensemble needs ensemble_size >= 2, got {config.ensemble_size}")
        super().__init__(config)
        single = dataclasses.replace(config, ensemble_size=1)
        self.members = nn.ModuleList(GammaPolicy(single) for _ in range(config.ensemble_size))

    def set_normalization(self, stats: Mapping[str, np.ndarray | torch.Tensor]) -> None:
        """Install the normalisation statistics here and in every member."""
        super().set_normalization(stats)
        for m in self.members:
            m.set_normalization(stats)

    def set_camera(self, K: np.ndarray, image_hw: tuple[int, int]) -> None:
        """Install the camera here and in every member."""
        super().set_camera(K, image_hw)
        for m in self.members:
            m.set_camera(K, image_hw)

    def history_map(self, history: torch.Tensor, running_max: bool = False,
                    count_rate: torch.Tensor | None = None) -> torch.Tensor:
        """Draw past poses [B, L, 7] (and count rates) as the members' shared `prepare` does."""
        return self.members[0].history_map(history, running_max, count_rate)

    def encoders(self) -> list[ResNetEncoder]:
        """Each member's ResNet encoder, for ImageNet weights."""
        return [m.encoder for m in self.members]

    def _combine(self, outs: list[Heads]) -> Heads:
        """Combine members' heads into the mixture's.

        Mean of means, log of (mean variance + variance of the means), and the members' mean done
        probability as a logit.
        """
        means = torch.stack([o[0] for o in outs])
        var = torch.stack([o[1].exp() for o in outs]).mean(0) + means.var(0, correction=0)
        done = None
        if self.config.stop_head:
            p = torch.stack([torch.sigmoid(o[2]) for o in outs]).mean(0)
            done = torch.logit(p, eps=1e-6)
        return means.mean(0), var.log(), done

    def heads(
        self, image: torch.Tensor, pose: torch.Tensor, crop_jitter: torch.Tensor | None = None,
        history: torch.Tensor | None = None, count_rate: torch.Tensor | None = None,
    ) -> Heads:
        """Return the mixture of the members' `GammaPolicy.heads`.

        The members read one `prepare` (the drawn channels, the coverage and tilt features and
        the crop: no weights, the same config and buffers), computed once rather than once per
        member (in the exported graph too).
        """
        prepared = self.members[0].prepare(image, pose, crop_jitter, history,
                                           count_rate=count_rate)
        return self._combine([m.heads(image, pose, prepared=prepared) for m in self.members])

    def _loss_and_heads(
        self, batch: Mapping[str, torch.Tensor]
    ) -> tuple[torch.Tensor, dict[str, float], Heads]:
        """Return the mean of the members' own losses and logs, and the mixture of their heads.

        Each member fits the labels alone, so they stay different; this is not the loss of their
        average.
        """
        prepared = self.members[0].prepare_batch(batch)  # shared, as in `heads`
        parts = [m._loss_and_heads(batch, prepared) for m in self.members]
        logs = {k: sum(p[1][k] for p in parts) / len(parts) for k in parts[0][1]}
        loss = sum(p[0] for p in parts) / len(parts)
        return loss, logs, self._combine([p[2] for p in parts])


Policy = GammaPolicy | GammaEnsemble  # what build_policy returns


def build_policy(config: GammaPolicyConfig) -> Policy:
    """Build the policy a config describes: one network, or an ensemble of `ensemble_size`."""
    return GammaEnsemble(config) if config.ensemble_size > 1 else GammaPolicy(config)


class ObservationPolicy(nn.Module):
    """The wire interface, exported: observation tensors in, the prediction out.

    (rgb uint8, depth m, mask uint8, pose, with scan memory history, and with count_input
    count_rate) -> (delta m, std, and with a stop head done in [0, 1]).
    """

    def __init__(self, policy: Policy) -> None:
        super().__init__()
        self.policy = policy
        self.out_hw = policy.config.image_hw

    def forward(
        self, rgb: torch.Tensor, depth: torch.Tensor, mask: torch.Tensor, pose: torch.Tensor,
        history: torch.Tensor | None = None, count_rate: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, ...]:
        """Predict from wire tensors: (delta, std), and done with a stop head."""
        image = prepare_image(rgb, depth, mask, self.out_hw)
        hist = history.to(torch.float32) if history is not None else None
        delta, std, done = self.policy.predict_all(image, pose.to(torch.float32), hist,
                                                   count_rate)
        return (delta, std) if done is None else (delta, std, done)


def count_parameters(model: nn.Module) -> int:
    """Return the number of parameters of `model`."""
    return sum(p.numel() for p in model.parameters())
