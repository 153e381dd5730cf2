"""Functions with a hand-written derivative rule in their variable and JAX's own in their constants."""

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero


def _is_zero(t) -> bool:
    return isinstance(t, SymbolicZero)


def variable_rule(plain, tangent, static: int = 0):
    """f(*fixed, x, *consts) = plain(*fixed, x, *consts) whose JVP in x is tangent(out, x, tx, *fixed,
    *consts), out = f at the point (the rule written in f's own outputs, so every higher derivative
    uses it again), and in the consts JAX's own through `plain` (exact, for sensitivities in data).
    `static`: how many leading arguments (`fixed`) are hashable and never differentiated."""
    f = jax.custom_jvp(plain, nondiff_argnums=tuple(range(static)))

    def jvp(*args):
        fixed, (primals, tangents) = args[:static], args[static:]
        x, consts, tx, tconsts = primals[0], primals[1:], tangents[0], tangents[1:]
        out = f(*fixed, *primals)
        dout = jax.tree_util.tree_map(jnp.zeros_like, out) if _is_zero(tx) else tangent(out, x, tx, *fixed, *consts)
        if not all(_is_zero(t) for t in jax.tree_util.tree_leaves(tconsts, is_leaf=_is_zero)):
            dense = jax.tree_util.tree_map(lambda t, c: jnp.zeros_like(c) if _is_zero(t) else t, tconsts, consts,
                                           is_leaf=_is_zero)
            extra = jax.jvp(lambda *c: plain(*fixed, x, *c), consts, dense)[1]
            dout = jax.tree_util.tree_map(jnp.add, dout, extra)
        return out, dout

    f.defjvp(jvp, symbolic_zeros=True)
    return f
