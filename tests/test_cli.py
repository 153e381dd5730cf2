import json

import numpy as onp
import trimesh

from jaxplan.cli import main


def test_fk_json_home(capsys):
    assert main(["fk", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"right", "left"}
    for side in out.values():
        assert set(side) == {"shoulder", "elbow", "wrist", "hand", "axes"}
        assert set(side["axes"]) == {"x", "y", "z"} and all(len(v) == 3 for v in side["axes"].values())
    assert abs(out["right"]["hand"][0] - (-221.9)) < 0.1


def test_fk_given_posture(capsys, robot):
    q = onp.asarray(robot.q_home).copy()
    q[0] += 0.3
    assert main(["fk", "--json", *map(str, q)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert abs(out["left"]["hand"][1] - (-396.4)) < 0.1  # left arm unchanged
    assert abs(out["right"]["hand"][0] - (-221.9)) > 100.0  # joint 1 swings about world y
    assert main(["fk", "1", "2"]) == 2
    assert "22" in capsys.readouterr().err


def test_fk_text(capsys):
    assert main(["fk"]) == 0
    text = capsys.readouterr().out
    assert "right arm" in text and "left arm" in text and "z_H" in text


def test_scene_export(tmp_path, capsys):
    out = tmp_path / "t2.glb"
    assert main(["scene", "task2", "--out", str(out)]) == 0
    loaded = trimesh.load(out)
    names = " ".join(loaded.geometry)
    assert "MagentaColumn" in names and "Table" in names and "sphere_1_14" in names
    assert main(["scene", "nowhere", "--out", str(out)]) == 2


def test_metrics_of_a_directory_without_a_plan(tmp_path, capsys):
    assert main(["metrics", str(tmp_path)]) == 2
    assert "no results.json" in capsys.readouterr().err
