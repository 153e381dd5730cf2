"""A nonlinear program assembled from JAX functions, with sparse first and second derivatives.

min f(x)  s.t.  g(x) >= 0 (every row),  x_lb <= x <= x_ub.

The program is a list of *groups* (Drake-style bindings): group k reads only x[cols_k], returns a
part of the objective and some constraint rows, each row belonging to a named *family*. Because a
group's function sees nothing but its own variables, its rows cannot depend on others: the block
(rows_k × cols_k) contains the Jacobian's structure by construction. Inside each block, entries that
are zero at several random points are structural zeros (the functions are analytic, with no
branches on x) and are dropped. The Hessian of the Lagrangian σ∇²f + Σλᵢ∇²gᵢ keeps, in each
group's (cols_k × cols_k) lower triangle, the entries nonzero at a probe point for random
multipliers. Nothing here knows about robots.
"""

import dataclasses
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as onp


def canonical(data):
    """The data pytree with every leaf a strongly typed array of its dtype, so that Python scalars
    and weakly typed values (e.g. `jnp.asarray(0.4)`) never cause a second trace."""
    def leaf(a):
        if isinstance(a, jax.Array) and not getattr(a, "weak_type", False):
            return a
        arr = onp.asarray(a)
        return jnp.asarray(arr, dtype=arr.dtype)

    return jax.tree_util.tree_map(leaf, data)


@dataclasses.dataclass(frozen=True)
class Group:
    """Rows and an objective part that depend on x[cols] only.

    fn(z, data) -> (f_part scalar, tuple of row arrays, one per name in `families`), z = x[cols].
    """

    cols: tuple
    fn: Callable
    families: tuple


@dataclasses.dataclass(frozen=True)
class Structure:
    """Host-side layout of an NLP, computed once per shape (numpy)."""

    n: int
    m: int
    family_slices: dict  # family name -> list of (start, stop) row ranges in g
    jac_rows: onp.ndarray
    jac_cols: onp.ndarray
    hess_rows: onp.ndarray
    hess_cols: onp.ndarray


class NLP:
    """Evaluators (jit-compiled once per shape) and the sparse structure of a grouped program.

    `data` is a pytree of every numeric parameter: new values re-use the compiled functions; only a
    new structure (static fields, shapes) compiles again. `traces` counts the traces of each evaluator.
    """

    def __init__(self, n: int, groups, data, probe_points):
        self.n, self.groups = n, tuple(groups)
        self.traces = {"first": 0, "hessian": 0, "values": 0}
        self._first = jax.jit(self._first_impl)
        self._hess = jax.jit(self._hess_impl)
        self._values = jax.jit(self._values_impl)
        t0 = time.perf_counter()
        self.structure = self._structure(data, probe_points)
        self.unreported_compile_time = time.perf_counter() - t0
        """Seconds the structure detection spent (it compiles `_first` and `_hess`); the first
        solve reports them as compile time."""

    # ------------------------------------------------------------------ pure evaluators
    def _group_rows(self, k, z, data):
        f, rows = self.groups[k].fn(z, data)
        return f, jnp.concatenate([jnp.ravel(r) for r in rows]) if rows else jnp.zeros(0)

    def _values_impl(self, x, data):
        """f(x) and g(x) (m,) in layout order (all rows, before structure pruning)."""
        self.traces["values"] += 1
        fs, gs = [], []
        for k, grp in enumerate(self.groups):
            f, g = self._group_rows(k, x[jnp.asarray(grp.cols)], data)
            fs.append(f), gs.append(g)
        return sum(fs), jnp.concatenate(gs)

    def _group_dense(self, k, x, data):
        cols = jnp.asarray(self.groups[k].cols)
        z = x[cols]
        eye = jnp.eye(z.shape[0], dtype=z.dtype)
        fun = lambda zz: self._group_rows(k, zz, data)  # noqa: E731
        (f, g), (df, dg) = jax.vmap(lambda t: jax.jvp(fun, (z,), (t,)), out_axes=((None, None), 0))(eye)
        return f, g, df, dg.T  # dg.T: (rows, |cols|)

    def _first_impl(self, x, data):
        """f, ∇f (n,), g (m,), and each group's dense Jacobian block (rows, |cols|), computed
        together; `jac_values` picks the structural nonzeros on the host."""
        self.traces["first"] += 1
        f_tot, grad, gs, blocks = 0.0, jnp.zeros(self.n, dtype=x.dtype), [], []
        for k, grp in enumerate(self.groups):
            f, g, df, dg = self._group_dense(k, x, data)
            f_tot = f_tot + f
            grad = grad.at[jnp.asarray(grp.cols)].add(df)
            gs.append(g)
            blocks.append(dg)
        return f_tot, grad, jnp.concatenate(gs), blocks

    def _group_hessian(self, k, x, lam_k, sigma, data):
        def lagr(z):
            f, g = self._group_rows(k, z, data)
            return sigma * f + jnp.dot(lam_k, g)

        return jax.hessian(lagr)(x[jnp.asarray(self.groups[k].cols)])

    def _hess_impl(self, x, lam, sigma, data):
        """Each group's dense block of σ∇²f + Σλᵢ∇²gᵢ (|cols|, |cols|); `hess_values` sums them into
        the lower triangle on the host."""
        self.traces["hessian"] += 1
        return [self._group_hessian(k, x, lam[a:b], sigma, data)
                for k, (a, b) in enumerate(self._row_range)]

    # ------------------------------------------------------------------ dense blocks -> sparse (host)
    def jac_values(self, blocks) -> onp.ndarray:
        """Jacobian values in (jac_rows, jac_cols) order from the dense group blocks of `_first`."""
        return onp.concatenate([onp.asarray(b)[r, c] for b, (r, c) in zip(blocks, self._keep)])

    def hess_values(self, blocks) -> onp.ndarray:
        """Lower-triangle Hessian values in (hess_rows, hess_cols) order from `_hess`'s blocks."""
        vals = onp.concatenate([onp.asarray(H).ravel()[flat] for H, flat in zip(blocks, self._hess_flat)])
        return onp.bincount(self._hess_pos, weights=vals, minlength=len(self.structure.hess_rows))

    # ------------------------------------------------------------------ structure (host)
    def _structure(self, data, probe_points) -> Structure:
        sizes, fam = [], {}
        row = 0
        for k, grp in enumerate(self.groups):
            z = jnp.zeros(len(grp.cols))
            _, rows = jax.eval_shape(lambda zz, k=k: self.groups[k].fn(zz, data), z)
            size = 0
            for name, r in zip(grp.families, rows):
                cnt = int(onp.prod(r.shape))
                fam.setdefault(name, []).append((row + size, row + size + cnt))
                size += cnt
            sizes.append(size)
            row += size
        self._group_sizes = sizes
        self._row_range = [(sum(sizes[:k]), sum(sizes[:k + 1])) for k in range(len(sizes))]
        # structural nonzeros of each group block: nonzero at a probe point (the evaluators' own
        # compiled code computes the dense blocks, so detection costs no extra compilation)
        masks = [onp.zeros((s, len(g.cols)), bool) for s, g in zip(sizes, self.groups)]
        for x in probe_points:
            for k, dg in enumerate(self._first(jnp.asarray(x, dtype=jnp.float64), canonical(data))[3]):
                masks[k] |= onp.asarray(dg) != 0.0
        self._keep, jr, jc = [], [], []
        row = 0
        for k, grp in enumerate(self.groups):
            r, c = onp.nonzero(masks[k])
            self._keep.append((r, c))
            jr.append(r + row), jc.append(onp.asarray(grp.cols)[c])
            row += sizes[k]
        # Hessian of the Lagrangian: lower-triangle entries of each group's (cols x cols) block that
        # are nonzero at a probe point for random multipliers; their union over the groups.
        rng = onp.random.default_rng(1)
        hmask = [onp.zeros((len(g.cols), len(g.cols)), bool) for g in self.groups]
        for x in probe_points:
            lam = rng.uniform(0.5, 1.5, size=sum(sizes))
            for k, H in enumerate(self._hess(jnp.asarray(x, dtype=jnp.float64),
                                             jnp.asarray(lam, dtype=jnp.float64),
                                             jnp.asarray(1.0, dtype=jnp.float64), canonical(data))):
                hmask[k] |= onp.asarray(H) != 0.0
        pairs = {}
        self._hess_flat, pos_all = [], []
        for k, grp in enumerate(self.groups):
            cols = onp.asarray(grp.cols)
            li, lj = onp.nonzero(onp.tril(hmask[k] | hmask[k].T))
            gi, gj = cols[li], cols[lj]
            lo, hi = onp.maximum(gi, gj), onp.minimum(gi, gj)
            pos_all += [pairs.setdefault((int(a), int(b)), len(pairs)) for a, b in zip(lo, hi)]
            self._hess_flat.append(li * len(cols) + lj)
        self._hess_pos = onp.asarray(pos_all, dtype=int)
        hp = onp.array(list(pairs.keys()), dtype=int).reshape(-1, 2)
        return Structure(
            n=self.n, m=int(sum(sizes)), family_slices=fam,
            jac_rows=onp.concatenate(jr) if jr else onp.zeros(0, int),
            jac_cols=onp.concatenate(jc) if jc else onp.zeros(0, int),
            hess_rows=hp[:, 0], hess_cols=hp[:, 1],
        )

    # ------------------------------------------------------------------ public evaluators
    def first(self, x, data):
        """(f, ∇f, g, Jacobian values in (jac_rows, jac_cols) order) at x."""
        f, grad, g, blocks = self._first(jnp.asarray(x, dtype=jnp.float64), canonical(data))
        return f, grad, g, self.jac_values(blocks)

    def first_dense(self, x, data):
        """(f, ∇f, g, the Jacobian as a dense (m, n) host array) at x, from the group blocks."""
        f, grad, g, blocks = self._first(jnp.asarray(x, dtype=jnp.float64), canonical(data))
        J = onp.zeros((self.structure.m, self.n))
        for (a, b), grp, blk in zip(self._row_range, self.groups, blocks):
            J[a:b, onp.asarray(grp.cols)] = onp.asarray(blk)
        return f, grad, g, J

    def hessian(self, x, lam, sigma, data):
        """Lower-triangle values of σ∇²f + Σλᵢ∇²gᵢ in (hess_rows, hess_cols) order at x."""
        return self.hess_values(self._hess(jnp.asarray(x, dtype=jnp.float64),
                                           jnp.asarray(lam, dtype=jnp.float64),
                                           jnp.asarray(sigma, dtype=jnp.float64), canonical(data)))

    def values(self, x, data):
        """(f, g) at x."""
        return self._values(jnp.asarray(x, dtype=jnp.float64), canonical(data))

    def family_values(self, g) -> dict:
        """Split a constraint vector g (m,) into its families: name -> 1-D array."""
        g = onp.asarray(g)
        return {k: onp.concatenate([g[a:b] for a, b in v]) for k, v in self.structure.family_slices.items()}

    def dense_jacobian(self, x, data):
        """The dense Jacobian of g (m, n) rebuilt from the sparse values (for tests)."""
        _, _, _, jv = self.first(x, data)
        J = onp.zeros((self.structure.m, self.n))
        J[self.structure.jac_rows, self.structure.jac_cols] = onp.asarray(jv)
        return J

    def dense_hessian(self, x, lam, sigma, data):
        """The full symmetric Hessian of the Lagrangian (n, n) rebuilt from the lower triangle."""
        hv = onp.asarray(self.hessian(x, lam, sigma, data))
        H = onp.zeros((self.n, self.n))
        H[self.structure.hess_rows, self.structure.hess_cols] = hv
        return H + onp.tril(H, -1).T
