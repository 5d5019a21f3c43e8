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


def test_kernel_summary_kinds_and_busy_time():
    from benchmarks.kernels import busy_ns, kernel_kind, profile, summarise

    assert kernel_kind("sm90_xmma_gemm_bf16bf16_bf16f32_f32_tn_n_tilesize128x128x64") == "matmul"
    assert kernel_kind("nvjet_tst_128x64_64x6_1x1_h_bz_coopA_TNN") == "matmul"
    assert kernel_kind("cudnn_generated_fort_native_sdpa_sm90_flash_fprop") == "attention"
    assert kernel_kind("loop_add_fusion_3") == "other" and kernel_kind("input_reduce_fusion") == "other"
    assert kernel_kind("loop_convert_multiply_fusion_30") == "other"  # "convert" is no convolution
    assert busy_ns([(0, 10), (5, 12), (20, 25), (21, 22)]) == 17
    s = summarise([("gemm_a", 0, 10), ("loop_fusion", 10, 4), ("gemm_a", 20, 6)], wall_ns=30, steps=2)
    assert s["by_kind_ms"] == {"matmul": 8e-6, "other": 2e-6} and s["busy_ms"] == 10e-6 and s["kernels"] == 1.5
    assert s["top"][0][:2] == ("gemm_a", 8e-6)
    out = profile(jax.jit(lambda x: jnp.sin(x) @ x), jnp.ones((64, 64)), steps=2)
    assert out["device_plane"] == (jax.default_backend() == "gpu")
