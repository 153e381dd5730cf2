"""Frozen dataclasses registered as JAX pytrees; fields marked `static` fix shapes or branches."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as onp


def pytree_dataclass(cls):
    """Make `cls` a frozen dataclass and a pytree; `static()` fields become pytree metadata. A class
    without static fields is also registered for jax.export's serialization (by module and name), so
    that exported programs (`exported.Exported`) take and return it."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    cls = jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)
    if not meta:
        jax.export.register_pytree_node_serialization(cls, serialized_name=f"{cls.__module__}.{cls.__qualname__}",
                                                      serialize_auxdata=lambda aux: b"",
                                                      deserialize_auxdata=lambda data: ())
    return cls


def static(**kwargs):
    """A dataclass field that is part of the compiled structure (shape, count, name, flag)."""
    return dataclasses.field(metadata={"static": True}, **kwargs)


def replace(obj, **changes):
    """A copy of a frozen pytree dataclass with some fields changed."""
    return dataclasses.replace(obj, **changes)


def array_module(*values):
    """numpy where every value is concrete (host work: no device op per array), jax.numpy where one
    is traced (a posing differentiated or under jit). Take the values through xp.asarray first:
    inside a trace a concrete jax array's own operations are staged, numpy's give constants."""
    return jnp if any(isinstance(v, jax.core.Tracer) for v in values) else onp


def canonical(data):
    """The pytree with every leaf a strongly typed jax array of its dtype, so that Python scalars,
    numpy arrays and weakly typed values (e.g. `jnp.asarray(0.4)`) never cause a second trace; the
    leaves to convert go to the device in one device_put (a third of the time of a jnp.asarray per
    leaf); tracers stay as they are."""
    leaves, treedef = jax.tree_util.tree_flatten(data)
    todo = [i for i, a in enumerate(leaves) if not isinstance(a, jax.core.Tracer)
            and (not isinstance(a, jax.Array) or getattr(a, "weak_type", False))]
    for i, a in zip(todo, jax.device_put([onp.asarray(leaves[i]) for i in todo])):
        leaves[i] = a
    return jax.tree_util.tree_unflatten(treedef, leaves)
