"""Frozen dataclasses registered as JAX pytrees; fields marked `static` fix shapes or branches."""

import dataclasses

import jax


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
