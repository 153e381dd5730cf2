import re
from pathlib import Path

import numpy as onp

import pytest

import jaxplan
from jaxplan.robot import ROBOT_DIR
from jaxplan.scene import SCENE_DIR

ROBOT_TEXT = (ROBOT_DIR / "aros" / "robot.toml").read_text()
SCENE_TEXT = (SCENE_DIR / "task2.toml").read_text()


def write(tmp_path, text, name="x.toml"):
    p = Path(tmp_path) / name
    p.write_text(text)
    return p


def test_load_by_name_dir_and_path(tmp_path):
    a = jaxplan.load_robot("aros")
    b = jaxplan.load_robot(ROBOT_DIR / "aros")
    c = jaxplan.load_robot(write(tmp_path, ROBOT_TEXT))
    assert a.name == b.name == c.name == "aros" and a.q_home.shape == (22,)
    s = jaxplan.load_scene(SCENE_DIR / "task2.toml")
    assert s.object_names[0] == "BlueColumn" and s.hands[0].grip == "precision"


ROBOT_CASES = [
    # (substitution on the text, field named in the error)
    (("dh_d = [340.0,", "dh_d = [340.0, 1.0,"), "arm.dh_d"),
    (("D3 = 9.5", "D3 = nan"), "hand.D3"),
    (("A2 = 70.0", "A2 = inf"), "hand.A2"),
    (("A1 = 50.0", 'A1 = "fifty"'), "hand.A1"),
    (("Aw = 25.0\n", ""), "hand.Aw"),
    (("center = [0.0, 0.0, 1203.0]", "center = [0.0, 0.0]"), "torso.center"),
    (("q_home = [-2.399828", "q_home = [-3.399828"), "right.q_home"),
    (("size = [156.0, 506.0, 750.0]", "size = [156.0, -506.0, 750.0]"), "torso.size"),
    (("T_world_base = [[-1.0, 0.0, 0.0, -0.002]", "T_world_base = [[-2.0, 0.0, 0.0, -0.002]"),
     "right.T_world_base"),
    # a reflection (det -1) is orthonormal but not a rotation
    (("T_world_base = [[-1.0, 0.0, 0.0, -0.002]", "T_world_base = [[1.0, 0.0, 0.0, -0.002]"),
     "right.T_world_base"),
    (("elbow_frame = 3", "elbow_frame = 1"), "arm.elbow_frame"),
    (("j_k = [-1.0, -1.0, 1.0]", "j_k = [-1.0, 0.5, 1.0]"), "hand.j_k"),
    (("r_k = [-1.0, 1.0, 0.0]", "r_k = [-1.0, 2.0, 0.0]"), "hand.r_k"),
    (("dh_a = [0.0, 0.0,", "dh_a = [true, 0.0,"), "arm.dh_a"),
    (("dh_d = [340.0,", "dh_d = [3.4e9,"), "arm.dh_d"),
    (("Aw = 25.0", "Aw = 25.0\nAww = 3.0"), "hand.Aww"),
    (("[torso]", "[torsoo]\nx = 1\n[torso]"), "torsoo"),
]


@pytest.mark.parametrize("sub,field", ROBOT_CASES)
def test_robot_errors_name_the_field(tmp_path, sub, field):
    text = ROBOT_TEXT.replace(*sub, 1)
    assert text != ROBOT_TEXT
    path = write(tmp_path, text)
    with pytest.raises(jaxplan.DataFileError) as err:
        jaxplan.load_robot(path)
    msg = str(err.value)
    assert str(path) in msg and re.search(rf"'{re.escape(field)}'", msg), msg


SCENE_CASES = [
    (("size = [90.0, 90.0, 340.0]", "size = [90.0, 0.0, 340.0]"), "objects[0].size"),
    (("position = [-730.0, -700.0, 957.0]", "position = [-730.0, nan, 957.0]"), "objects[0].position"),
    (('name = "RedColumn"', 'name = "BlueColumn"'), "objects[2].name"),
    (('grasp_target = "MagentaColumn_targetRight"', 'grasp_target = "Nowhere"'), "hands.right.grasp_target"),
    (('object = "GreenColumn"\ngrip = "full"', 'object = "Teapot"\ngrip = "full"'), "hands.left.object"),
    (('grip = "full"', 'grip = "hug"'), "hands.left.grip"),
    (("direction = [1.0, 0.0, 0.0], distance = 165.0", "direction = [2.0, 0.0, 0.0], distance = 165.0"),
     "hands.right.pre_place.direction"),
    (("distance = 210.0", "distance = -210.0"), "hands.right.approach.distance"),
    (("rpy = [-2.6270, -1.1212, -2.7557]", "rpy = [-2.6270, -1.1212]"), "targets[0].rpy"),
    (('object = "GreenColumn"\ngrip = "full"', 'object = "MagentaColumn"\ngrip = "full"'), "hands.left.object"),
    (("size = [90.0, 90.0, 340.0]", "size = [90.0, true, 340.0]"), "objects[0].size"),
    (("size = [90.0, 90.0, 340.0]", "size = [90.0, 90.0, 1e12]"), "objects[0].size"),
    (("size = [90.0, 90.0, 340.0]", "size = [90.0, 90.0, 340.0]\ncollision = \"inscribed\""),
     "objects[0].collision"),
    (('name = "reach-to-grasp"', 'name = "go-home"'), "movements[0].name"),
    (('finals = ["pre_grasp", "grasp"]', 'finals = ["grasp", "pre_grasp"]'), "movements[0].finals"),
    (('finals = ["pre_grasp", "grasp"]', 'finals = ["grasp"]'), "movements[0].finals"),
    (("t_b = 0.5", "t_b = 1.5"), "movements[0].t_b"),
    (("N_t = 20", "N_t = 20000"), "movements[0].N_t"),
]


@pytest.mark.parametrize("sub,field", SCENE_CASES)
def test_scene_errors_name_the_field(tmp_path, sub, field):
    text = SCENE_TEXT.replace(*sub, 1)
    assert text != SCENE_TEXT
    path = write(tmp_path, text)
    with pytest.raises(jaxplan.DataFileError) as err:
        jaxplan.load_scene(path)
    msg = str(err.value)
    assert str(path) in msg and re.search(rf"'{re.escape(field)}'", msg), msg


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(jaxplan.DataFileError, match="no such file"):
        jaxplan.load_scene(tmp_path / "none.toml")
    with pytest.raises(jaxplan.DataFileError, match="not valid TOML"):
        jaxplan.load_robot(write(tmp_path, "name = ["))
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(SCENE_TEXT.replace("Swap", "Caf\xe9 swap").encode("latin-1"))
    with pytest.raises(jaxplan.DataFileError, match=f"{bad}: not UTF-8"):
        jaxplan.load_scene(bad)
    with pytest.raises(jaxplan.DataFileError, match="is a directory"):
        jaxplan.load_scene(tmp_path)


def test_unknown_key_names_the_nearest_known_one(tmp_path):
    path = write(tmp_path, SCENE_TEXT.replace("arm_arm = true", "arm_arms = true"))
    with pytest.raises(jaxplan.DataFileError, match="unknown field 'arm_arms'; did you mean 'arm_arm'"):
        jaxplan.load_scene(path)


def test_a_scene_without_movements_is_refused(tmp_path):
    text = SCENE_TEXT[:SCENE_TEXT.index("[[movements]]")]
    with pytest.raises(jaxplan.DataFileError, match="'movements'"):
        jaxplan.load_scene(write(tmp_path, text))


def test_task1_columns_reachable_by_own_arm_only(task1, robot):
    from jaxplan.kinematics import posture_points

    reach = 390.0 + 374.0 + 280.0
    shoulders = [onp.asarray(p.shoulder) for p in posture_points(robot, robot.q_home)]
    for side, hand in enumerate(task1.hands):
        tgt = task1.targets[hand.grasp_target].position
        assert onp.linalg.norm(tgt - shoulders[side]) < reach - 200
        assert onp.linalg.norm(tgt - shoulders[1 - side]) > reach

