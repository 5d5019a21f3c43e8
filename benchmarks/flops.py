"""Matrix-multiply FLOPs of a JAX function, counted from its jaxpr (backend-independent).

MFU divides these model FLOPs by time and peak. XLA's own cost analysis is no good for that on GPU:
it leaves out the products it hands to cuBLAS / cuDNN as custom calls, and what it hands over depends
on the compile (docs/results.md). Counted: ``dot_general`` (2 x batch x M x N x K) and
``conv_general_dilated`` (2 x output elements x kernel window x input channels per group), through
every nested jaxpr: jit, custom_jvp / custom_vjp, remat, ``cond`` (its costliest branch), ``scan``
(times its length) and ``while`` (once: its trip count is not known statically, so loops of
products are undercounted; the pretraining step has none). Elementwise work is not counted, as in
the usual MFU definition.
"""

from __future__ import annotations

import math

import jax
from jax.extend import core as jax_core


def _dot_flops(eqn) -> int:
    lhs, rhs = (v.aval.shape for v in eqn.invars[:2])
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    batch = math.prod(lhs[d] for d in lb)
    contract = math.prod(lhs[d] for d in lc)
    m = math.prod(s for d, s in enumerate(lhs) if d not in lc and d not in lb)
    n = math.prod(s for d, s in enumerate(rhs) if d not in rc and d not in rb)
    return 2 * batch * m * n * contract


def _conv_flops(eqn) -> int:
    out = eqn.outvars[0].aval.shape
    rhs = eqn.invars[1].aval.shape
    dn = eqn.params["dimension_numbers"]
    spec = dn.rhs_spec  # (out feature dim, in feature dim, spatial dims...)
    window = math.prod(rhs[d] for d in spec[2:])
    in_per_group = rhs[spec[1]]
    return 2 * math.prod(out) * window * in_per_group


def _sub_jaxprs(eqn):
    for value in eqn.params.values():
        items = value if isinstance(value, (tuple, list)) else (value,)
        for item in items:
            if isinstance(item, jax_core.ClosedJaxpr):
                yield item.jaxpr
            elif isinstance(item, jax_core.Jaxpr):
                yield item


def jaxpr_flops(jaxpr) -> int:
    total = 0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            total += _dot_flops(eqn)
        elif name == "conv_general_dilated":
            total += _conv_flops(eqn)
        elif name == "cond":
            total += max(jaxpr_flops(b.jaxpr) for b in eqn.params["branches"])
        elif name == "scan":
            total += eqn.params["length"] * jaxpr_flops(eqn.params["jaxpr"].jaxpr)
        else:
            total += sum(jaxpr_flops(sub) for sub in _sub_jaxprs(eqn))
    return total


def matmul_flops(fn, *args) -> int:
    """Matrix-multiply FLOPs of one call of ``fn(*args)`` (traced, not run)."""
    return jaxpr_flops(jax.make_jaxpr(fn)(*args).jaxpr)
