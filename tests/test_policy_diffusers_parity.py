"""Diffusion Policy's noise schedule and DDIM sampler (``policy/diffusion.py``) against diffusers' PyTorch
schedulers, configured as Diffusion Policy configures them. Needs ``torch`` and ``diffusers`` (the
``parity`` extra); skipped without them. The weight EMA is Diffusion Policy's own class, not diffusers'
(whose ``EMAModel`` counts its steps one ahead), so it is tested against its formula in ``test_policy_math``."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")
schedulers = pytest.importorskip("diffusers.schedulers")

from fgcltp_jax.policy import diffusion  # noqa: E402

DP_SCHEDULER = dict(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True, prediction_type="epsilon")


def test_the_schedule_and_add_noise_equal_diffusers_ddpm():
    ddpm = schedulers.DDPMScheduler(**DP_SCHEDULER, variance_type="fixed_small")
    np.testing.assert_array_equal(diffusion.betas(), ddpm.betas.numpy())
    # The float32 cumulative products round alike to within an ulp or two (torch and numpy order it differently).
    np.testing.assert_allclose(diffusion.ALPHAS_CUMPROD, ddpm.alphas_cumprod.numpy(), rtol=1e-6, atol=0)
    rng = np.random.default_rng(0)
    x0, noise = rng.normal(size=(2, 64, 16, 10)).astype(np.float32)
    t = rng.integers(0, 100, 64)
    theirs = ddpm.add_noise(torch.from_numpy(x0), torch.from_numpy(noise), torch.from_numpy(t)).numpy()
    np.testing.assert_allclose(np.asarray(diffusion.add_noise(jnp.asarray(x0), jnp.asarray(noise), jnp.asarray(t))), theirs,
                               rtol=1e-6, atol=1e-6)


def test_ddim_sampling_equals_diffusers_ddim_step_by_step():
    ddim = schedulers.DDIMScheduler(**DP_SCHEDULER, set_alpha_to_one=True, steps_offset=0)
    ddim.set_timesteps(diffusion.NUM_INFERENCE_STEPS)
    np.testing.assert_array_equal(diffusion.ddim_timesteps(), ddim.timesteps.numpy())
    rng = np.random.default_rng(1)
    w = rng.normal(0, 0.5, (10, 10)).astype(np.float32)

    def eps(x, t):  # a fixed, time-dependent stand-in for the network; large enough that x0 is clipped
        return np.tanh(x @ w + np.asarray(t, np.float32).reshape(-1, 1, 1) / 50.0)

    noise = rng.normal(0, 1.5, (8, 16, 10)).astype(np.float32)
    x = torch.from_numpy(noise)
    for t in ddim.timesteps:
        e = torch.from_numpy(eps(x.numpy(), np.full(8, int(t))))
        x = ddim.step(e, t, x, eta=0.0).prev_sample
    ours = diffusion.ddim_sample(lambda z, t: jnp.tanh(z @ w + t.astype(jnp.float32)[:, None, None] / 50.0), jnp.asarray(noise))
    np.testing.assert_allclose(np.asarray(ours), x.numpy(), rtol=1e-5, atol=1e-5)
    assert np.abs(x.numpy()).max() <= 1.0 + 1e-6  # the last step returns the clipped x0
