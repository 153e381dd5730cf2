import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
# One JAX compilation cache for the session, shared with the notebook kernels the tests start (they
# inherit the environment): a kernel planning what a test already planned loads the compiled code.
# Set before jax is imported; a fresh directory per session keeps test times representative. The
# process that makes it (pytest's, whose xdist workers inherit it) removes it when it exits.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="jaxplan-test-jax-cache-")
    atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.3")

import jaxplan  # noqa: E402  (enables float64)


def pytest_collection_modifyitems(items):
    """Notebooks last: their kernels then find the tasks' compiled code in the cache."""
    items.sort(key=lambda item: "test_notebooks" in item.nodeid)


@pytest.fixture(scope="session")
def robot():
    return jaxplan.load_robot("aros")


@pytest.fixture(scope="session")
def task2():
    return jaxplan.load_scene("task2")


@pytest.fixture(scope="session")
def task1():
    return jaxplan.load_scene("task1")
