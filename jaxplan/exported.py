"""Compiled functions kept across processes: a jax.export of each argument structure in the cache.

`Exported(name, fn)` is called like `jax.jit(fn)`. The first call with a new argument structure and
shapes serializes `jax.export` of fn into the persistent cache's directory (`_config.CACHE`,
`exported/NAME-DIGEST.bin`, written atomically); a later process loads that entry instead of tracing
and lowering fn again (XLA's compilation of it comes from the persistent compilation cache). The
digest covers the name, a `key` (what else fn depends on, e.g. a static configuration), the
platform, the argument structure (pytree definition with its static fields; functions in static
fields by module and name), the leaf shapes and dtypes, jaxplan's sources and the jax versions.
Arguments are pytrees of arrays (every leaf is passed as an array: the host leaves of each dtype
packed into one buffer, `Packing`, device arrays as they are); outputs are arrays, tuples,
lists, dicts or pytree dataclasses without static fields (registered for serialization by
`_pytree`). Without a cache, with a function in the arguments' static fields that has no
module-level name, or when fn cannot be exported (a host callback), fn is traced by jax.jit as
usual; an entry that cannot be read is exported again: never an error.
"""

import dataclasses
import functools
import hashlib
import json
import os
import re
import sys
from pathlib import Path

import jax
import numpy as onp


def _source_digest() -> str:
    """sha256 of jaxplan's sources and the jax/jaxlib versions: what an exported program depends on."""
    import jaxlib

    h = hashlib.sha256(f"{jax.__version__} {jaxlib.__version__}".encode())
    for path in sorted(Path(__file__).parent.glob("*.py")):
        h.update(path.name.encode() + path.read_bytes())
    return h.hexdigest()


SOURCES = _source_digest()


def shape_key(tree):
    """What fixes the compiled shape of a pytree (hashable): its structure, static fields, leaf shapes and dtypes."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple((x.shape, x.dtype.str) if hasattr(x, "dtype") else (onp.shape(x), onp.asarray(x).dtype.str)
                          for x in leaves)


def _functions(obj):
    """The functions inside a static field's value (tuples, lists, dicts and dataclasses descended)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            yield from _functions(getattr(obj, f.name))
    elif isinstance(obj, (tuple, list)):
        for v in obj:
            yield from _functions(v)
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from _functions(v)
    elif callable(obj) and not isinstance(obj, type):
        yield obj


def _static_functions(treedef):
    data = treedef.node_data()
    if data is not None:
        yield from _functions(data[1])
    for child in treedef.children():
        yield from _static_functions(child)


def function_name(f) -> str | None:
    """"module.qualname" of a module-level function (the same in every process), else None."""
    name = getattr(f, "__qualname__", "<")
    if "<" in name or getattr(sys.modules.get(getattr(f, "__module__", None)), name, None) is not f:
        return None
    return f"{f.__module__}.{name}"


def stable_structure(args) -> str | None:
    """A description of what fixes fn's compiled program for these arguments that is the same in
    every process (the pytree structure with its static fields, functions in them by module and
    name, leaf shapes and dtypes), or None when there is none: a function that is not a module-level
    one, or an object known only by its address."""
    treedef, shapes = shape_key(args)
    names = [function_name(f) for f in _static_functions(treedef)]
    if None in names:
        return None
    text = re.sub(r"<function (\w+) at 0x[0-9a-f]+>", r"\1", str(treedef))
    if " at 0x" in text:
        return None
    return "|".join([text, *names, repr(shapes)])


def kept_value(name: str, key: str | None, compute):
    """compute() (a JSON value) kept in the cache's `values/` folder (`values/NAME-DIGEST.json`,
    written atomically; the digest covers name, key, jaxplan's sources and the jax versions, as an
    export's): a later process reads it instead of computing it again. key None (nothing stable to
    name it by) or no cache: computed; an entry that cannot be read: computed and written again."""
    from ._config import CACHE

    if key is None or CACHE is None:
        return compute()
    digest = hashlib.sha256(f"{name}|{key}|{SOURCES}".encode()).hexdigest()[:32]
    path = Path(CACHE) / "values" / f"{name}-{digest}.json"
    try:
        return json.loads(path.read_text())
    except Exception:  # absent or unreadable
        pass
    value = compute()
    _write_entry(path, json.dumps(value).encode())
    return value


def _write_entry(path: Path, data: bytes):
    """A cache entry written atomically (a concurrent reader sees the whole entry or none); a cache
    that cannot be written is no error."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError:
        pass


class Exported:
    """fn compiled per argument structure and shapes, kept across processes (module docstring)."""

    def __init__(self, name: str, fn, key: str = ""):
        self.name, self.fn, self.key = name, fn, key
        self._calls: dict = {}

    def _cache_size(self) -> int:
        """Programs made ready in this process (traced or loaded)."""
        return len(self._calls)

    def __call__(self, *args):
        # every leaf an array (Python scalars typed as numpy types them), as an export takes them
        leaves, treedef = jax.tree_util.tree_flatten(args)
        leaves = [a if hasattr(a, "dtype") else onp.asarray(a) for a in leaves]
        cpu = _on_cpu()
        key = (treedef, tuple((a.shape, a.dtype.str, _packed(a, cpu)) for a in leaves))
        call = self._calls.get(key)
        if call is None:
            call = self._calls[key] = self._make(treedef, leaves, cpu)
        return call(leaves)

    def _make(self, treedef, leaves, cpu: bool):
        """call(leaves) for this argument structure: a loaded or new export of fn on the packed
        leaves (`Packing`; cpu: the CPU rule of `_packed`), else fn traced by jax.jit on them."""
        from ._config import CACHE

        packing = Packing(leaves, cpu)

        def packed(buffers, kept):
            return self.fn(*jax.tree_util.tree_unflatten(treedef, packing.unpack(buffers, kept)))

        flat = jax.jit(packed)
        args = jax.tree_util.tree_unflatten(treedef, leaves)
        stable = stable_structure(args) if CACHE is not None else None
        if stable is not None:
            platform = jax.default_backend()  # an export runs on the platform it was made for
            digest = hashlib.sha256(f"{self.name}|{self.key}|{platform}|{SOURCES}|{stable}|{packing.host}"
                                    .encode()).hexdigest()[:32]
            path = Path(CACHE) / "exported" / f"{self.name}-{digest}.bin"
            try:
                flat = jax.jit(jax.export.deserialize(bytearray(path.read_bytes())).call)
            except Exception:  # absent or unreadable: export it (again)
                try:
                    exported = jax.export.export(flat)(*packing.pack(leaves))
                    blob = exported.serialize()
                except Exception:  # not serializable (e.g. a host callback): traced as by jax.jit
                    pass
                else:
                    _write_entry(path, blob)
                    flat = jax.jit(exported.call)
        return lambda leaves: flat(*packing.pack(leaves))


_HOST = (onp.ndarray, onp.generic)


@functools.cache
def _on_cpu() -> bool:
    return jax.default_backend() == "cpu"


def _packed(a, cpu: bool) -> bool:
    """Whether a leaf travels packed: a numpy one, and on the CPU also a concrete jax.Array (its
    memory is the host's); a tracer, or an array on an accelerator, is passed as it is."""
    return isinstance(a, _HOST) or (cpu and isinstance(a, jax.Array) and not isinstance(a, jax.core.Tracer))


class Packing:
    """How a call's leaves travel: the host leaves of each dtype (`_packed`: numpy, and on the CPU
    concrete jax arrays) raveled into one buffer, the others (on an accelerator, tracers) as they
    are, and back inside the compiled function. One transfer per dtype instead of one per leaf: a
    P#b program has about 70 leaves, whose dispatch cost about 0.15 ms of a one-lane solve's 3 ms
    on a 2-core CPU (session 30; fewer transfers matter more on an accelerator)."""

    def __init__(self, leaves, cpu: bool = False):
        self.host = tuple(_packed(a, cpu) for a in leaves)
        dtypes = sorted({a.dtype.str for a, h in zip(leaves, self.host) if h})
        self.groups = [[i for i, (a, h) in enumerate(zip(leaves, self.host)) if h and a.dtype.str == d]
                       for d in dtypes]
        """Per buffer, the indices of its leaves."""
        self.kept = [i for i, h in enumerate(self.host) if not h]
        self.places = [None] * len(leaves)  # per leaf: (buffer, start, stop, shape) or None (a device leaf)
        for b, idx in enumerate(self.groups):
            start = 0
            for i in idx:
                a = leaves[i]
                self.places[i] = (b, start, start + a.size, a.shape)
                start += a.size

    def pack(self, leaves):
        """(buffers (one per host dtype, numpy), device leaves) of leaves of this structure."""
        buffers = tuple(onp.asarray(leaves[idx[0]]).reshape(-1) if len(idx) == 1 else
                        onp.concatenate([onp.asarray(leaves[i]).reshape(-1) for i in idx]) for idx in self.groups)
        return buffers, tuple(leaves[i] for i in self.kept)

    def unpack(self, buffers, kept):
        """The leaves again from `pack`'s output (traced: static slices of the buffers)."""
        kept = iter(kept)
        return [next(kept) if place is None else buffers[place[0]][place[1]:place[2]].reshape(place[3])
                for place in self.places]
