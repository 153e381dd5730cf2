"""The persistent compilation cache: where it lives, switched off, shown and cleared, concurrent use."""

import argparse
import os
import subprocess
import sys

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
