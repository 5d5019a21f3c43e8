"""The jaxpr FLOP counter behind the benchmarks' MFU (benchmarks/flops.py)."""

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.flops import matmul_flops


def test_counts_products_through_nested_jaxprs():
    a, b = jnp.ones((8, 16, 32)), jnp.ones((32, 64))
    one = 2 * 8 * 16 * 32 * 64
    assert matmul_flops(lambda a, b: a @ b, a, b) == one
    assert matmul_flops(jax.jit(lambda a, b: a @ b), a, b) == one
    # batched dot: batch 8, (16 x 32) @ (32 x 4)
    c = jnp.ones((8, 32, 4))
    assert matmul_flops(lambda a, c: jnp.einsum("bij,bjk->bik", a, c), a, c) == 2 * 8 * 16 * 32 * 4

    def scanned(a, b):
        return jax.lax.scan(lambda x, _: (x, x @ b), a, None, length=5)[1]

    assert matmul_flops(scanned, a, b) == 5 * one
    assert matmul_flops(lambda p, a, b: jax.lax.cond(p, lambda: (a @ b).sum(), lambda: a.sum()), True, a, b) == one
    # a gradient doubles the forward's product (one for each operand)
    assert matmul_flops(jax.grad(lambda a, b: (a @ b).sum(), argnums=(0, 1)), a, b) == 3 * one


def test_counts_convolutions():
    x = jnp.ones((2, 3, 32, 32))  # NCHW
    w = jnp.ones((16, 3, 4, 4))   # OIHW, stride 4: an 8 x 8 patch embedding
    conv = lambda x, w: jax.lax.conv_general_dilated(x, w, (4, 4), "VALID")  # noqa: E731
    assert matmul_flops(conv, x, w) == 2 * (2 * 16 * 8 * 8) * (4 * 4) * 3
    np.testing.assert_equal(conv(x, w).shape, (2, 16, 8, 8))
