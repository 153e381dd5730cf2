"""The persistent compilation cache: where it lives, switched off, shown and cleared, concurrent use."""

import argparse
import os
import subprocess
import sys

import numpy as onp

from jaxplan import _config
from jaxplan.cli import _cache

PROBE = """
import jax, jax.numpy as jnp
import jaxplan
from jaxplan import _config
f = jax.jit(lambda x: (jnp.sin(x) @ x.T).sum() + jnp.cos(x).sum())
print(_config.CACHE, float(f(jnp.ones((16, 16)))), jax.config.jax_enable_compilation_cache)
"""


def _env(**extra):
    drop = ("JAXPLAN_CACHE", "JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env.update(extra)
    return env


def test_where_the_cache_lives(tmp_path, monkeypatch):
    for k in ("JAXPLAN_CACHE", "JAX_COMPILATION_CACHE_DIR"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert _config.cache_root() == tmp_path / "xdg" / "jaxplan"
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jaxown"))
    assert _config.cache_root() == tmp_path / "jaxown"  # JAX's own setting is respected
    monkeypatch.setenv("JAXPLAN_CACHE", str(tmp_path / "mine"))
    assert _config.cache_root() == tmp_path / "mine"  # and ours comes first
    d = _config.cache_dir()
    assert d.parent == tmp_path / "mine" and d.name.startswith("jax-") and "-jaxlib-" in d.name
    for off in ("off", "0", "no", "False"):
        monkeypatch.setenv("JAXPLAN_CACHE", off)
        assert _config.cache_root() is None and _config.cache_dir() is None


def test_two_processes_fill_one_cache_at_once_and_a_third_reads_it(tmp_path):
    env = _env(JAXPLAN_CACHE=str(tmp_path / "c"))
    procs = [subprocess.Popen([sys.executable, "-c", PROBE], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    d = _config.cache_dir(tmp_path / "c")
    assert outs[0][0].split()[0] == str(d) and outs[0][0].split()[2] == "True"
    assert outs[0][0].split()[1] == outs[1][0].split()[1]
    assert any(p.name.endswith("-cache") for p in d.iterdir())
    again = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and again.stdout.split()[1] == outs[0][0].split()[1]
    assert "rror" not in again.stderr


def test_an_uncreatable_cache_is_a_warning_not_an_error(tmp_path):
    (tmp_path / "file").write_text("")
    out = subprocess.run([sys.executable, "-c", PROBE], env=_env(JAXPLAN_CACHE=str(tmp_path / "file" / "c")),
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.split()[0] == "None" and out.stdout.split()[2] == "False"
    assert "cannot be created" in out.stderr


def test_cache_command_shows_and_clears(tmp_path, monkeypatch, capsys):
    root = tmp_path / "c"
    monkeypatch.setenv("JAXPLAN_CACHE", str(root))
    here = _config.cache_dir()
    monkeypatch.setattr(_config, "CACHE", here)
    for d in (here, root / "jax-0.0.1-jaxlib-0.0.1"):  # this version's entries and another's
        d.mkdir(parents=True)
        (d / "x-cache").write_bytes(b"1234")
    assert _cache(argparse.Namespace(clear=False, all=False)) == 0
    out = capsys.readouterr().out
    assert str(root) in out and f"{here.name} (this jax): 1 files" in out and "jax-0.0.1-jaxlib-0.0.1: 1 files" in out
    assert _cache(argparse.Namespace(clear=True, all=False)) == 0
    assert not here.exists() and (root / "jax-0.0.1-jaxlib-0.0.1").exists()
    assert _cache(argparse.Namespace(clear=True, all=True)) == 0
    assert not list(root.glob("jax-*"))
    monkeypatch.setenv("JAXPLAN_CACHE", "off")
    assert _cache(argparse.Namespace(clear=False, all=False)) == 0
    assert "off" in capsys.readouterr().out


EVALUATE = """
import json, sys
import jax
import jax.numpy as jnp
import numpy as onp
import jaxplan
from jaxplan import nlp

def disc_fn(x, th):
    return jnp.sum((x - th[:2]) ** 2), (jnp.stack([th[2] - jnp.sum(x ** 2)]),)

CLOSED = 3.0
def make_closure():
    return lambda x, th: (jnp.sum((x - CLOSED) ** 2), (jnp.stack([th[2] - jnp.sum(x ** 2)]),))

def callback_fn(x, th):
    r = jax.pure_callback(lambda v: onp.asarray(th_host - onp.sum(v ** 2)), jax.ShapeDtypeStruct((1,), jnp.float64), x)
    return jnp.sum((x - th[:2]) ** 2), (r,)

th_host = onp.array([1.5])
fn = {"module": disc_fn, "closure": make_closure(), "callback": callback_fn}[sys.argv[1]]
p = nlp.program(2, [nlp.Group((0, 1), fn, ("disc",))], jnp.array([2.0, 1.0, 1.5]), -5 * jnp.ones(2), 5 * jnp.ones(2))
x, lam = onp.array([0.3, -0.4]), onp.array([0.7])
f, g = nlp.values(p, x)
out = {"f": float(f), "g": onp.asarray(g).tolist()}
if sys.argv[1] != "callback":  # a callback has no derivative
    _, grad, _, J = nlp.first(p, x)
    H = nlp.hessian(p, x, lam)
    out.update(grad=onp.asarray(grad).tolist(), J=onp.asarray(J).tolist(), H=onp.asarray(H).tolist())
print(json.dumps({"traces": dict(nlp.TRACES), "layouts": dict(nlp.LAYOUT_TRACES), "m": p.layout.m, **out}))
"""


def _evaluate(tmp_path, kind, **env):
    import json

    env = {"JAXPLAN_CACHE": str(tmp_path / "c"), **env}
    out = subprocess.run([sys.executable, "-c", EVALUATE, kind], env=_env(**env), capture_output=True, text=True,
                         timeout=300, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_evaluators_are_kept_across_processes_and_equal_the_traced_ones(tmp_path):
    """A new process loads the exported evaluators (no trace) and gets what tracing gave; an entry
    that cannot be read is exported again; a closure's structure has no stable name (traced, no entry).
    Likewise the program's layout (its row counts: `exported.kept_value`): read, not evaluated, by a
    new process; evaluated again where its entry is damaged, and every time for a closure."""
    first = _evaluate(tmp_path, "module")
    entries = sorted((tmp_path / "c").glob("jax-*/exported/*.bin"))
    assert [e.name.split("-")[0] for e in entries] == ["first", "hessian", "values"]
    assert first["traces"] == {"values": 1, "first": 1, "hessian": 1}
    assert first["layouts"] == {"disc_fn": 1} and first["m"] == 1
    layout_entries = list((tmp_path / "c").glob("jax-*/values/layout-*.json"))
    assert len(layout_entries) == 1
    second = _evaluate(tmp_path, "module")
    assert second["traces"] == {} and second["layouts"] == {}  # loaded, not traced
    same = lambda r: {k: v for k, v in r.items() if k not in ("traces", "layouts")}  # noqa: E731
    assert same(second) == same(first)
    assert abs(first["f"] - ((0.3 - 2.0) ** 2 + (-0.4 - 1.0) ** 2)) <= 1e-12
    assert abs(first["H"][0][0] - 0.6) <= 1e-12 and abs(first["H"][1][1] - 0.6) <= 1e-12 and first["H"][0][1] == 0.0
    entries[0].write_bytes(b"not an export")  # a damaged entry: exported again, never an error
    layout_entries[0].write_text("{not json")
    third = _evaluate(tmp_path, "module")
    assert third["traces"] == {"first": 1} and third["J"] == first["J"]
    assert third["layouts"] == {"disc_fn": 1} and third["m"] == 1  # evaluated again, and written again
    assert _evaluate(tmp_path, "module")["layouts"] == {}
    closure = _evaluate(tmp_path, "closure")
    assert closure["traces"] == {"values": 1, "first": 1, "hessian": 1} and closure["layouts"] == {"<lambda>": 1}
    assert _evaluate(tmp_path, "closure")["layouts"] == {"<lambda>": 1}
    assert len(list((tmp_path / "c").glob("jax-*/values/layout-*.json"))) == 1
    assert len(list((tmp_path / "c").glob("jax-*/exported/*.bin"))) == 3
    callback = _evaluate(tmp_path, "callback")  # a host callback cannot be exported: traced, no entry
    # traced once: the export that fails and jax.jit after it share the jitted function's trace
    assert callback["traces"] == {"values": 1} and callback["g"] == first["g"] and callback["f"] == first["f"]
    assert len(list((tmp_path / "c").glob("jax-*/exported/*.bin"))) == 3
    off = _evaluate(tmp_path, "module", JAXPLAN_CACHE="off")
    assert off["traces"] == {"values": 1, "first": 1, "hessian": 1} and off["H"] == first["H"]


IPM_BATCH = """
import json
import jax.numpy as jnp
import jaxplan
from jaxplan import ipm, nlp

def discs_fn(x, c):
    return (x[0] - 5.0) ** 2 + x[1] ** 2, (jnp.sum((x - c[0]) ** 2) - 1.0, jnp.sum((x - c[1]) ** 2) - 1.0)

cfg = ipm.IpmConfig(mu_init=1e-3, bound_push=1e-6, bound_frac=1e-6)
programs = [nlp.program(2, [nlp.Group((0, 1), discs_fn, ("a", "b"))], jnp.asarray(c), -10 * jnp.ones(2),
                        10 * jnp.ones(2)) for c in ([[1.0, 0.0], [1.2, 0.1]], [[4.0, 0.0], [4.5, -0.2]])]
starts = [ipm.make_start(p, jnp.asarray(x), cfg) for p, x in zip(programs, ([1.1, 0.05], [3.0, 1.0]))]
sols = ipm.solve_lanes(programs, starts, cfg)
one = ipm.solve_lanes(programs, starts, cfg, 40, 1)  # lanes one after another: one whole-solve call
print(json.dumps({"traces": dict(nlp.TRACES), "x": sols.x.tolist(), "status": sols.status.tolist(),
                  "x1": one.x.tolist(), "status1": one.status.tolist()}))
"""


def _run_json(script, tmp_path):
    """The last line of `script`'s output (JSON), run in a new process with the cache at tmp_path/c."""
    import json

    out = subprocess.run([sys.executable, "-c", script], env=_env(JAXPLAN_CACHE=str(tmp_path / "c")),
                         capture_output=True, text=True, timeout=300, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _exported_names(tmp_path) -> set:
    return {e.name.rsplit("-", 1)[0] for e in (tmp_path / "c").glob("jax-*/exported/*.bin")}


def test_the_batched_ipm_is_kept_across_processes(tmp_path):
    """ipm.solve_lanes's compiled steps (init, advance, finish; the whole solve of lanes one after
    another) are exported once and loaded by a new process, which then traces nothing and solves the
    lanes to the same points."""
    first = _run_json(IPM_BATCH, tmp_path)
    names = _exported_names(tmp_path)
    assert {"ipm-init", "ipm-advance", "ipm-finish", "ipm-solve"} <= names
    assert first["traces"] and first["status"] == first["status1"] == [0, 0]
    assert onp.allclose(first["x1"], first["x"], atol=1e-9)
    second = _run_json(IPM_BATCH, tmp_path)
    assert second["traces"] == {} and second["x"] == first["x"] and second["status"] == [0, 0]
    assert second["x1"] == first["x1"]


LDP_BATCH = """
import json
import jax.numpy as jnp
import numpy as onp
import jaxplan
from jaxplan import least_distance, nlp

def circle_fn(x, xb):
    return jnp.sum((x - xb) ** 2), (jnp.atleast_1d(jnp.dot(x, x) - 1.0),)

xbars = onp.array([[0.5, 0.2], [0.1, -0.3]])
programs = [nlp.program(2, [nlp.Group((0, 1), circle_fn, ("c",))], jnp.asarray(xb), -3 * jnp.ones(2), 3 * jnp.ones(2),
                        distance=(onp.ones(2), xb)) for xb in xbars]
st = least_distance.program_steps_lanes(nlp.host_stack(programs), xbars, onp.ones((2, 1)))
print(json.dumps({"traces": dict(nlp.TRACES), "x": st.x.tolist(), "steps": st.steps.tolist()}))
"""


def test_the_least_distance_steps_are_kept_across_processes(tmp_path):
    """least_distance.program_steps_lanes's compiled loop is exported once and loaded by a new
    process, which traces nothing and ends the lanes at the same points (x̄/‖x̄‖)."""
    first = _run_json(LDP_BATCH, tmp_path)
    names = _exported_names(tmp_path)
    assert "least-distance" in names and first["traces"] == {"first": 1}
    xb = onp.array([[0.5, 0.2], [0.1, -0.3]])
    assert onp.allclose(first["x"], xb / onp.linalg.norm(xb, axis=1, keepdims=True), atol=1e-6)
    second = _run_json(LDP_BATCH, tmp_path)
    assert second["traces"] == {} and second["x"] == first["x"] and second["steps"] == first["steps"]


BUDGET = """
import jaxplan
from jaxplan._config import compiled_programs
from jaxplan.tasks import plan_task

plan = plan_task("task1", movements=1)
print(compiled_programs(), plan.verification["passed"])
"""


def test_a_plan_stays_within_its_compilation_budget():
    """A new process planning and verifying Task 1's first movement makes 86 programs ready
    (compiled or loaded from the cache: 104 before the kinematics' host calls were jitted); the budget
    of 95 fails when the host path grows eager kernels again (each is a program)."""
    out = subprocess.run([sys.executable, "-c", BUDGET], env=dict(os.environ), capture_output=True, text=True,
                         timeout=600, check=True)
    count, passed = out.stdout.split()[-2:]
    assert passed == "True" and int(count) <= 95, count


def test_xla_cpu_flags_are_added_unless_named(monkeypatch):
    if _config._jaxlib_release() in _config.XLA_CPU_FLAGS_JAXLIB:  # set at import (named, maybe by the user)
        names = {tok.split("=")[0] for tok in os.environ["XLA_FLAGS"].split()}
        assert all(f.split("=")[0] in names for f in _config.XLA_CPU_FLAGS)
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    assert _config._set_xla_flags() == " ".join(_config.XLA_CPU_FLAGS)
    for kept in ("--xla_cpu_use_fusion_emitters=true --xla_force_host_platform_device_count=2",
                 "/path/to/a/flagfile"):
        monkeypatch.setenv("XLA_FLAGS", kept)
        assert _config._set_xla_flags() == kept
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/xla_cpu_use_fusion_emitters")  # a name inside a value
    assert _config._set_xla_flags().split()[1:] == list(_config.XLA_CPU_FLAGS)


def test_a_calls_host_leaves_travel_packed_by_dtype_and_device_arrays_as_they_are():
    """`exported.Packing`: the host leaves of each dtype in one buffer, a jax.Array apart (on the CPU
    packed too), and the leaves back exactly (shape, dtype, values); an Exported call equals
    jax.jit's on such arguments, with a leaf on the host or on the device."""
    import jax
    import jax.numpy as jnp
    import numpy as onp

    from jaxplan.exported import Exported, Packing

    tree = {"a": onp.arange(6.0).reshape(2, 3), "m": onp.array([True, False]), "k": onp.int64(3),
            "s": onp.float64(0.5), "d": jnp.arange(4.0), "i": onp.arange(3, dtype=onp.int32), "e": onp.zeros((0, 2))}
    leaves = jax.tree_util.tree_leaves(tree)
    packing = Packing(leaves)
    buffers, kept = packing.pack(leaves)
    assert sorted(b.dtype.str for b in buffers) == sorted({"<f8", "|b1", "<i8", "<i4"}) and len(kept) == 1
    assert all(b.ndim == 1 for b in buffers) and sum(b.size for b in buffers) == 6 + 2 + 1 + 1 + 3
    for a, b in zip(leaves, packing.unpack(buffers, kept)):
        assert b.shape == onp.shape(a) and b.dtype == a.dtype and onp.array_equal(onp.asarray(b), onp.asarray(a))
    cpu = Packing(leaves, cpu=True)  # on the CPU a concrete jax array is packed too (host memory)
    buffers, kept = cpu.pack(leaves)
    assert not kept and sum(b.size for b in buffers) == 6 + 2 + 1 + 1 + 3 + 4
    for a, b in zip(leaves, cpu.unpack(buffers, kept)):
        assert b.shape == onp.shape(a) and b.dtype == a.dtype and onp.array_equal(onp.asarray(b), onp.asarray(a))

    def fn(t):
        return {"y": t["a"] * t["s"] + t["k"], "z": jnp.where(t["m"], t["d"][:2], -1.0),
                "n": t["i"].sum() + t["e"].size}

    f = Exported("packing-test", fn)
    want = jax.jit(fn)(tree)
    for t in (tree, {**tree, "d": onp.arange(4.0)}):  # the leaf on the device, then on the host
        got = f(t)
        assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
        for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
            assert a.dtype == b.dtype and onp.array_equal(onp.asarray(a), onp.asarray(b))
