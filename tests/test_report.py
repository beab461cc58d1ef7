"""The rollout report: the table (every policy row with its means and how its episodes ended),
the episode picture (what counts as covered) and the video (its legend)."""

import math

import numpy as np

from gammapilot.client.report import (
    COLUMNS,
    VIDEO_MARKS,
    episode_picture,
    episode_video,
    markdown_table,
    write_report,
)


def row(**kw):
    base = {c[0]: 1.0 for c in COLUMNS}
    base.update(policy="service", episodes=4, contacts=0, holds=2, ends_done=2, ends_stopped=1,
                ends_time_limit=1, ends_lost=0)
    return {**base, **kw}


def test_the_table_shows_end_reasons_beside_the_existing_columns():
    head, _, body = markdown_table([row()]).splitlines()
    names = [c.strip() for c in head.strip("|").split("|")]
    assert names[:3] == ["policy", "episodes", "success"] and "holds" in names
    assert names[-4:] == ["done", "stopped", "time limit", "lost"]
    cells = [c.strip() for c in body.strip("|").split("|")]
    assert cells[-4:] == ["2", "1", "1", "0"] and cells[0] == "service"


def test_a_row_without_end_counts_prints_n_a():
    old = {k: v for k, v in row().items() if not k.startswith("ends_")}
    cells = [c.strip() for c in markdown_table([old]).splitlines()[2].strip("|").split("|")]
    assert cells[-4:] == ["n/a"] * 4


def test_write_report_puts_the_table_in_report_md(tmp_path):
    md = write_report(tmp_path, [row(distance_error_cm=math.nan)], [],
                      {"footprint_radius_m": 0.005})
    text = md.read_text()
    assert "| done | stopped | time limit | lost |" in text and "| n/a |" in text
    assert (tmp_path / "report.json").is_file()


def _steps(n: int, size: int = 32) -> list[dict]:
    K = np.array([[30.0, 0, size / 2], [0, 30.0, size / 2], [0, 0, 1]])
    return [{"rgb": np.full((size, size, 3), 90, np.uint8),
             "mask": np.zeros((size, size), np.uint8), "K": K,
             "tip_pose_cam": np.array([0, 0, 0.1, 1, 0, 0, 0.0]),
             "pred_delta": np.array([0.01, 0, 0, 0, 0, 0, 0.0]),
             "expert_delta": np.array([0, 0.01, 0, 0, 0, 0, 0.0]),
             "time_s": np.array([0.1 * i])} for i in range(n)]


def test_the_video_has_a_legend_strip_under_the_image_naming_its_marks(tmp_path):
    import imageio.v3 as iio

    path = episode_video(tmp_path / "e.mp4", _steps(4, size=64), fps=10.0, scale=3)
    frames = iio.imread(path)
    assert frames.shape[2] == 3 * 64 and frames.shape[1] in (3 * 64 + 16, 3 * 64 + 32)
    strip = frames[0, 3 * 64:].astype(int)
    for _, rgb in VIDEO_MARKS[1:]:  # each colour's swatch (the codec shifts colours a little)
        assert (np.abs(strip - rgb).sum(axis=2) < 90).any()


def test_the_picture_shades_only_the_footprint_inside_the_target(tmp_path):
    from PIL import Image
    from shapely.geometry import Point

    square = [(0, 0), (0.04, 0), (0.04, 0.04), (0, 0.04), (0, 0)]
    summary = {"policy": "p", "episode": 0, "polygon_xy": square,
               "planned_hits_xy": [[0.0, 0.0], [0.04, 0.04]]}
    covered = Point(0.04, 0.02).buffer(0.015)  # half inside, half outside the square
    metrics = {"coverage": 0.1, "expert_coverage": 1.0}
    img = np.asarray(Image.open(episode_picture(tmp_path / "e.png", summary, [], covered,
                                                metrics)).convert("RGB")).astype(int)
    green = (np.abs(img - [177, 219, 177]).sum(axis=2) < 25).sum()  # tab:green at alpha 0.35
    grey = (np.abs(img - [236, 236, 236]).sum(axis=2) < 6).sum()  # grey at alpha 0.15
    assert green > 200 and grey > 200


def test_the_pictures_draw_the_expert_plans_refine_passes_apart(tmp_path):
    from PIL import Image
    from shapely.geometry import Polygon

    square = [(0, 0), (0.04, 0), (0.04, 0.04), (0, 0.04), (0, 0)]
    plan = [[0.0, 0.01], [0.04, 0.01], [0.02, 0.0], [0.02, 0.04]]  # a line, then a pass across
    metrics = {"coverage": 0.5, "expert_coverage": 1.0}

    def purple(summary):
        img = np.asarray(Image.open(episode_picture(tmp_path / "e.png", summary, [], Polygon(),
                                                    metrics)).convert("RGB")).astype(int)
        return int((np.abs(img - [148, 103, 189]).sum(axis=2) < 40).sum())  # tab:purple

    plain = {"policy": "expert", "episode": 0, "polygon_xy": square, "planned_hits_xy": plan}
    assert purple(plain) == purple({**plain, "planned_raster_ticks": 4}) < 10  # all raster
    assert purple({**plain, "planned_raster_ticks": 2}) > 100  # a 4 cm dotted pass, its key


def test_the_count_rate_map_marks_the_posteriors_mean_where_it_says_a_node_is(tmp_path):
    from PIL import Image

    from gammapilot.client.report import count_rate_map

    square = [(0, 0), (0.04, 0), (0.04, 0.04), (0, 0.04), (0, 0)]
    steps = [{"hit_xy": np.array([0.005 * k, 0.01]), "counts": np.array([k % 3])}
             for k in range(9)]
    plain = {"policy": "expert", "episode": 0, "polygon_xy": square, "control_rate_hz": 10.0,
             "planned_hits_xy": [[0.0, 0.01], [0.04, 0.01]],
             "radiation": {"sources": {"kind": ["node"], "position_world": [[0.01, 0.03, -0.01]],
                                       "activity_mbq": [1.0], "depth_m": [0.01]}}}
    metrics = {"nodes": 1, "detectable": [True], "found_world": [], "nodes_found": 0,
               "false_positives": 0}

    def magenta(summary):
        path = count_rate_map(tmp_path / "c.png", summary, steps, metrics)
        img = np.asarray(Image.open(path).convert("RGB")).astype(int)
        return int((np.abs(img - [255, 0, 255]).sum(axis=2) < 60).sum())

    post = {"p_present": 0.99, "mean_world_m": [0.03, 0.03, -0.01], "spread_xy_m": 0.003}
    assert magenta(plain) == 0
    assert magenta({**plain, "posterior": post}) > 50  # its mark, its circle and their key
    assert magenta({**plain, "posterior": {**post, "p_present": 0.1}}) == 0  # no node: no mark
