"""Fuzzing the data files: a mutated robot or scene file either loads as valid data or raises
DataFileError naming the file (and, for a field's value, the field); never another exception, and
never data that breaks the loaders' own rules."""

import math
import re

import numpy as onp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxplan
from jaxplan.robot import ROBOT_DIR
from jaxplan.scene import MOVEMENT_STAGES, PARAM_RANGES, SCENE_DIR

TEXTS = {"robot": (ROBOT_DIR / "aros" / "robot.toml").read_text(),
         "scene": (SCENE_DIR / "task2.toml").read_text()}
ASSIGN = re.compile(r"^(\s*[A-Za-z_][\w]*\s*=\s*)(.+)$")

LITERALS = st.one_of(
    st.sampled_from(["true", "false", "nan", "inf", "-inf", "1e300", "-1e300", "0", "-1", '""', '"x"',
                     "[]", "[true, 1.0, 2.0]", "[1.0, 2.0]", "[[1.0]]", "{}", "[nan, 0.0, 0.0]",
                     "[1e9, 0.0, 0.0]", '["a", "b", "c"]', "0.5", "3", "[0.0, 0.0, 0.0]"]),
    st.floats(allow_nan=False, allow_infinity=False, width=64).map(repr),
    st.integers(-10**12, 10**12).map(str),
)


@st.composite
def mutated(draw, kind):
    """The file's text with one to three mutations: a value replaced by a literal, a line deleted,
    an unknown key added, a line duplicated, the text cut short, or bytes that are not UTF-8."""
    lines = TEXTS[kind].splitlines()
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["value", "value", "value", "delete", "unknown", "duplicate", "cut"]))
        idx = [j for j, line in enumerate(lines) if ASSIGN.match(line)]
        if not idx:
            break
        i = draw(st.integers(0, len(lines) - 1))
        if op == "value":
            j = idx[draw(st.integers(0, len(idx) - 1))]
            lines[j] = ASSIGN.match(lines[j]).group(1) + draw(LITERALS)
        elif op == "delete":
            del lines[i]
        elif op == "unknown":
            lines.insert(i, f"zz_{draw(st.integers(0, 99))} = 1.0")
        elif op == "duplicate":
            lines.insert(i, lines[i])
        elif op == "cut":
            lines = lines[:i]
    data = ("\n".join(lines) + "\n").encode()
    if draw(st.integers(0, 9)) == 0:
        k = draw(st.integers(0, len(data)))
        data = data[:k] + b"\xff\xfe" + data[k:]
    return data


def _check_robot(r):
    for leaf in (r.dh, r.T_world_base, r.q_min, r.q_max, r.q_home, r.torso_center, r.torso_size):
        assert onp.all(onp.isfinite(onp.asarray(leaf)))
    assert onp.all(onp.asarray(r.q_min) < onp.asarray(r.q_max))
    assert onp.all((onp.asarray(r.q_home) >= onp.asarray(r.q_min)) & (onp.asarray(r.q_home) <= onp.asarray(r.q_max)))
    for T in onp.asarray(r.T_world_base):
        assert abs(onp.linalg.det(T[:3, :3]) - 1.0) < 1e-3
    assert list(r.point_frames) == sorted(set(r.point_frames))
    assert set(onp.asarray(r.hand.j_k).tolist()) <= {-1.0, 1.0}
    from jaxplan.kinematics import posture_points

    for pts in posture_points(r, r.q_home):
        assert onp.all(onp.isfinite(onp.asarray(pts.hand)))


def _check_scene(s):
    assert s.objects and s.movements
    for b in s.objects:
        assert onp.all(b.size > 0) and onp.all(onp.isfinite(b.position)) and onp.all(onp.abs(b.position) <= 1e5)
    kinds = [m.name for m in s.movements]
    assert kinds == list(MOVEMENT_STAGES)[:len(kinds)]
    for m in s.movements:
        opt, req = MOVEMENT_STAGES[m.name]
        assert set(req) <= set(m.finals) <= set(opt + req)
        for k, v in m.params.items():
            lo, hi = PARAM_RANGES[k]
            assert lo <= v <= hi and math.isfinite(v), (k, v)
    for h in s.hands:
        for o in h.offsets.values():
            assert abs(onp.linalg.norm(o.direction) - 1.0) < 1e-3


def _load(kind, data, tmp_path_factory):
    path = tmp_path_factory.mktemp("fuzz") / f"{kind}.toml"
    path.write_bytes(data)
    try:
        loaded = (jaxplan.load_robot if kind == "robot" else jaxplan.load_scene)(path)
    except jaxplan.DataFileError as err:
        assert str(err).startswith(f"{path}: "), err  # names the file
        return None
    (_check_robot if kind == "robot" else _check_scene)(loaded)
    return loaded


FUZZ = settings(max_examples=120, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@FUZZ
@given(data=mutated("robot"))
def test_mutated_robot_files(data, tmp_path_factory):
    _load("robot", data, tmp_path_factory)


@FUZZ
@given(data=mutated("scene"))
def test_mutated_scene_files(data, tmp_path_factory):
    _load("scene", data, tmp_path_factory)
