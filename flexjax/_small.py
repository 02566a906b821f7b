"""Contractions of tiny arrays as broadcast-multiply-sum rather than ``dot_general``.

Under ``vmap`` a 3 × 3 rotation product or the n × n mass-matrix sum becomes a batched
``dot_general``; on a GPU XLA gives each one its own GEMM kernel, which for matrices this small
is mostly launch and tile overhead (on the H200 at batch 4,096 five such kernels took 52 % of a
3-stage step's device time, ``benchmarks/bench_newton_solver.py --profile``). Written as
elementwise products and a reduction, XLA fuses them with their neighbours instead.

On the CPU the opposite holds: XLA's small dots beat the broadcast form 1.4-3× at batch 64
(this 2-core Xeon). ``SMALL_DOTS``, read at trace time: "dot" (``jnp.einsum`` and ``@``),
"elementwise", or "auto" (elementwise when the default backend is a GPU, dot otherwise).
Benchmarks set it to measure the forms in one process.
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp

SMALL_DOTS = "dot"


@contextlib.contextmanager
def dots(form: str):
    """:data:`SMALL_DOTS` set to ``form`` while tracing inside the block (then restored)."""
    global SMALL_DOTS
    if form not in ("dot", "elementwise", "auto"):
        raise ValueError(f"small-dot form must be 'dot', 'elementwise' or 'auto', got {form!r}")
    saved, SMALL_DOTS = SMALL_DOTS, form
    try:
        yield
    finally:
        SMALL_DOTS = saved


def _elementwise() -> bool:
    if SMALL_DOTS == "auto":
        return jax.default_backend() == "gpu"
    return SMALL_DOTS == "elementwise"


def einsum(spec: str, *ops: jax.Array) -> jax.Array:
    """``jnp.einsum(spec, *ops)`` for explicit specs ("ij,j->i"), no ellipsis, no repeated
    index within one operand; as one broadcast product and a sum where :data:`SMALL_DOTS` says."""
    if not _elementwise():
        return jnp.einsum(spec, *ops)
    ins, out = spec.replace(" ", "").split("->")
    terms = ins.split(",")
    if len(terms) != len(ops):
        raise ValueError(f"einsum spec {spec!r} names {len(terms)} operands, got {len(ops)}")
    order = list(out) + [c for c in dict.fromkeys("".join(terms)) if c not in out]
    prod = None
    for term, op in zip(terms, ops):
        op = jnp.asarray(op)
        if op.ndim != len(term):
            raise ValueError(f"einsum operand {term!r} has {op.ndim} dims")
        perm = sorted(range(len(term)), key=lambda i: order.index(term[i]))
        shape = [op.shape[term.index(c)] if c in term else 1 for c in order]
        x = jnp.transpose(op, perm).reshape(shape)
        prod = x if prod is None else prod * x
    return prod.sum(axis=tuple(range(len(out), len(order)))) if len(order) > len(out) else prod


def matmul(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a @ b`` for a (i, j) or (j,) and b (j, k) or (j,), through :func:`einsum`."""
    a, b = jnp.asarray(a), jnp.asarray(b)
    if not _elementwise():
        return a @ b
    if a.ndim not in (1, 2) or b.ndim not in (1, 2):
        raise ValueError("matmul takes vectors and matrices")
    sa = "ij" if a.ndim == 2 else "j"
    sb = "jk" if b.ndim == 2 else "j"
    so = ("i" if a.ndim == 2 else "") + ("k" if b.ndim == 2 else "")
    return einsum(f"{sa},{sb}->{so}", a, b)
