"""The rollout report: tables per policy, a picture per episode and a video of the camera view.

JSON and Markdown tables with a row per policy (its means, and how its episodes ended), a
picture per episode (target polygon, covered area shaded, executed path over the expert's)
and a video of the camera view with the target mask and the predicted motion drawn in.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gammapilot.common.atomic import atomic_path, atomic_write_text

COLUMNS = (
    ("policy", "policy", "{}"),
    ("episodes", "episodes", "{}"),
    ("success_rate", "success", "{:.0%}"),
    ("coverage_pct", "coverage %", "{:.1f}"),
    ("coverage_vs_expert_pct", "vs expert %", "{:.1f}"),
    ("distance_error_cm", "dist. err. cm", "{:.2f}"),
    ("angle_error_deg", "angle err. deg", "{:.1f}"),
    ("standoff_error_mm", "standoff err. mm", "{:.1f}"),
    ("tilt_deg", "tilt deg", "{:.1f}"),
    ("uncounted_pct", "ticks uncounted %", "{:.1f}"),  # tilted or off the standoff
    ("path_length_cm", "path cm", "{:.1f}"),
    ("expert_path_length_cm", "expert path cm", "{:.1f}"),
    ("duration_s", "duration s", "{:.1f}"),
    ("contacts", "contacts", "{}"),
    ("holds", "holds", "{}"),
    # the probe's counts (client/localise.py): nodes above the detection limit
    ("detection_rate", "nodes found", "{:.0%}"),
    ("localisation_error_mm", "loc. err. mm", "{:.1f}"),
    ("lateral_error_mm", "lateral err. mm", "{:.1f}"),
    ("false_positives_per_episode", "false pos./ep.", "{:.2f}"),
    ("detection_success_rate", "all found", "{:.0%}"),
    ("ends_done", "done", "{}"),  # how episodes ended: the learned stop
    ("ends_stopped", "stopped", "{}"),  # the motion rule
    ("ends_time_limit", "time limit", "{}"),
    ("ends_lost", "lost", "{}"),  # the service was lost
)


def _fmt(fmt: str, v: Any) -> str:
    if isinstance(v, float) and not math.isfinite(v):  # also a column the row lacks
        return "n/a"
    return fmt.format(v)


def markdown_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Format the policy rows as the report's Markdown table (COLUMNS)."""
    head = "| " + " | ".join(c[1] for c in COLUMNS) + " |"
    sep = "|" + "|".join("---" for _ in COLUMNS) + "|"
    body = ["| " + " | ".join(_fmt(c[2], r.get(c[0], math.nan)) for c in COLUMNS) + " |"
            for r in rows]
    return "\n".join([head, sep, *body])


def write_report(
    out_dir: str | Path,
    rows: Sequence[Mapping[str, Any]],
    episodes: Sequence[Mapping[str, Any]],
    meta: Mapping[str, Any],
) -> Path:
    """report.json and report.md in out_dir; returns the Markdown path."""
    out = Path(out_dir)
    body = {"meta": dict(meta), "policies": list(rows), "episodes": list(episodes)}
    atomic_write_text(out / "report.json", json.dumps(body, indent=2, default=_jsonable))
    lines = [
        "# gammapilot closed-loop rollout report",
        "",
        f"Episodes drawn from held-out seeds; coverage counts the target area within "
        f"{1000 * meta.get('footprint_radius_m', float('nan')):.0f} mm of the probe axis' hit "
        "point while the standoff is 3 ± 1 cm and the tilt at most 15°. Success: coverage at "
        "least 90% of the expert's planned raster's on the same episode, no contact, the scan "
        "ended by the policy before the time limit (twice the expert's duration). The last "
        "columns count how episodes ended: done (the policy's learned stop), stopped (it stood "
        "still: the motion rule), time limit, lost (the service). From the probe's counts (a "
        "maximum-likelihood fit with a likelihood-ratio test, client/localise.py): nodes found, of "
        "those above the detection limit (>= 1 MBq, <= 2 cm deep); their median localisation "
        "error (3-D, and in x-y); false positives per episode; all found: the second success "
        "rule, every node above the detection limit found and no contact.",
        "",
        *_perturbation_lines(episodes),
        markdown_table(rows),
        "",
        "## Episodes",
        "",
        "| policy | episode | scene | ticks | end | coverage % | expert % | success "
        "| nodes (detectable) | found | errors mm | false pos. | all found |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for e in episodes:
        lines.append(
            f"| {e['policy']} | {e['episode']} | {e['scene']} | {e['ticks']} | "
            f"{e['end_reason']} | {100 * e['coverage']:.1f} | {100 * e['expert_coverage']:.1f} "
            f"| {'yes' if e['success'] else 'no'} | {_detection_cells(e)} |"
        )
        for key in ("picture", "count_map"):
            if e.get(key):
                lines.append(f"|  | ![{e['policy']} {e['episode']}]({e[key]}) |||||||||||")
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
    return out / "report.md"


def _perturbation_lines(episodes: Sequence[Mapping[str, Any]]) -> list[str]:
    """Name the perturbations the episodes ran under (sim_harness.perturbation), per policy.

    Nothing when none had any; else one line per policy and setting, with the answers that came
    late or never over its episodes.
    """
    seen: dict[tuple[str, str], dict[str, int]] = {}
    for e in episodes:
        if not e.get("perturbation"):
            continue
        what = ", ".join(f"{k}={v}" for k, v in sorted(e["perturbation"].items()))
        stats = seen.setdefault((e["policy"], what), {"episodes": 0, "late": 0, "lost": 0})
        stats["episodes"] += 1
        for k in ("late", "lost"):
            stats[k] += int(e.get("perturbation_stats", {}).get(k, 0))
    if not seen:
        return []
    lines = ["Perturbed (sim_harness/perturbation.py; safety, coverage and counts use the true "
             "state):", ""]
    for (policy, what), st in seen.items():
        lines.append(f"- {policy}: {what} ({st['episodes']} episodes; answers late "
                     f"{st['late']}, lost {st['lost']})")
    return [*lines, ""]


def _detection_cells(e: Mapping[str, Any]) -> str:
    """Format the episode table's localisation cells (n/a without counts)."""
    if "nodes" not in e:
        return " | ".join(["n/a"] * 5)
    errors = ", ".join("-" if x is None else f"{x:.1f}" for x in e["localisation_errors_mm"])
    return (f"{e['nodes']} ({e['nodes_detectable']}) | {e['nodes_found']} | {errors or '-'} | "
            f"{e['false_positives']} | {'yes' if e['all_detectable_found'] else 'no'}")


def count_rate_map(path: str | Path, summary: Mapping[str, Any], steps,
                   metrics: Mapping[str, Any]) -> Path | None:
    """Draw a top view of the count rate [cps] where the probe axis met the tissue.

    With the target area, the true nodes (sized by activity, the detectable ones filled) and the
    found ones, and where the summary holds the node posterior (`rollout --posterior`) its
    probability of a node and, when at least 1/2, its mean and spread; None without counts.
    """
    if not steps or "counts" not in steps[0] or "nodes" not in metrics:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rate_hz = float(summary["control_rate_hz"])
    hits = np.stack([s["hit_xy"] for s in steps]) * 100
    rate = np.array([float(s["counts"][0]) for s in steps]) * rate_hz
    fig, ax = plt.subplots(figsize=(4.6, 5.0))
    poly = np.asarray(summary["polygon_xy"], float) * 100
    ax.plot(poly[:, 0], poly[:, 1], "k-", lw=1.2, label="target area")
    ok = np.all(np.isfinite(hits), axis=1)
    sc = ax.scatter(hits[ok, 0], hits[ok, 1], c=rate[ok], cmap="inferno", s=18, lw=0)
    fig.colorbar(sc, ax=ax, fraction=0.046, pad=0.02, label="count rate [cps]")
    src = summary["radiation"]["sources"]
    nodes = [i for i, k in enumerate(src["kind"]) if k == "node"]
    for j, i in enumerate(nodes):
        x, y = np.asarray(src["position_world"][i][:2]) * 100
        filled = metrics["detectable"][j]
        ax.scatter([x], [y], s=40 + 25 * src["activity_mbq"][i], marker="o",
                   facecolors="tab:cyan" if filled else "none", edgecolors="tab:cyan", lw=1.5,
                   label="true node (filled: above the limit)" if j == 0 else None)
        ax.annotate(f"{src['activity_mbq'][i]:.1f} MBq\n{100 * src['depth_m'][i]:.1f} cm",
                    (x, y), fontsize=6, color="tab:cyan", xytext=(5, 5),
                    textcoords="offset points")
    _, passes = _plan_parts(summary, np.asarray(summary["planned_hits_xy"], float) * 100)
    if len(passes):
        ax.plot(passes[:, 0], passes[:, 1], ":", color="tab:purple", lw=1.0,
                label="expert's refine passes (plan)")
    found = np.asarray(metrics["found_world"], float).reshape(-1, 3) * 100
    if len(found):
        ax.plot(found[:, 0], found[:, 1], "x", color="lime", ms=9, mew=2, label="found")
    post = summary.get("posterior")  # `rollout --posterior`: its state at the scan's end
    if post and post["p_present"] >= 0.5:
        mx, my = np.asarray(post["mean_world_m"][:2], float) * 100
        ax.add_patch(plt.Circle((mx, my), max(100 * post["spread_xy_m"], 0.2), fill=False,
                                color="magenta", lw=1.2, ls="--"))
        ax.plot([mx], [my], "+", color="magenta", ms=10, mew=2,
                label="posterior's mean (circle: its spread)")
    ax.set_aspect("equal")
    ax.set_xlabel("world x [cm]")
    ax.set_ylabel("world y [cm]")
    ax.set_title(f"{summary['policy']} episode {summary['episode']}: {metrics['nodes_found']} of "
                 f"{metrics['nodes']} nodes found, {metrics['false_positives']} false pos."
                 + (f"\nposterior: a node with p = {post['p_present']:.2f}" if post else ""),
                 fontsize=9)
    return _save_with_legend_below(fig, ax, path)


def _save_with_legend_below(fig: Any, ax: Any, path: str | Path) -> Path:
    """Put an episode map's legend below its axes (off the data) and write it atomically as PNG."""
    import matplotlib.pyplot as plt

    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2,
              frameon=False)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png", bbox_inches="tight")
    plt.close(fig)
    return Path(path)


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"not JSON: {type(v).__name__}")


def _plan_parts(summary: Mapping[str, Any], planned: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """Split the expert plan's points [T, 2] into its raster and its refine passes.

    At the summary's planned_raster_ticks (the passes join the raster's last point); the whole
    plan is the raster where the summary does not say.
    """
    n = int(summary.get("planned_raster_ticks", len(planned)))
    if n >= len(planned):
        return planned, planned[:0]
    return planned[:n], planned[max(n - 1, 0):]


def episode_picture(
    path: str | Path, summary: Mapping[str, Any], steps, covered, metrics: Mapping[str, Any]
) -> Path:
    """Draw a top view of the episode: polygon, covered area, executed and expert paths.

    What counts as covered (the footprint inside the polygon) is shaded, the footprint outside
    it in grey, the executed path drawn over the expert's; the legend below the axes, off the
    data.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from shapely.geometry import Polygon

    fig, ax = plt.subplots(figsize=(4.2, 5.0))
    poly = np.asarray(summary["polygon_xy"], float) * 100
    target = Polygon(np.asarray(summary["polygon_xy"], float))
    for part, colour, alpha in ((covered.intersection(target), "tab:green", 0.35),
                                (covered.difference(target), "0.5", 0.15)):
        for g in getattr(part, "geoms", [part]):
            if not g.is_empty and hasattr(g, "exterior"):
                xy = np.asarray(g.exterior.coords) * 100
                ax.fill(xy[:, 0], xy[:, 1], color=colour, alpha=alpha, lw=0)
    ax.fill([], [], color="tab:green", alpha=0.35, label="covered (inside the target: counts)")
    ax.fill([], [], color="0.5", alpha=0.15, label="footprint outside (not counted)")
    ax.plot(poly[:, 0], poly[:, 1], "k-", lw=1.5, label="target area")
    planned = np.asarray(summary["planned_hits_xy"], float) * 100
    raster, passes = _plan_parts(summary, planned)
    ax.plot(raster[:, 0], raster[:, 1], "--", color="tab:orange", lw=1.2, label="expert plan")
    if len(passes):
        ax.plot(passes[:, 0], passes[:, 1], ":", color="tab:purple", lw=1.4,
                label="expert's refine passes")
    if steps:
        hits = np.stack([s["hit_xy"] for s in steps]) * 100
        ax.plot(hits[:, 0], hits[:, 1], "-", color="tab:blue", lw=1.2,
                label="executed (dot: start)")
        ax.plot(hits[:1, 0], hits[:1, 1], "o", color="tab:blue", ms=4)
    ax.set_aspect("equal")
    ax.set_xlabel("world x [cm]")
    ax.set_ylabel("world y [cm]")
    ax.set_title(
        f"{summary['policy']} episode {summary['episode']}: coverage "
        f"{100 * metrics['coverage']:.0f}% (expert {100 * metrics['expert_coverage']:.0f}%)",
        fontsize=9,
    )
    return _save_with_legend_below(fig, ax, path)


def _project(K: np.ndarray, p_cam: np.ndarray) -> tuple[float, float] | None:
    if p_cam[2] <= 1e-6:
        return None
    return (
        float(K[0, 0] * p_cam[0] / p_cam[2] + K[0, 2]),
        float(K[1, 1] * p_cam[1] / p_cam[2] + K[1, 2]),
    )


# the video's marks and their colours, as its legend strip names them
TIP_RGB = (255, 255, 255)
POLICY_RGB = (255, 40, 40)
EXPERT_RGB = (255, 220, 0)
MASK_RGB = (0, 255, 120)
RATE_RGB = (80, 200, 255)
VIDEO_MARKS = (("tip", TIP_RGB), ("policy dp (N ticks)", POLICY_RGB), ("expert dp", EXPERT_RGB),
               ("target mask", MASK_RGB), ("count rate", RATE_RGB))
_LEGEND_ROW_PX = 14


def _legend_strip(width: int):
    """Draw the strip under each frame that names the marks in their colours.

    In as many rows as the width needs; its height a multiple of 16 (the codec's block size).
    """
    from PIL import Image, ImageDraw

    measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    places, x, y = [], 4, 0
    for label, colour in VIDEO_MARKS:
        w = 16 + int(measure.textlength(label))
        if x > 4 and x + w > width:
            x, y = 4, y + _LEGEND_ROW_PX
        places.append((x, y, label, colour))
        x += w
    strip = Image.new("RGB", (width, -(-(y + _LEGEND_ROW_PX + 2) // 16) * 16), (0, 0, 0))
    draw = ImageDraw.Draw(strip)
    for x, y, label, colour in places:
        draw.rectangle([x, y + 5, x + 6, y + 11], fill=colour)
        draw.text((x + 10, y + 2), label, fill=(230, 230, 230))
    return strip


def _rate_bar(draw, width: int, height: int, rate_cps: float, peak_cps: float) -> None:
    """Draw the probe's count rate as a bar along the right edge, its value above it.

    Full height is the episode's peak rate.
    """
    h = round((height - 20) * min(rate_cps / peak_cps, 1.0))
    draw.rectangle([width - 10, 16, width - 3, height - 4], outline=(120, 120, 120))
    if h > 0:
        draw.rectangle([width - 9, height - 4 - h, width - 4, height - 5], fill=RATE_RGB)
    draw.text((width - 60, 4), f"{rate_cps:.0f} cps", fill=RATE_RGB)


def episode_video(path: str | Path, steps, fps: float, scale: int = 3) -> Path | None:
    """Write an MP4 of the camera view with the mask, the tip, the motions and the count rate.

    Mask tinted, the tip, the predicted motion (red arrow, dp over N ticks) and the expert's
    (yellow), the probe's count rate as a bar on the right (with counts), with a legend strip
    under the image naming them. None when the telemetry carried no images.
    """
    if not steps or "rgb" not in steps[0]:
        return None
    import imageio.v3 as iio
    from PIL import Image, ImageDraw

    frames, legend = [], None
    peak = max([float(s["counts"][0]) * fps for s in steps if "counts" in s] + [1.0])
    for s in steps:
        rgb = s["rgb"].astype(np.float32)
        m = s["mask"].astype(bool)
        rgb[m] = 0.65 * rgb[m] + 0.35 * np.array(MASK_RGB)
        img = Image.fromarray(rgb.clip(0, 255).astype(np.uint8))
        img = img.resize((img.width * scale, img.height * scale), Image.NEAREST)
        draw = ImageDraw.Draw(img)
        K = s["K"] * np.array([[scale, 1, scale], [1, scale, scale], [1, 1, 1]])
        tip = s["tip_pose_cam"][:3]
        a = _project(K, tip)
        for delta, colour in ((s["expert_delta"], EXPERT_RGB), (s["pred_delta"], POLICY_RGB)):
            d = np.asarray(delta, float)
            b = _project(K, tip + d[:3]) if np.all(np.isfinite(d)) else None
            if a and b:
                draw.line([a, b], fill=colour, width=2)
                draw.ellipse([b[0] - 3, b[1] - 3, b[0] + 3, b[1] + 3], outline=colour, width=2)
        if a:
            draw.ellipse([a[0] - 3, a[1] - 3, a[0] + 3, a[1] + 3], fill=TIP_RGB)
        draw.text((4, 4), f"t={float(s['time_s'][0]):.1f}s", fill=(255, 255, 255))
        if "counts" in s:
            _rate_bar(draw, img.width, img.height, float(s["counts"][0]) * fps, peak)
        if legend is None:
            legend = np.asarray(_legend_strip(img.width))
        frames.append(np.concatenate([np.asarray(img), legend], axis=0))
    with atomic_path(path) as tmp:
        iio.imwrite(tmp, np.stack(frames), fps=fps, codec="libx264", extension=".mp4")
    return Path(path)
