import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

import jaxplan  # noqa: E402  (enables float64)


@pytest.fixture(scope="session")
def robot():
    return jaxplan.load_robot("aros")


@pytest.fixture(scope="session")
def task2():
    return jaxplan.load_scene("task2")


@pytest.fixture(scope="session")
def task1():
    return jaxplan.load_scene("task1")
