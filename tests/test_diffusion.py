"""The DDPM core: schedules against diffusers' reference implementation, noising, the reverse step, and DDIM."""

import numpy as np
import pytest
import torch as th

from sb3_coql.common.diffusion import DiffusionSchedule, NoisePredictionNetwork

diffusers = pytest.importorskip("diffusers")


@pytest.mark.parametrize(
    ("ours", "theirs", "n_steps"),
    [
        ("linear", {"beta_schedule": "linear", "beta_start": 1e-4, "beta_end": 2e-2}, 100),
        ("cosine", {"beta_schedule": "squaredcos_cap_v2"}, 50),
    ],
)
def test_schedule_matches_diffusers(ours, theirs, n_steps):
    schedule = DiffusionSchedule(n_steps, ours)
    reference = diffusers.DDPMScheduler(num_train_timesteps=n_steps, **theirs)
    # Our tables put the clean action at index 0; diffusers' step k is our step k + 1.
    np.testing.assert_allclose(schedule.betas[1:].numpy(), reference.betas.numpy(), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(
        schedule.alphas_cumprod[1:].numpy(), reference.alphas_cumprod.numpy(), rtol=1e-4, atol=1e-7
    )


def test_reverse_step_matches_diffusers():
    """Same clean-action estimate and posterior variance at every step, and the same last step (no noise)."""
    n_steps = 100
    schedule = DiffusionSchedule(n_steps, "linear", clip_denoised=False)
    reference = diffusers.DDPMScheduler(num_train_timesteps=n_steps, beta_start=1e-4, beta_end=2e-2, clip_sample=False)
    generator = th.Generator().manual_seed(0)
    sample, model_output = th.randn(4, 3, generator=generator), th.randn(4, 3, generator=generator)
    for step in range(1, n_steps + 1):
        t = th.full((4,), step)
        theirs = reference.step(model_output, step - 1, sample)
        th.testing.assert_close(schedule.predict_start_from_noise(sample, t, model_output), theirs.pred_original_sample)
        variance = reference._get_variance(step - 1) if step > 1 else th.tensor(0.0)
        th.testing.assert_close(schedule.posterior_std[step] ** 2, variance.float(), rtol=1e-4, atol=1e-8)
    last = schedule.reverse_step(sample, th.ones(4, dtype=th.long), model_output, th.randn(4, 3))
    th.testing.assert_close(last, reference.step(model_output, 0, sample).prev_sample)


@pytest.mark.parametrize("beta_schedule", ["linear", "cosine", "vp"])
def test_tables_are_consistent(beta_schedule):
    # DDPM's linear betas reach noise only in long chains (see the next test).
    schedule = DiffusionSchedule(100 if beta_schedule == "linear" else 5, beta_schedule)
    assert schedule.alphas_cumprod[0] == 1.0 and schedule.noise_levels[0] == 0.0
    assert th.all(schedule.alphas_cumprod[1:] < schedule.alphas_cumprod[:-1])
    assert schedule.posterior_std[1] == 0.0  # the last reverse step adds no noise


def test_a_chain_that_does_not_reach_noise_is_refused():
    # Linear betas from 1e-4 to 0.02 keep 95% of the signal after 5 steps: sampling from N(0, I) would start off it.
    with pytest.raises(ValueError, match=r"does not reach noise.*alpha-bar_T = 0\.95.*beta_schedule='vp'"):
        DiffusionSchedule(5, "linear")
    assert DiffusionSchedule(5, "vp").alphas_cumprod[-1] < 0.01
    assert DiffusionSchedule(1000, "linear").alphas_cumprod[-1] < 0.01


def test_q_sample_at_zero_is_the_clean_action():
    schedule = DiffusionSchedule(10)
    clean, noise = th.rand(8, 2) * 2 - 1, th.randn(8, 2)
    assert th.equal(schedule.q_sample(clean, th.zeros(8, dtype=th.long), noise), clean)


def test_perfect_noise_prediction_recovers_the_clean_action():
    """predict_start_from_noise inverts q_sample at every step when the noise is known."""
    schedule = DiffusionSchedule(100, "cosine", clip_denoised=False)
    clean, noise = th.rand(64, 3) * 2 - 1, th.randn(64, 3)
    t = th.randint(1, 101, (64,))
    recovered = schedule.predict_start_from_noise(schedule.q_sample(clean, t, noise), t, noise)
    th.testing.assert_close(recovered, clean, rtol=1e-3, atol=1e-3)


def test_sampling_with_an_oracle_denoiser_reaches_the_target():
    """A denoiser that knows x_0 = target drives the full chain to the target, for any T."""
    target = th.tensor([[0.3, -0.7]])

    class Oracle(NoisePredictionNetwork):
        def forward(self, noisy_action, t, features):
            return (noisy_action - schedule._gather(schedule.sqrt_alphas_cumprod, t, noisy_action) * target) / (
                schedule._gather(schedule.sqrt_one_minus_alphas_cumprod, t, noisy_action)
            )

    for n_steps in (1, 5, 50):
        schedule = DiffusionSchedule(n_steps)
        oracle = Oracle(2, 1, [8])
        samples = schedule.sample(oracle, th.zeros(16, 1), 2, th.Generator().manual_seed(0))
        th.testing.assert_close(samples, target.expand(16, 2), rtol=1e-4, atol=1e-4)


def test_ddim_recovers_the_action_an_exact_denoiser_implies():
    """With the true noise of a fixed clean action, every DDIM step re-noises the same x_0: it lands on it."""
    schedule = DiffusionSchedule(50, "vp")
    clean = th.tensor([[0.3, -0.7]])

    def exact_denoiser(noisy, t, _features):
        return (noisy - schedule.sqrt_alphas_cumprod[t, None] * clean) / schedule.sqrt_one_minus_alphas_cumprod[t, None]

    sampled = schedule.sample(exact_denoiser, th.zeros(6, 2), 2, n_inference_steps=7)
    th.testing.assert_close(sampled, clean.expand(6, 2))


def test_invalid_schedule_arguments_are_named():
    with pytest.raises(ValueError, match="n_diffusion_steps must be between 1 and 1000"):
        DiffusionSchedule(0)
    with pytest.raises(ValueError, match="Unknown beta_schedule 'quadratic'"):
        DiffusionSchedule(5, "quadratic")
