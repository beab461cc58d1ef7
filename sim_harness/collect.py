"""Demonstration collection: sample a target area and a camera, plan and follow the expert path.

Sampling follows the paper; the expert path is followed with Pinocchio IK at the control rate
and every tick is recorded.

A demonstration depends only on (seed, index). One that cannot be executed (target off the
tissue, unreachable, probe touching the tissue) is rejected and resampled; the reasons are
counted in its record.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
from typing import Any

import numpy as np
from shapely.geometry import Polygon, box

from gammapilot.sim_harness.camera import Camera
from gammapilot.sim_harness.dataset import DATASET_VERSION, SPLITS, Demo, in_splits, split_of
from gammapilot.sim_harness.expert import (
    ExpertConfig,
    PathOffTissueError,
    PlannedPath,
    ScanPlane,
    plan_path,
)
from gammapilot.sim_harness.planner import (
    CoverageConfig,
    TargetAreaConfig,
    coverage_path,
    path_length,
    sample_target_area,
)
from gammapilot.sim_harness.radiotracer import ProbeCounter, RadiationConfig, Sources, draw_sources
from gammapilot.sim_harness.refine import GAIN_KEYS, RefineConfig, expert_heading
from gammapilot.sim_harness.scenes import SceneSpec, scene_from_json, scene_to_json


@dataclasses.dataclass(frozen=True)
class CameraRule:
    """The demonstration camera (the paper's rule), placed relative to the target area.

    It looks at the target area's centre from a distance at which the area fills `fill_share` of
    the image, tilted `tilt_deg` from vertical on the side away from the robot, with small random
    tilt, azimuth and roll about the optical axis (a laparoscope keeps the horizon roughly
    level). Angles in degrees, distances in m.
    """

    fov_deg: float = 60.0
    fill_share: float = 0.06
    min_distance_m: float = 0.06
    max_distance_m: float = 0.22
    tilt_deg: float = 40.0
    tilt_jitter_deg: float = 5.0
    azimuth_jitter_deg: float = 15.0
    roll_jitter_deg: float = 5.0


@dataclasses.dataclass(frozen=True)
class AppearanceRule:
    """Per-demonstration light direction and texture tint (each channel times U(1 - tint, 1))."""

    light_elevation_deg: tuple[float, float] = (40.0, 85.0)
    tint: float = 0.15


@dataclasses.dataclass(frozen=True)
class GeneratorConfig:
    """Everything that decides a dataset.

    Defaults: the paper's 250 demonstrations from five scenes at 10 Hz, 128 x 128 images,
    N = 10. Demonstration i is made on scenes[i % len]: a built-in index or a placed user mesh
    (`UserMeshConfig`, stored in full in the JSON). `splits`: make only the demonstrations of
    these splits (`split_of` of the whole draw of n_demos), e.g. ("train", "valid") when nothing
    will read the test split: the same demonstrations of those splits, the others not made.
    """

    n_demos: int = 250
    scenes: tuple[SceneSpec, ...] = (0, 1, 2, 3, 4)
    seed: int = 0
    image_height: int = 128
    image_width: int = 128
    action_horizon: int = 10
    edge_margin_m: float = 0.03  # target centres stay this far inside the patch
    min_clearance_m: float = 0.002  # robot-tissue distance below this counts as contact
    min_visible_share: float = 0.5  # of the target area the camera must see in the first frame
    max_attempts: int = 30
    target: TargetAreaConfig = dataclasses.field(default_factory=TargetAreaConfig)
    coverage: CoverageConfig = dataclasses.field(default_factory=CoverageConfig)
    expert: ExpertConfig = dataclasses.field(default_factory=ExpertConfig)
    camera: CameraRule = dataclasses.field(default_factory=CameraRule)
    appearance: AppearanceRule = dataclasses.field(default_factory=AppearanceRule)
    radiation: RadiationConfig = dataclasses.field(default_factory=RadiationConfig)
    splits: tuple[str, ...] = SPLITS
    # the expert's second look after the raster where its counts leave a node open
    # (sim_harness/refine.py); "none": the paper's raster alone
    refine: RefineConfig = dataclasses.field(default_factory=lambda: RefineConfig(move="none"))
    # record the node posterior (client/posterior.py) after every tick's counts: obs/posterior_p,
    # obs/posterior_mean_world, obs/posterior_spread_m (what a count-aware learner may read)
    posterior: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "splits", tuple(self.splits))  # JSON gives a list
        if (not self.splits or not set(self.splits) <= set(SPLITS)
                or len(set(self.splits)) != len(self.splits)):
            raise ValueError(f"splits: distinct names from {', '.join(SPLITS)}, got "
                             f"{', '.join(self.splits) or 'none'}")
        if self.n_demos < 1:
            raise ValueError(f"n_demos: must be >= 1, got {self.n_demos}")
        if not self.scenes:
            raise ValueError("scenes: at least one scene is needed")
        if self.action_horizon < 1:
            raise ValueError(f"action_horizon: must be >= 1, got {self.action_horizon}")
        if self.posterior and not self.radiation.counts:
            raise ValueError("posterior: it is made from the counts; they are off")

    def to_json(self) -> str:
        """Return the config as JSON text with sorted keys.

        `splits` appears only when it leaves a split out, `refine` only when it is on and its
        information-gain settings only with move "gain", `posterior` only when on, so the
        datasets made before they existed keep the config text they recorded.
        """
        d = dataclasses.asdict(self)
        if self.splits == SPLITS:
            del d["splits"]
        if not self.posterior:
            del d["posterior"]
        if self.refine.move == "none":
            del d["refine"]
        elif self.refine.move != "gain":
            for key in GAIN_KEYS:
                del d["refine"][key]
        return json.dumps(d, sort_keys=True)

    def makes(self, index: int) -> bool:
        """Whether demonstration `index` of the draw is made (its split is one of `splits`)."""
        return in_splits(index, self.n_demos, self.seed, self.splits)

    @classmethod
    def from_json(cls, text: str) -> GeneratorConfig:
        """Read a config back from `to_json`'s text."""
        d = json.loads(text)
        nested = {
            "target": TargetAreaConfig,
            "coverage": CoverageConfig,
            "expert": ExpertConfig,
            "camera": CameraRule,
            "appearance": AppearanceRule,
        }
        for key, typ in nested.items():
            if key in d:
                sub = d[key]
                if key == "appearance":
                    sub = {**sub, "light_elevation_deg": tuple(sub["light_elevation_deg"])}
                d[key] = typ(**sub)
        d["scenes"] = tuple(scene_from_json(s) for s in d.get("scenes", (0,)))
        if "radiation" in d:
            d["radiation"] = RadiationConfig.from_dict(d["radiation"])
        if "refine" in d:
            d["refine"] = RefineConfig(**{k: tuple(v) if isinstance(v, list) else v
                                          for k, v in d["refine"].items()})
        return cls(**d)


def root_attrs(cfg: GeneratorConfig) -> dict[str, Any]:
    """Return the `data` group's attributes for a dataset generated with cfg."""
    env_args = {
        "env_name": "gammapilot-sim",
        "type": "pybullet",
        "env_kwargs": {
            "scenes": [scene_to_json(s) for s in cfg.scenes],
            "image_height": cfg.image_height,
            "image_width": cfg.image_width,
            "control_rate_hz": cfg.expert.control_rate_hz,
        },
    }
    return {
        "env_args": json.dumps(env_args),
        "generator_config": cfg.to_json(),
        "seed": cfg.seed,
        "version": DATASET_VERSION,
        "action_horizon": cfg.action_horizon,
        "control_rate_hz": cfg.expert.control_rate_hz,
        "image_height": cfg.image_height,
        "image_width": cfg.image_width,
    }


class RejectedError(Exception):
    """This draw cannot be executed; `reason` is counted and another draw is made."""

    def __init__(self, reason: str, detail: str = ""):
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


def camera_distance_m(area_m2: float, rule: CameraRule) -> float:
    """Distance at which an area fills `fill_share` of a square image of vertical fov."""
    width = math.sqrt(area_m2 / rule.fill_share)
    d = width / (2.0 * math.tan(math.radians(rule.fov_deg) / 2.0))
    return float(np.clip(d, rule.min_distance_m, rule.max_distance_m))


def place_camera(
    world, target_point: np.ndarray, area_m2: float, cfg: GeneratorConfig, rng: np.random.Generator
) -> tuple[Camera, dict[str, float]]:
    """Place the demonstration camera for a target area centred at target_point.

    Args:
        world: The SimWorld of the scene.
        target_point: Centre of the target area on the tissue [3] [m].
        area_m2: Area of the target [m²].
        cfg: The generator config (its camera rule).
        rng: The episode's random stream.
    """
    rule = cfg.camera
    base = np.asarray(world.config.robot.base_position_m, float)
    away = target_point[:2] - base[:2]
    azimuth = math.atan2(away[1], away[0]) + math.radians(
        rng.uniform(-rule.azimuth_jitter_deg, rule.azimuth_jitter_deg)
    )
    tilt = math.radians(rule.tilt_deg + rng.uniform(-rule.tilt_jitter_deg, rule.tilt_jitter_deg))
    roll = rng.uniform(-rule.roll_jitter_deg, rule.roll_jitter_deg)
    d = camera_distance_m(area_m2, rule)
    direction = np.array(
        [math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth), math.cos(tilt)]
    )
    cam = Camera.look_at(
        target_point + d * direction,
        target_point,
        roll_deg=roll,
        fov_deg=rule.fov_deg,
        width=cfg.image_width,
        height=cfg.image_height,
    )
    return cam, {
        "distance_m": d,
        "tilt_deg": math.degrees(tilt),
        "azimuth_deg": math.degrees(azimuth),
        "roll_deg": roll,
    }


@dataclasses.dataclass
class Episode:
    """One drawn scan: target area, camera, appearance and the expert's plan."""

    polygon: Polygon  # target area, world x-y [m]
    polygon_world: np.ndarray  # its corners on the tissue [P, 3]
    camera: Camera
    light: Any  # sim_harness.world.Lighting
    tint_rgb: tuple[float, float, float]
    plane: ScanPlane
    path_uv: np.ndarray  # the 2-D coverage path (scan plane) [M, 2]
    planned: PlannedPath
    info: dict[str, Any]
    sources: Sources | None = None  # the radiotracer (sim_harness.radiotracer)


def sample_episode(world, rng: np.random.Generator, cfg: GeneratorConfig) -> Episode:
    """Draw a target area, a camera and the lighting the paper's way, and plan the expert path.

    Steps 1-4. Raises RejectedError when the draw cannot be scanned.
    """
    from gammapilot.sim_harness.world import Lighting

    lo, hi = world.scene.bounds[0, :2], world.scene.bounds[1, :2]
    inner = box(*(lo + cfg.edge_margin_m), *(hi - cfg.edge_margin_m))
    centre = rng.uniform(lo + cfg.edge_margin_m, hi - cfg.edge_margin_m)
    poly = sample_target_area(rng, centre, cfg.target)
    if not box(*(lo + 0.005), *(hi - 0.005)).contains(poly) or not inner.contains(poly.centroid):
        raise RejectedError("off_tissue", "target area beyond the patch")
    c = np.array(poly.centroid.coords[0])
    pts, _, hit = world.project_down(c[None])
    if not hit[0]:
        raise RejectedError("off_tissue", "no tissue under the target centre")
    camera, cam_info = place_camera(world, pts[0], poly.area, cfg, rng)
    el = math.radians(rng.uniform(*cfg.appearance.light_elevation_deg))
    az = rng.uniform(0, 2 * math.pi)
    light = Lighting(
        direction=(math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))
    )
    tint = tuple(float(x) for x in rng.uniform(1 - cfg.appearance.tint, 1.0, 3))

    plane = ScanPlane.from_camera(camera.T_world_cam, c)
    poly_uv = Polygon(plane.to_uv(np.asarray(poly.exterior.coords)))
    path_uv = coverage_path(poly_uv, cfg.coverage)
    try:
        planned = plan_path(path_uv, plane, world, cfg.expert,
                            heading_world=expert_heading(world, poly))
    except PathOffTissueError as e:
        raise RejectedError("off_tissue", str(e)) from None
    info = {
        "scene": world.scene.name,
        "path_length_m": path_length(path_uv),
        "area_m2": float(poly.area),
        "duration_s": planned.duration_s,
        "camera": cam_info,
        "light_direction": list(light.direction),
        "tint_rgb": list(tint),
    }
    corners, _, hit = world.project_down(np.asarray(poly.exterior.coords)[:-1])
    if not np.all(hit):
        raise RejectedError("off_tissue", "a corner of the target area misses the tissue")
    return Episode(poly, corners, camera, light, tint, plane, path_uv, planned, info)


def start_configuration(world, episode: Episode) -> np.ndarray:
    """Joint positions that put the tip on the plan's first pose (raises RejectedError)."""
    first = world.kin.solve_ik(episode.planned.pose_world[0], world.kin.home_q)
    if not first.ok:
        raise RejectedError("unreachable", "first waypoint")
    return first.q


def track_expert(world, episode: Episode, cfg: GeneratorConfig, record: bool = True):
    """Follow the plan with IK at the control rate; with `record`, render and record each tick.

    Raises RejectedError on an unreachable waypoint, a joint speed over its limit, or contact
    with the tissue. Returns the recorded arrays (empty without `record`).
    """
    kin = world.kin
    dt = 1.0 / cfg.expert.control_rate_hz
    planned = episode.planned
    q = start_configuration(world, episode)
    rec = collections.defaultdict(list)
    for t in range(len(planned.time_s)):
        if t > 0:
            res = kin.solve_ik(planned.pose_world[t], q)
            if not res.ok:
                raise RejectedError("unreachable", f"waypoint {t}")
            if np.any(np.abs(res.q - q) > kin.v_max * dt * 1.0001):
                raise RejectedError("too_fast", f"joint speed limit at waypoint {t}")
            q = res.q
        world.set_joints(q)
        if world.tissue_distance(0.02) < cfg.min_clearance_m:
            raise RejectedError("contact", f"robot touches the tissue at waypoint {t}")
        if record or t == 0:
            frame = world.render(episode.camera, episode.polygon, episode.light, episode.tint_rgb)
            if t == 0 and frame.mask.sum() < cfg.min_visible_share * visible_pixels(episode):
                raise RejectedError("occluded", "the robot hides the target area from the camera")
        if record:
            rec["rgb"].append(frame.rgb)
            rec["depth"].append(frame.depth)
            rec["mask"].append(frame.mask)
            rec["pose_world"].append(world.tip_pose())
            rec["joints"].append(q.copy())
    return {k: np.stack(v) for k, v in rec.items()}


def visible_pixels(episode: Episode) -> float:
    """Return the pixels the target area would cover in the image with nothing in front of it.

    The polygon's corners on the tissue, projected (relief inside the polygon ignored).
    """
    cam = episode.camera
    uv, z = cam.project(episode.polygon_world)
    if np.any(z <= 0):
        return float("inf")
    return float(Polygon(uv).buffer(0).area)


def draw_episode(world, rng: np.random.Generator, cfg: GeneratorConfig, record: bool = True,
                 counts_rng: np.random.Generator | None = None):
    """Draw until the expert can execute an episode.

    Returns (episode, recording, rejection counts). Raises RuntimeError after cfg.max_attempts
    draws. With `cfg.refine` on, the expert's plan is the raster followed by its refine moves,
    decided from the counts along the raster drawn from `counts_rng` (the episode's count
    stream; None: cfg.seed's first); where the arm cannot follow the moves, the raster alone
    (`episode.info["refine"]` says which).
    """
    rejected: collections.Counter[str] = collections.Counter()
    refine = cfg.refine.move != "none"
    for _ in range(cfg.max_attempts):
        try:
            episode = sample_episode(world, rng, cfg)
            # with refine, the raster is checked here without recording (the same draws are
            # accepted as without it) and recorded once, with the moves, when they are known
            recording = track_expert(world, episode, cfg, record and not refine)
        except RejectedError as r:
            rejected[r.reason] += 1
            continue
        # The sources come from a child of the draw's stream: the same for a demonstration and
        # for a rollout of the same draw, and the stream itself is left as it was.
        episode.sources = draw_sources(world, episode.polygon, rng.spawn(1)[0], cfg.radiation)
        if refine:
            counts_rng = counts_rng or np.random.default_rng([cfg.seed, 0, COUNT_DRAWS])
            episode, recording = _with_refine_moves(world, episode, cfg, record, counts_rng)
        return episode, recording, dict(rejected)
    raise RuntimeError(f"no executable draw in {cfg.max_attempts} attempts ({dict(rejected)})")


def _with_refine_moves(world, episode: Episode, cfg: GeneratorConfig, record: bool,
                       counts_rng: np.random.Generator):
    """Return the episode with its refine moves planned after the raster, and its recording.

    The raster's info gains `raster_ticks` (the ticks before the moves: the rest is the
    refining phase), `refine_moves` and `refine` ("planned", "none open", or "unreachable":
    the arm could not follow the moves, so the raster alone).
    """
    from gammapilot.sim_harness.refine import plan_refinement

    ext, moves = plan_refinement(world, episode, cfg, counts_rng)
    raster = episode.planned
    info = {**episode.info, "raster_ticks": len(raster.time_s), "refine_moves": 0,
            "refine": "none open"}
    if ext is not None:
        longer = dataclasses.replace(episode, planned=ext)
        try:
            recording = track_expert(world, longer, cfg, record)
        except RejectedError:
            info["refine"] = "unreachable"
        else:
            longer.info = {**info, "refine_moves": moves, "refine": "planned",
                           "duration_s": ext.duration_s}
            return longer, recording
    episode.info = info
    return episode, track_expert(world, episode, cfg, record)


def collect_demo(index: int, cfg: GeneratorConfig, cache: dict[int, Any]) -> tuple[Demo, dict]:
    """Make demonstration `index` of the dataset cfg describes.

    `cache` keeps one SimWorld per scene for this process.
    """
    if not 0 <= index < cfg.n_demos:
        raise ValueError(f"index: {index} is outside 0..{cfg.n_demos - 1}")
    world = world_for(cfg.scenes[index % len(cfg.scenes)], cache)
    world.reset_renderer()  # the same frames whichever demonstrations the worker made before
    rng = np.random.default_rng([cfg.seed, index])
    try:
        ep, rec, rejected = draw_episode(world, rng, cfg, record=True,
                                         counts_rng=demo_counts_rng(cfg.seed, index))
    except RuntimeError as e:
        raise RuntimeError(f"demonstration {index}: {e}") from None
    info = {
        **ep.info,
        "index": index,
        "split": split_of(index, cfg.n_demos, cfg.seed),
        "num_samples": len(ep.planned.time_s),
        "rejected": rejected,
    }
    info["sources"] = ep.sources.to_dict()
    counts = None
    if cfg.radiation.counts:
        counter = ProbeCounter(world, ep.sources, cfg.radiation.probe,
                               cfg.expert.control_rate_hz, demo_counts_rng(cfg.seed, index))
        counts = counter.counts(rec["pose_world"])
    posterior = None
    if cfg.posterior and counts is not None:
        from gammapilot.client.gamma import probe_axis
        from gammapilot.sim_harness.refine import episode_posterior

        poses = np.asarray(rec["pose_world"], float)
        posterior = episode_posterior(cfg, world, ep).track(
            poses[:, :3], probe_axis(poses), counts, 1.0 / cfg.expert.control_rate_hz)
    poly_xy = np.asarray(ep.polygon.exterior.coords)[:-1]
    demo = Demo(
        index=index,
        scene=world.scene.name,
        rgb=rec["rgb"],
        depth=rec["depth"],
        mask=rec["mask"],
        pose_cam=ep.camera.pose_in_camera(rec["pose_world"]),
        pose_world=rec["pose_world"],
        joints=rec["joints"],
        time_s=ep.planned.time_s,
        K=ep.camera.K,
        T_world_cam=ep.camera.T_world_cam,
        target_polygon=poly_xy,
        target_polygon_world=ep.polygon_world,
        planned_path_world=ep.planned.pose_world,
        demo_config=info,
        counts=counts,
        sources=ep.sources,
        posterior=posterior,
    )
    return demo, info


COUNT_DRAWS = 13  # third seed word of the Poisson draws of the probe's counts


def demo_counts_rng(seed: int, index: int) -> np.random.Generator:
    """Return the random stream of demonstration `index`'s counts: rng([seed, index, 13])."""
    return np.random.default_rng([seed, index, COUNT_DRAWS])


def world_for(scene: SceneSpec | str, cache: dict[Any, Any]):
    """Return the process's SimWorld for a scene (built once, then reused)."""
    from gammapilot.sim_harness.world import SimWorld

    if scene not in cache:
        cache[scene] = SimWorld(scene)
    return cache[scene]
