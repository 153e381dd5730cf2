"""jaxplan: differentiable human-like motion planning for a dual arm-hand robot (ARoS), in JAX."""

from . import _config  # noqa: F401  (float64, the one global switch)
from .robot import DataFileError as DataFileError, Robot as Robot, load_robot as load_robot
from .scene import Scene as Scene, load_scene as load_scene


def sweep(*args, **kwargs):
    """Run a parameter sweep (see jaxplan.sweeps.sweep); imported lazily to keep `import jaxplan` light."""
    from .sweeps import sweep as run

    return run(*args, **kwargs)


def differentiable(*args, **kwargs):
    """A planned movement as a differentiable function of its parameters (see
    jaxplan.differentiate.differentiable); imported lazily."""
    from .differentiate import differentiable as make

    return make(*args, **kwargs)


__version__ = "0.1.0"
