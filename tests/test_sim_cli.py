"""`gammapilot scene show`: writes the RGB / depth / mask picture; bad input is one clear line."""

import json

import numpy as np
import trimesh
from PIL import Image

import gammapilot


def test_scene_show_writes_a_three_panel_picture(tmp_path, capsys):
    out = tmp_path / "scene.png"
    rc = gammapilot.main(
        [
            "scene",
            "show",
            "--scene",
            "2",
            "--out",
            str(out),
            "--cache-dir",
            str(tmp_path / "scenes"),
        ]
    )
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["probe_placed"] and abs(summary["standoff_cm"] - 3.0) < 0.05
    assert summary["mask_px"] > 20 and summary["tissue_px"] > 0.3 * 128 * 128
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape[1] > 2.5 * img.shape[0]  # RGB | depth | mask side by side
    assert img.std() > 20


def test_scene_show_takes_a_user_mesh(tmp_path, capsys):
    mesh = trimesh.creation.box(extents=(150.0, 150.0, 20.0))  # millimetres
    path = tmp_path / "box.ply"
    mesh.export(path)
    out = tmp_path / "mesh.png"
    rc = gammapilot.main(
        [
            "scene",
            "show",
            "--mesh",
            str(path),
            "--scale",
            "0.001",
            "--out",
            str(out),
            "--cache-dir",
            str(tmp_path / "scenes"),
        ]
    )
    assert rc == 0 and out.exists()
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["faces"] == 12


def test_scene_show_bad_mesh_fails_with_one_line(tmp_path, capsys):
    rc = gammapilot.main(
        [
            "scene",
            "show",
            "--mesh",
            str(tmp_path / "nope.obj"),
            "--out",
            str(tmp_path / "x.png"),
            "--cache-dir",
            str(tmp_path),
        ]
    )
    assert rc == 1
    err = capsys.readouterr().err.strip()
    assert "mesh file not found" in err and len(err.splitlines()) == 1
    assert (
        gammapilot.main(
            [
                "scene",
                "show",
                "--scene",
                "9",
                "--out",
                str(tmp_path / "y.png"),
                "--cache-dir",
                str(tmp_path),
            ]
        )
        == 1
    )
