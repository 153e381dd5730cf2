"""A nonlinear program assembled from JAX functions, with sparse first and second derivatives.

min f(x)  s.t.  g(x) >= 0 (every row),  x_lb <= x <= x_ub.

The program is a list of *groups* (Drake-style bindings): group k reads only x[cols_k], returns a
part of the objective and some constraint rows, each row belonging to a named *family*. Because a
group's function sees nothing but its own variables, its rows cannot depend on others: the block
(rows_k × cols_k) contains the Jacobian's structure by construction. Inside each block, entries that
are zero at several random points are structural zeros (the functions are analytic, with no
branches on x) and are dropped. The Hessian of the Lagrangian σ∇²f + Σλᵢ∇²gᵢ keeps, in each
group's (cols_k × cols_k) lower triangle, the entries nonzero at a probe point for random multipliers. Nothing here knows about robots.
"""

import dataclasses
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
        self.structure = self._structure(data, probe_points)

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
        """f, ∇f (n,), g (m,), and the Jacobian's structural nonzeros, computed together."""
        self.traces["first"] += 1
        f_tot, grad, gs, jv = 0.0, jnp.zeros(self.n, dtype=x.dtype), [], []
        for k, grp in enumerate(self.groups):
            f, g, df, dg = self._group_dense(k, x, data)
            f_tot = f_tot + f
            grad = grad.at[jnp.asarray(grp.cols)].add(df)
            gs.append(g)
            jv.append(dg[self._keep[k]])
        return f_tot, grad, jnp.concatenate(gs), jnp.concatenate(jv)

    def _group_hessian(self, k, x, lam_k, sigma, data):
        def lagr(z):
            f, g = self._group_rows(k, z, data)
            return sigma * f + jnp.dot(lam_k, g)

        return jax.hessian(lagr)(x[jnp.asarray(self.groups[k].cols)])

    def _hess_impl(self, x, lam, sigma, data):
        """Lower-triangle values of σ∇²f + Σλᵢ∇²gᵢ in the order of (hess_rows, hess_cols)."""
        self.traces["hessian"] += 1
        out = jnp.zeros(len(self.structure.hess_rows), dtype=x.dtype)
        for k in range(len(self.groups)):
            a, b = self._row_range[k]
            H = self._group_hessian(k, x, lam[a:b], sigma, data)
            li, lj = self._hess_local[k]
            out = out.at[self._hess_pos[k]].add(H[li, lj])
        return out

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
        # structural nonzeros of each group block, from dense blocks at the probe points
        masks = [onp.zeros((s, len(g.cols)), bool) for s, g in zip(sizes, self.groups)]
        block = jax.jit(
            lambda x, d: [self._group_dense(k, x, d)[3] for k in range(len(self.groups))]
        )
        for x in probe_points:
            for k, dg in enumerate(block(jnp.asarray(x), data)):
                masks[k] |= onp.asarray(dg) != 0.0
        self._keep, jr, jc = [], [], []
        row = 0
        for k, grp in enumerate(self.groups):
            r, c = onp.nonzero(masks[k])
            self._keep.append((jnp.asarray(r), jnp.asarray(c)))
            jr.append(r + row), jc.append(onp.asarray(grp.cols)[c])
            row += sizes[k]
        self._row_range = [(sum(sizes[:k]), sum(sizes[:k + 1])) for k in range(len(sizes))]
        # Hessian of the Lagrangian: lower-triangle entries of each group's (cols x cols) block that
        # are nonzero at a probe point for random multipliers; their union over the groups.
        rng = onp.random.default_rng(1)
        hblock = jax.jit(lambda x, lam, d: [
            self._group_hessian(k, x, lam[a:b], 1.0, d) for k, (a, b) in enumerate(self._row_range)])
        hmask = [onp.zeros((len(g.cols), len(g.cols)), bool) for g in self.groups]
        for x in probe_points:
            lam = rng.uniform(0.5, 1.5, size=sum(sizes))
            for k, H in enumerate(hblock(jnp.asarray(x), jnp.asarray(lam), data)):
                hmask[k] |= onp.asarray(H) != 0.0
        pairs = {}
        self._hess_local, self._hess_pos = [], []
        for k, grp in enumerate(self.groups):
            cols = onp.asarray(grp.cols)
            li, lj = onp.nonzero(onp.tril(hmask[k] | hmask[k].T))
            gi, gj = cols[li], cols[lj]
            lo, hi = onp.maximum(gi, gj), onp.minimum(gi, gj)
            pos = [pairs.setdefault((int(a), int(b)), len(pairs)) for a, b in zip(lo, hi)]
            self._hess_local.append((jnp.asarray(li), jnp.asarray(lj)))
            self._hess_pos.append(jnp.asarray(pos, dtype=int))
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
        return self._first(jnp.asarray(x, dtype=jnp.float64), canonical(data))

    def hessian(self, x, lam, sigma, data):
        return self._hess(jnp.asarray(x, dtype=jnp.float64), jnp.asarray(lam, dtype=jnp.float64),
                          jnp.asarray(sigma, dtype=jnp.float64), canonical(data))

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
