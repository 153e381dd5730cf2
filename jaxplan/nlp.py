"""A posed nonlinear program as a value, its pure evaluators, and its sparse structure.

min f(x)  s.t.  g(x) >= 0 (the rows of `row_mask`),  lower <= x <= upper.

A program's function is a list of *groups* (Drake-style bindings): group k reads only x[cols_k],
returns a part of the objective and some constraint rows, each row belonging to a named *family*.
Because a group's function sees nothing but its own variables, its rows cannot depend on others:
the block (rows_k × cols_k) contains the Jacobian's structure by construction. `Program` carries the
static `Layout` (n, groups, m, family row ranges) and, as traced leaves, the data, the bounds, the
row mask and row scale, and the (w, x̄) of a weighted-distance objective. The evaluators
(`objective_and_rows`, `first_order`, `lagrangian_hessian`) are pure functions of (program, x):
jit, vmap and grad apply; one compilation serves every program of a layout. `analyze` finds, once
per layout on the host, the sparse index sets a sparse solver (IPOPT) needs: entries zero at several
random points are structural zeros (the functions are analytic, with no branches on x). Nothing
here knows about robots or solvers.
"""

import collections
import dataclasses
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as onp

from ._pytree import array_module, canonical, pytree_dataclass, static
from .exported import Exported, function_name, kept_value, shape_key, stable_structure  # noqa: F401  (shape_key: nlp.shape_key)


@dataclasses.dataclass(frozen=True)
class Group:
    """Rows and an objective part that depend on x[cols] only.

    fn(z, data) -> (f_part scalar, tuple of row arrays, one per name in `families`), z = x[cols].
    """

    cols: tuple
    fn: Callable
    families: tuple
    subset: Callable | None = None
    """subset(z, data, rows) -> (f_part, g (R,)): the objective part and only the rows `rows` (R,)
    int (indices into this group's rows) of fn, by the same formulas; lets a solver carry the rows
    that matter without computing the others (`restrict`). None: the group's rows come whole."""
    first: Callable | None = None
    """first(z, data) -> (f_part, ∇f_part (k,), g, J (rows, k)) of fn at z (k,) by the same formulas,
    differentiated in a way that knows the rows' structure (`first_order`). None: forward mode
    through fn along every column."""
    subset_hessian: Callable | None = None
    """subset_hessian(z, data, lam, rows, sigma) -> (k, k): the Hessian of σ f_part + Σ_r lam_r g_{rows_r}
    (lam, rows (R,): multipliers of some of this group's rows) by subset's formulas, differentiated
    in a way that knows the rows' structure: `lagrangian_hessian`'s rule for the K rows of largest
    |λ| and for a restricted program's subset of rows. None: jax.hessian through subset."""


@dataclasses.dataclass(frozen=True)
class Layout:
    """What fixes a program's compiled shape (hashable): n variables, the groups, m rows and where
    each family's rows lie in g."""

    n: int
    groups: tuple
    m: int
    group_rows: tuple
    """((start, stop), ...) of each group's rows in g."""
    families: tuple
    """((family name, ((start, stop), ...)), ...) in order of first appearance."""

    @property
    def family_slices(self) -> dict:
        """family name -> [(start, stop), ...] row ranges in g."""
        return {name: list(r) for name, r in self.families}

    def family_values(self, g) -> dict:
        """Split a row vector g (m,) into its families: name -> 1-D array."""
        g = onp.asarray(g)
        return {k: onp.concatenate([g[a:b] for a, b in v]) for k, v in self.families}

    def family_vector(self, values: dict, default: float = 1.0) -> onp.ndarray:
        """(m,) per-row factors from a family -> factor table (`default` for the others)."""
        out = onp.full(self.m, float(default))
        for fam, ranges in self.families:
            for a, b in ranges:
                out[a:b] = values.get(fam, default)
        return out


@pytree_dataclass
class Distance:
    """f(x) = Σ w (x − x̄)² (or f has this as its known unconstrained minimum at x̄)."""

    w: jnp.ndarray
    """(n,)"""
    x_bar: jnp.ndarray
    """(n,)"""


@pytree_dataclass
class Program:
    """A posed program: every number a traced leaf; `layout` static."""

    data: Any
    lower: jnp.ndarray
    """(n,) variable bounds (−inf/inf where free)."""
    upper: jnp.ndarray
    row_mask: jnp.ndarray
    """(m,) bool: the model's rows; the others (padding, schedule gaps, filtered obstacles) are
    computed but never constrain."""
    row_scale: jnp.ndarray
    """(m,) positive factors for conditioning (a solver may use or ignore them)."""
    distance: Distance | None = None
    layout: Layout = static(default=None)

    @property
    def n(self) -> int:
        return self.layout.n

    @property
    def m(self) -> int:
        return self.layout.m


_LAYOUTS: dict = {}


LAYOUT_TRACES = collections.Counter()
"""Row counts found by abstract evaluation, per group function (not read from the cache; tests count them)."""


def _row_counts(groups, data) -> list:
    """[[rows of each family] of each group] by abstract evaluation of the group functions."""
    out = []
    for grp in groups:
        LAYOUT_TRACES[getattr(grp.fn, "__name__", type(grp.fn).__name__)] += 1
        z = jax.ShapeDtypeStruct((len(grp.cols),), jnp.float64)
        _, rows = jax.eval_shape(grp.fn, z, data)
        out.append([int(onp.prod(r.shape)) for r in rows])
    return out


def _layout_key(n: int, groups, data) -> str | None:
    """What fixes the row counts, the same in every process (None: a group function without a
    module-level name, e.g. a restricted program's, or data without a stable structure)."""
    data_key = stable_structure(data)
    names = [[function_name(f) for f in (grp.fn, grp.subset) if f is not None] for grp in groups]
    if data_key is None or None in sum(names, []):
        return None
    return repr((n, [(grp.cols, grp.families, nm) for grp, nm in zip(groups, names)], data_key))


def make_layout(n: int, groups, data) -> Layout:
    """The layout of `groups` for data of this structure (row counts by abstract evaluation, kept
    in this process and in the cache: `exported.kept_value`)."""
    groups = tuple(groups)
    key = (n, groups, shape_key(data))
    if key not in _LAYOUTS:
        counts = kept_value("layout", _layout_key(n, groups, data), lambda: _row_counts(groups, data))
        fam, group_rows, row = {}, [], 0
        for grp, cnts in zip(groups, counts):
            start = row
            for name, cnt in zip(grp.families, cnts):
                fam.setdefault(name, []).append((row, row + cnt))
                row += cnt
            group_rows.append((start, row))
        _LAYOUTS[key] = Layout(n, groups, row, tuple(group_rows),
                               tuple((k, tuple(v)) for k, v in fam.items()))
    return _LAYOUTS[key]


@pytree_dataclass
class _Part:
    """The data of one group of a restricted program: the original data and, for a group that
    restricts, its rows (R,) int."""

    data: Any
    rows: jnp.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class _PartFn:
    """Group k's function in a restricted program: whole, or the subset of its rows that the data
    names (`subset`: which rows these are is a value, so the layout fixes no sparsity in the block)."""

    group: Group
    k: int
    subset: bool
    source: Layout
    """The full program's layout: restricted programs of other shapes (samples, obstacle slots,
    spheres) never share a layout, though their row counts may be equal."""

    def __call__(self, z, data):
        part = data[self.k]
        if not self.subset:
            return self.group.fn(z, part.data)
        f, g = self.group.subset(z, part.data, part.rows)
        return f, (g,)

    def first(self, z, data):
        """The whole group's `Group.first`."""
        return self.group.first(z, data[self.k].data)

    def subset_hessian(self, z, data, lam, rows, sigma):
        """The group's `Group.subset_hessian` on rows (R,) of this subset (of its rows in the group)."""
        part = data[self.k]
        return self.group.subset_hessian(z, part.data, lam, part.rows[rows], sigma)


RESTRICT_MIN = 32
"""A restricted group's rows are padded to the next power of two, at least this (fewer layouts)."""
RESTRICT_FRACTION = 0.125
"""A group is restricted only when its padded rows are at most this fraction of its rows: a subset's
row costs more than a row of the whole group (its family, sample and pair gathered per row); Task
2's P1b and P3b evaluated as fast restricted as whole at 0.15-0.30 of their rows, 1.3-2x faster at
0.02-0.07 (`benchmarks/restricted_rows.py`, 2026-12-17)."""


def restrict(p: Program, keep, fraction: float | None = None):
    """(program, rows): p carrying only the rows `keep` (m,) bool of p's mask in each group that can
    evaluate a subset (`Group.subset`) and whose kept rows, padded to a power of two (≥ RESTRICT_MIN;
    pads repeat a kept row, off the mask), are at most `fraction` (default RESTRICT_FRACTION) of its
    rows; the other groups
    whole with the mask p.row_mask & keep; rows (m',) int: each row's index in p. (p with that mask,
    None) when no group restricts.
    The restricted program has the family "subset" for a restricted group's rows; f, x and the bounds
    are p's."""
    keep = onp.asarray(keep, bool) & onp.asarray(p.row_mask, bool)
    fraction = RESTRICT_FRACTION if fraction is None else fraction
    lay = p.layout
    parts, groups, rows, smaller = [], [], [], False
    for k, (grp, (a, b)) in enumerate(zip(lay.groups, lay.group_rows)):
        idx = onp.nonzero(keep[a:b])[0]
        size = max(RESTRICT_MIN, lanes_bucket(len(idx)))
        if grp.subset is None or size > fraction * (b - a):
            parts.append(_Part(p.data)), rows.append(onp.arange(a, b))
            part = _PartFn(grp, k, False, lay)
            groups.append(Group(grp.cols, part, grp.families, first=None if grp.first is None else part.first))
            continue
        smaller = True
        pad = onp.concatenate([idx, onp.full(size - len(idx), idx[-1] if len(idx) else 0)])
        parts.append(_Part(p.data, jnp.asarray(pad, jnp.int32))), rows.append(a + pad)
        part = _PartFn(grp, k, True, lay)
        groups.append(Group(grp.cols, part, ("subset",),
                            subset_hessian=None if grp.subset_hessian is None else part.subset_hessian))
    mask = jnp.asarray(keep)
    if not smaller:
        return dataclasses.replace(p, row_mask=mask), None
    rows = onp.concatenate(rows)
    sub_mask = keep[rows].copy()
    first = onp.zeros(len(rows), bool)
    first[onp.unique(rows, return_index=True)[1]] = True
    sub_mask &= first  # a pad repeats a kept row: only the first copy is a row of the program
    data = canonical(tuple(parts))
    layout = make_layout(lay.n, groups, data)
    return Program(data, p.lower, p.upper, jnp.asarray(sub_mask), jnp.asarray(onp.asarray(p.row_scale)[rows]),
                   p.distance, layout), rows


def program(n: int, groups, data, lower, upper, row_mask=None, row_scale=None, distance=None) -> Program:
    """Pose a program: the layout from `groups` and the data's shapes; row_mask default all rows,
    row_scale default ones; every leaf canonical (strongly typed), so values never retrace."""
    layout = make_layout(n, groups, data)
    m = layout.m
    xp = array_module(lower, upper, row_mask, row_scale, *(() if distance is None or isinstance(distance, Distance)
                                                             else distance))
    mask = xp.ones(m, bool) if row_mask is None else xp.asarray(row_mask, bool)
    scale = xp.ones(m) if row_scale is None else xp.asarray(row_scale, xp.float64)
    if mask.shape != (m,) or scale.shape != (m,):
        raise ValueError(f"row_mask and row_scale: expected shape ({m},), got {mask.shape} and {scale.shape}")
    if distance is not None and not isinstance(distance, Distance):
        distance = Distance(*(xp.asarray(a, xp.float64) for a in distance))
    # the host's values (numpy) typed and transferred together: one device_put, not one op per array
    leaves = canonical((data, xp.asarray(lower, xp.float64), xp.asarray(upper, xp.float64), mask, scale, distance))
    return Program(*leaves, layout)


def with_rows(p: Program, row_mask=None, row_scale=None) -> Program:
    """p with another row mask (m,) bool and/or row scale (m,) (None: its own), the new ones typed
    and transferred in one device_put."""
    xp = array_module(row_mask, row_scale)
    mask = p.row_mask if row_mask is None else xp.asarray(row_mask, bool)
    scale = p.row_scale if row_scale is None else xp.asarray(row_scale, xp.float64)
    mask, scale = canonical((mask, scale))
    return dataclasses.replace(p, row_mask=mask, row_scale=scale)


# --------------------------------------------------------------------------- pure evaluators

TRACES = collections.Counter()
"""Traces of each evaluator ("values", "first", "hessian"), all layouts together (tests count them)."""


def _group_rows(grp: Group, z, data):
    f, rows = grp.fn(z, data)
    return f, jnp.concatenate([jnp.ravel(r) for r in rows]) if rows else jnp.zeros(0)


def objective_and_rows(p: Program, x):
    """f(x) and g(x) (m,) of every row (masked or not)."""
    TRACES["values"] += 1
    fs, gs = [], []
    for grp in p.layout.groups:
        f, g = _group_rows(grp, x[jnp.asarray(grp.cols)], p.data)
        fs.append(f), gs.append(g)
    return sum(fs), jnp.concatenate(gs)


def _contiguous(cols) -> slice | None:
    """cols as a slice where they are one increasing run of columns (static slicing), else None."""
    cols = tuple(cols)
    if cols and cols == tuple(range(cols[0], cols[0] + len(cols))):
        return slice(cols[0], cols[0] + len(cols))
    return None


def pushed(fun, primals: tuple, tangents: tuple):
    """fun(*primals) and its JVPs along the tangents, each stacked on a last axis (of every tangent
    in, every output's derivative out): forward mode along k directions at once."""
    return jax.vmap(lambda *t: jax.jvp(fun, primals, t), in_axes=-1, out_axes=(None, -1))(*tangents)


def placed(block, cols, n: int, axes: tuple):
    """block with its `axes` (of length len(cols)) placed at columns `cols` of n, zero elsewhere:
    zero-padded where cols are contiguous (no scatter: XLA's CPU scatter of a Jacobian block ran as
    a loop over its columns, 0.35 ms of Task 2's P1b (f, ∇f, g, J) of 2.3), else scattered."""
    run = _contiguous(cols)
    if run is not None:
        widths = [(0, 0)] * block.ndim
        for ax in axes:
            widths[ax] = (run.start, n - run.stop)
        return jnp.pad(block, widths) if run != slice(0, n) else block
    idx = jnp.asarray(cols)
    out = jnp.zeros(tuple(n if ax in axes else d for ax, d in enumerate(block.shape)), block.dtype)
    where = {(0,): idx, (1,): (slice(None), idx), (0, 1): jnp.ix_(idx, idx)}[tuple(axes)]
    return out.at[where].add(block)


def first_order(p: Program, x):
    """f, ∇f (n,), g (m,) and the dense Jacobian J (m, n), each group's block by its rule
    (`Group.first`) or by forward mode."""
    TRACES["first"] += 1
    n = p.layout.n
    f_tot, grad, gs, Js = 0.0, jnp.zeros(n, dtype=x.dtype), [], []
    for grp in p.layout.groups:
        z = x[jnp.asarray(grp.cols)]
        if grp.first is not None:
            f, df, g, dg = grp.first(z, p.data)
        else:  # the unit tangents on the last axis: J's (rows, cols) order without a transpose
            (f, g), (df, dg) = pushed(lambda zz, g=grp: _group_rows(g, zz, p.data), (z,),
                                      (jnp.eye(z.shape[0], dtype=z.dtype),))
        f_tot = f_tot + f
        grad = grad + placed(df, grp.cols, n, (0,))
        gs.append(g)
        Js.append(placed(dg, grp.cols, n, (1,)))
    return f_tot, grad, jnp.concatenate(gs), jnp.concatenate(Js) if len(Js) > 1 else Js[0]


def largest(v, k: int):
    """Indices (k,) of the k entries of largest |v| (m,), ties to the lower index, in increasing
    order: the set of `lax.top_k(|v|, k)`, whose sort cost 0.9-1.6 ms of 6912 rows on a 2-core
    CPU against 0.3 ms here. The k-th largest |v| by bisection on its float64 bits (non-negative
    floats order as their int64 views), then every entry above it and the first ties."""
    bits = jax.lax.bitcast_convert_type(jnp.abs(v), jnp.int64)

    def halve(_, lohi):  # count(bits >= lo) >= k > count(bits >= hi)
        lo, hi = lohi
        mid = lo + (hi - lo) // 2
        enough = jnp.sum(bits >= mid) >= k
        return jnp.where(enough, mid, lo), jnp.where(enough, hi, mid)

    t, _ = jax.lax.fori_loop(0, 64, halve, (jnp.zeros((), jnp.int64), jnp.max(bits) + 1))
    above, tie = bits > t, bits == t
    return jnp.nonzero(above | (tie & (jnp.cumsum(tie) <= k - jnp.sum(above))), size=k)[0]


def _top_only(grp, size: int, rows: int | None) -> bool:
    """Whether `lagrangian_hessian(..., rows)` takes only the top rows of a group of `size` rows."""
    return rows is not None and grp.subset is not None and rows < size


def top_rows_leave_out(layout, rows: int | None) -> bool:
    """Whether `lagrangian_hessian(..., rows)` of a program of this layout leaves some rows' terms
    out (a group that evaluates a subset has more than `rows` rows); else it is the exact Hessian."""
    return any(_top_only(g, b - a, rows) for g, (a, b) in zip(layout.groups, layout.group_rows))


def lagrangian_hessian(p: Program, x, lam, sigma, rows: int | None = None):
    """The dense Hessian (n, n) of σ f + Σ λ_i g_i (every row; give masked rows λ = 0). rows = K:
    in each group that evaluates a subset of its rows (`Group.subset`) and has more than K, only
    its K rows of largest |λ_i| (the others' terms left out: exact where their λ are 0). Those K rows,
    and a restricted program's subset of rows, by the group's rule (`Group.subset_hessian`) where
    it has one; else, and every row of a whole group, by jax.hessian."""
    TRACES["hessian"] += 1
    n = p.layout.n
    H = jnp.zeros((n, n), dtype=x.dtype)
    for grp, (a, b) in zip(p.layout.groups, p.layout.group_rows):
        lk = lam[a:b]
        top = _top_only(grp, b - a, rows)
        part = grp.subset is None and grp.subset_hessian is not None  # a restricted program's subset part
        if grp.subset_hessian is not None and (top or part):
            idx = largest(lk, rows) if top else jnp.arange(b - a)
            block = grp.subset_hessian(x[jnp.asarray(grp.cols)], p.data, lk[idx], idx, sigma)
            H = H + placed(block, grp.cols, n, (0, 1))
            continue
        if top:
            idx = largest(lk, rows)

            def lagr(z, g=grp, lk=lk[idx], idx=idx):
                f, gs = g.subset(z, p.data, idx)
                return sigma * f + jnp.dot(lk, gs)
        else:
            def lagr(z, g=grp, lk=lk):
                f, gs = _group_rows(g, z, p.data)
                return sigma * f + jnp.dot(lk, gs)

        H = H + placed(jax.hessian(lagr)(x[jnp.asarray(grp.cols)]), grp.cols, n, (0, 1))
    return H


values_jit = Exported("values", objective_and_rows)
first_order_jit = Exported("first", first_order)
first_order_lanes = Exported("first-lanes", jax.vmap(lambda lane: first_order(*lane)))
"""`first_order` of stacked (program, x) lanes (`map_lanes`)."""
hessian_jit = Exported("hessian", lagrangian_hessian)
EVALUATORS = {"values": values_jit, "first": first_order_jit, "hessian": hessian_jit,
              "first-lanes": first_order_lanes}


def compilations() -> int:
    """Programs of the evaluators made ready in this process (all layouts and lane counts together)."""
    return sum(f._cache_size() for f in EVALUATORS.values())


def timed(fn, *args, **kwargs):
    """(fn(*args, **kwargs) ready, seconds, compile seconds) for a jitted fn: a call that compiled
    (its cache grew) is run again for the time."""
    n = fn._cache_size()
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args, **kwargs))
    t = time.perf_counter() - t0
    if fn._cache_size() == n:
        return out, t, 0.0
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args, **kwargs))
    return out, time.perf_counter() - t0, t


def _x(x):
    """x as float64: a jax array (or tracer) as jnp.asarray makes it, anything else as a numpy array
    (the compiled functions take host arrays as they are: no device copy first)."""
    if isinstance(x, jax.Array):
        return jnp.asarray(x, dtype=jnp.float64)
    return onp.asarray(x, dtype=onp.float64)


def values(p: Program, x):
    """(f, g) at x, compiled."""
    return values_jit(p, _x(x))


def first(p: Program, x):
    """(f, ∇f, g, dense J) at x, compiled."""
    return first_order_jit(p, _x(x))


def hessian(p: Program, x, lam, sigma=1.0):
    """Dense ∇²(σf + λᵀg) (n, n) at x, compiled."""
    return hessian_jit(p, _x(x), _x(lam), _x(sigma))


# --------------------------------------------------------------------------- sparse structure (host)


@dataclasses.dataclass(frozen=True)
class Structure:
    """Host-side sparse index sets of a layout (numpy): the Jacobian's structural nonzeros and the
    lower triangle of the Lagrangian's Hessian."""

    n: int
    m: int
    jac_rows: onp.ndarray
    jac_cols: onp.ndarray
    hess_rows: onp.ndarray
    hess_cols: onp.ndarray
    seconds: float
    """Wall time of the analysis (it compiles `first` and `hessian` for the layout)."""

    def jac_values(self, J) -> onp.ndarray:
        """Values of a dense Jacobian in (jac_rows, jac_cols) order."""
        return onp.asarray(J)[self.jac_rows, self.jac_cols]

    def hess_values(self, H) -> onp.ndarray:
        """Values of a dense Hessian in (hess_rows, hess_cols) order (lower triangle)."""
        return onp.asarray(H)[self.hess_rows, self.hess_cols]


_STRUCTURES: dict = {}


def analyze(p: Program, probes: int = 3, seed: int = 0) -> Structure:
    """The sparse structure of p's layout (cached per layout and data shapes): Jacobian entries of
    each group block, and Hessian entries of each group's (cols × cols) block, nonzero at one of
    `probes` random points in the bounds (Hessian with random multipliers in [0.5, 1.5]); a restricted
    group's (`restrict`) whole block, since which rows it holds is a value of its data."""
    key = (p.layout, shape_key(p.data))
    if key in _STRUCTURES:
        return _STRUCTURES[key]
    t0 = time.perf_counter()
    lay = p.layout
    n, m = lay.n, lay.m
    rng = onp.random.default_rng(seed)
    lo, hi = onp.asarray(p.lower), onp.asarray(p.upper)
    lo, hi = onp.where(onp.isfinite(lo), lo, -1.0), onp.where(onp.isfinite(hi), hi, 1.0)
    pts = [lo + (hi - lo) * rng.random(n) for _ in range(probes)]
    jmask = onp.zeros((m, n), bool)
    for x in pts:
        jmask |= onp.asarray(first(p, x)[3]) != 0.0
    rng = onp.random.default_rng(1)
    hmask = onp.zeros((n, n), bool)
    for x in pts:
        hmask |= onp.asarray(hessian(p, x, rng.uniform(0.5, 1.5, size=m), 1.0)) != 0.0
    jr, jc = [], []
    block = onp.zeros((n, n), bool)
    for grp, (a, b) in zip(lay.groups, lay.group_rows):
        cols = onp.asarray(grp.cols, dtype=int)
        if isinstance(grp.fn, _PartFn) and grp.fn.subset:  # rows chosen by value: the whole block
            jmask[onp.ix_(onp.arange(a, b), cols)] = True
            hmask[onp.ix_(cols, cols)] = True
        r, c = onp.nonzero(jmask[a:b][:, cols])
        jr.append(r + a), jc.append(cols[c])
        block[onp.ix_(cols, cols)] = True
    hr, hc = onp.nonzero(onp.tril((hmask | hmask.T) & block))
    _STRUCTURES[key] = Structure(
        n=n, m=m, jac_rows=onp.concatenate(jr) if jr else onp.zeros(0, int),
        jac_cols=onp.concatenate(jc) if jc else onp.zeros(0, int), hess_rows=hr, hess_cols=hc,
        seconds=time.perf_counter() - t0)
    return _STRUCTURES[key]


_WARM: set = set()


def warm_up(p: Program, x) -> float:
    """Compile p's evaluators (and analyze its layout) if not yet done: seconds spent, 0 when all
    was compiled already (then nothing is evaluated: a Task 2 P1b's three evaluations cost 29 ms)."""
    key = (p.layout, shape_key(p))
    if key in _WARM:
        return 0.0
    before, t0 = compilations(), time.perf_counter()
    new_layout = (p.layout, shape_key(p.data)) not in _STRUCTURES
    analyze(p)
    _, g = values(p, x)
    first(p, x)[3].block_until_ready()
    hessian(p, x, onp.zeros(p.layout.m)).block_until_ready()
    g.block_until_ready()
    _WARM.add(key)
    return time.perf_counter() - t0 if new_layout or compilations() > before else 0.0


def lanes_bucket(k: int) -> int:
    """The batch size that k lanes are padded to (the next power of two): a compiled batch serves
    every count up to it."""
    return 1 << max(0, int(k) - 1).bit_length()


def default_vector_lanes() -> int | None:
    """How many lanes of a batch are vectorized together by default: 1 on the CPU (each lane
    unbatched, one after another inside one compiled call: under vmap a lane computes both branches of
    every lax.cond and every loop runs the batch's longest trip count; benchmarks/vector_lanes.py on a
    2-core CPU, 2026-12-17: Task 2's P1b 17.1 ms per lane-iteration against vmap's 26.9, P1a1 0.61
    against 0.89), None (all of them, one vmapped program) on an accelerator."""
    return 1 if jax.default_backend() == "cpu" else None


def padded(idx) -> onp.ndarray:
    """Lane indices idx (k,) padded to lanes_bucket(k) by repeating the last (none: none): how every
    batch is padded (a padding lane is a copy of a real one, so its values are valid; its results
    are dropped)."""
    idx = onp.asarray(idx, dtype=int)
    if not len(idx):
        return idx
    return onp.concatenate([idx, onp.full(lanes_bucket(len(idx)) - len(idx), idx[-1], idx.dtype)])


def map_lanes(fn, lanes, *extra):
    """fn(stacked lanes, *extra) on the lanes (pytrees of one shape_key) padded to lanes_bucket
    (`padded`): (outputs per lane, seconds, compile seconds)."""
    out, t, tc = timed(fn, host_stack([lanes[i] for i in padded(onp.arange(len(lanes)))]), *extra)
    out = jax.tree_util.tree_map(onp.asarray, out)
    return [jax.tree_util.tree_map(lambda v: v[k], out) for k in range(len(lanes))], t, tc


def host_stack(trees):
    """Pytrees of one structure stacked leaf by leaf on the host (numpy): one transfer per leaf when
    a compiled function takes them, where jnp.stack dispatched a device op per leaf and lane (16
    lanes of a P#b program, 63 leaves: 4.5 ms against 43 ms, as long as evaluating them)."""
    if len(trees) == 1:  # a new leading axis of one (a view): no stack of one
        return jax.tree_util.tree_map(lambda a: onp.asarray(a)[None], trees[0])
    return jax.tree_util.tree_map(lambda *a: onp.stack([onp.asarray(v) for v in a]), *trees)


def stack(programs):
    """Programs of one layout stacked along a new leading axis (for jax.vmap of the evaluators)."""
    layouts = {p.layout for p in programs}
    if len(layouts) != 1:
        raise ValueError(f"stack: expected programs of one layout, got {len(layouts)} layouts")
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *programs)
