"""The rolling scheduler against the equations in its module docstring, and an oracle-driven sampling loop."""

from __future__ import annotations

import math

import pytest
import torch

from lerobot_rdp.rolling_scheduler import RollingDiffusionScheduler

W = 8


def test_endpoint_table():
    s = RollingDiffusionScheduler(W)
    w = torch.arange(W, dtype=torch.float32)
    torch.testing.assert_close(s.rolling_times(torch.tensor(1.0)), (w + 1) / W)
    torch.testing.assert_close(s.rolling_times(torch.tensor(0.0)), w / W)
    torch.testing.assert_close(s.init_times(torch.tensor(1.0)), torch.ones(W))
    torch.testing.assert_close(s.init_times(torch.tensor(0.0)), w / W)


@pytest.mark.parametrize("steps", [1, 3])
def test_phases_connect_exactly(steps):
    s = RollingDiffusionScheduler(W, num_inference_steps=steps, num_init_steps=5)
    assert torch.equal(s.init_schedule[0], torch.ones(W))  # init starts from pure noise
    assert torch.equal(s.init_schedule[-1], s.rolling_schedule[-1])  # ... and ends where rolling ends
    assert s.rolling_schedule[-1][0] == 0.0  # a_0 is exactly clean
    # After the shift, the window is back at rolling t = 1: dropping token 0 and appending tau = 1.
    shifted = torch.cat([s.rolling_schedule[-1][1:], torch.ones(1)])
    assert torch.equal(shifted, s.rolling_schedule[0])
    assert s.init_schedule.shape == (6, W) and s.rolling_schedule.shape == (steps + 1, W)


@pytest.mark.parametrize("steps,k_init", [(2, 3), (3, 5), (4, 16)])
def test_every_row_of_both_phases_sits_on_its_equation(steps, k_init):
    """Row k of each phase is the window's times at t_k = 1 - k / steps, written out from eq. 7
    (rolling, tau_w = (w + t) / W) and eq. 8 (init, tau_w = clip(w / W + t, 0, 1)); the intermediate rows
    are what S > 1 and the init phase feed the network, so none may drift off the equations."""
    s = RollingDiffusionScheduler(W, num_inference_steps=steps, num_init_steps=k_init)
    for k in range(steps + 1):
        t = 1 - k / steps
        want = torch.tensor([(w + t) / W for w in range(W)])
        torch.testing.assert_close(s.rolling_schedule[k], want, rtol=0, atol=1e-6)
        if k < steps:
            torch.testing.assert_close(s.rolling_steps[k].tau_from, want, rtol=0, atol=1e-6)
    for k in range(k_init + 1):
        t = 1 - k / k_init
        want = torch.tensor([min(max(w / W + t, 0.0), 1.0) for w in range(W)])
        torch.testing.assert_close(s.init_schedule[k], want, rtol=0, atol=1e-6)
        if k > 0:
            torch.testing.assert_close(s.init_steps[k - 1].tau_to, want, rtol=0, atol=1e-6)


def test_times_monotone_and_decreasing_in_t():
    s = RollingDiffusionScheduler(W)
    t = torch.rand(500)
    for times in (s.rolling_times(t), s.init_times(t), s.sample_training_times(500, 0.5)):
        assert (times[:, 1:] >= times[:, :-1]).all()  # tau_w <= tau_{w+1}
        assert ((times >= 0) & (times <= 1)).all()
    for schedule in (s.rolling_schedule, s.init_schedule):
        assert (schedule[1:] <= schedule[:-1]).all()  # every step moves toward clean


def test_training_time_mix():
    s = RollingDiffusionScheduler(W)
    torch.manual_seed(0)
    rolling = s.sample_training_times(256, p_init=0.0)
    torch.testing.assert_close(rolling[:, 1:] - rolling[:, :-1], torch.full((256, W - 1), 1 / W))
    init = s.sample_training_times(256, p_init=1.0)
    torch.testing.assert_close(init, s.init_times(init[:, 0]))  # eq. 8 with t = tau_0
    # An init window with t <= 1/W equals a rolling one, so only tau_0 > 1/W tells them apart:
    # that happens with probability p_init * (1 - 1/W) = 0.2625 here.
    mixed = s.sample_training_times(4000, p_init=0.3)
    assert 0.23 < (mixed[:, 0] > 1 / W).float().mean() < 0.30


@pytest.mark.parametrize("steps,k_init", [(1, W), (3, 2)])
def test_training_at_inference_times(steps, k_init):
    """Every drawn row is one a network evaluation starts from, each of them is drawn, and init rows come
    with probability p_init."""
    s = RollingDiffusionScheduler(W, num_inference_steps=steps, num_init_steps=k_init)
    torch.manual_seed(0)
    drawn = s.sample_training_times(4000, p_init=0.25, at_inference_times=True)
    rolling, init = s.rolling_schedule[:-1], s.init_schedule[:-1]
    is_rolling = (drawn[:, None] == rolling[None]).all(-1)  # (N, steps)
    is_init = (drawn[:, None] == init[None]).all(-1)
    assert (is_rolling.any(1) | is_init.any(1)).all()
    assert is_rolling.any(0).all() and is_init.any(0).all()
    # The init phase's first rows differ from every rolling row: count those draws.
    only_init = is_init.any(1) & ~is_rolling.any(1)
    share_distinct = (~(init[:, None] == rolling[None]).all(-1).any(1)).float().mean()
    assert abs(only_init.float().mean() - 0.25 * share_distinct) < 0.03


@pytest.mark.parametrize("schedule", ["cosine", "squaredcos_cap_v2"])
def test_add_noise_per_token(schedule):
    s = RollingDiffusionScheduler(W, noise_schedule=schedule)
    x, eps = torch.randn(2, W, 3), torch.randn(2, W, 3)
    tau = s.rolling_times(torch.tensor([0.0, 0.5]))
    noisy = s.add_noise(x, eps, tau)
    alpha, sigma = s.alpha_sigma(tau)
    torch.testing.assert_close(alpha**2 + sigma**2, torch.ones_like(alpha))
    torch.testing.assert_close(noisy, alpha[..., None] * x + sigma[..., None] * eps)
    assert torch.equal(noisy[0, 0], x[0, 0])  # tau = 0: untouched
    if schedule == "cosine":
        assert torch.equal(s.add_noise(x, eps, torch.ones(2, W)), eps)  # tau = 1: pure noise
    else:
        assert 0 < s.alpha_sigma(torch.ones(1))[0].item() < 0.05  # capped: alpha(1) > 0


@pytest.mark.parametrize("schedule", ["cosine", "squaredcos_cap_v2"])
def test_noise_shift_divides_snr(schedule):
    base = RollingDiffusionScheduler(W, noise_schedule=schedule)
    shifted = RollingDiffusionScheduler(W, noise_schedule=schedule, noise_shift=2.0)
    tau = torch.linspace(0.0, 1.0, 33)
    (a0, s0), (a1, s1) = base.alpha_sigma(tau), shifted.alpha_sigma(tau)
    torch.testing.assert_close(a1**2 + s1**2, torch.ones_like(a1))
    inner = slice(1, -1) if schedule == "cosine" else slice(1, None)  # where the SNR is finite and > 0
    torch.testing.assert_close((a1 / s1)[inner] ** 2, (a0 / s0)[inner] ** 2 / 4.0, rtol=1e-4, atol=0)
    assert a1[0] == 1 and s1[0] == 0  # tau = 0 stays clean
    if schedule == "cosine":
        assert a1[-1] == 0 and s1[-1] == 1  # tau = 1 stays pure noise
    assert (s1[1:-1] > s0[1:-1]).all()  # more noise at every inner time
    # The unshifted schedule is bit for bit the one before the option.
    unshifted = RollingDiffusionScheduler(W, noise_schedule=schedule, noise_shift=1.0)
    assert torch.equal(unshifted.alpha_sigma(tau)[1], s0)
    with pytest.raises(ValueError, match="noise_shift"):
        RollingDiffusionScheduler(W, noise_shift=-1.0)


def test_step_leaves_unchanged_tokens_bit_exact():
    s = RollingDiffusionScheduler(W, prediction_type="v_prediction")
    x = torch.randn(2, W, 3)
    tau_from = torch.tensor([0.0, 0.3, 0.5, 1.0, 1.0, 0.7, 0.0, 1.0]).expand(2, W)
    tau_to = torch.tensor([0.0, 0.2, 0.5, 1.0, 0.9, 0.1, 0.0, 1.0])
    out = s.step(torch.randn(2, W, 3), tau_from, tau_to, x).prev_sample
    same = tau_from[0] == tau_to
    assert torch.equal(out[:, same], x[:, same])
    assert not torch.isclose(out[:, ~same], x[:, ~same]).all()


def test_epsilon_with_plain_cosine_is_refused():
    with pytest.raises(ValueError, match="alpha\\(1\\) = 0"):
        RollingDiffusionScheduler(W, noise_schedule="cosine", prediction_type="epsilon")
    with pytest.raises(ValueError, match="num_inference_steps"):
        RollingDiffusionScheduler(W, num_inference_steps=0)


def oracle_output(s: RollingDiffusionScheduler, x0: torch.Tensor, sample: torch.Tensor, tau: torch.Tensor):
    """What a perfect denoiser predicts, given the true clean window ``x0``."""
    alpha, sigma = (v[..., None] for v in s.alpha_sigma(tau))
    eps = torch.where(sigma > 0, (sample - alpha * x0) / sigma.clamp_min(1e-12), torch.zeros_like(x0))
    return {"sample": x0, "epsilon": eps, "v_prediction": alpha * eps - sigma * x0}[s.prediction_type]


@pytest.mark.parametrize(
    "schedule,prediction,steps,k_init,shift",
    [
        ("cosine", "sample", 1, W, 1.0),
        ("cosine", "sample", 1, W, 2.0),
        ("cosine", "v_prediction", 2, 3, 1.0),
        ("squaredcos_cap_v2", "epsilon", 1, 5, 1.0),
        ("squaredcos_cap_v2", "sample", 3, 1, 3.0),
    ],
)
def test_oracle_loop_reproduces_trajectory(schedule, prediction, steps, k_init, shift):
    """Init + rolling driven by a perfect denoiser emit the known trajectory, and every window the
    denoiser sees lies exactly at ``alpha(tau) x0 + sigma(tau) eps`` for the noise drawn for that
    token: an index or time off by one breaks both."""
    s = RollingDiffusionScheduler(W, noise_schedule=schedule, prediction_type=prediction,
                                  num_inference_steps=steps, num_init_steps=k_init, noise_shift=shift)
    n_actions, batch, dim = 40, 2, 2
    g = torch.Generator().manual_seed(0)
    t = torch.linspace(0, 4 * math.pi, n_actions + W)
    traj = torch.stack([0.8 * torch.sin(t), 0.6 * torch.cos(0.5 * t)], -1).expand(batch, -1, -1)
    noise = torch.randn(batch, n_actions + W, dim, generator=g)  # the noise of each absolute token
    # The exact tau = 1 state (alpha(1) > 0 under squaredcos_cap_v2), so the check below can be tight.
    at_one = s.add_noise(traj, noise, torch.ones(batch, n_actions + W))

    def denoise(window, schedule_rows, k):
        for tau_from, tau_to in zip(schedule_rows[:-1], schedule_rows[1:], strict=True):
            tau = tau_from.expand(batch, W)
            x0, eps = traj[:, k : k + W], noise[:, k : k + W]
            torch.testing.assert_close(window, s.add_noise(x0, eps, tau), atol=2e-4, rtol=0)
            window = s.step(oracle_output(s, x0, window, tau), tau, tau_to, window).prev_sample
        return window

    window = denoise(at_one[:, :W].clone(), s.init_schedule, 0)
    emitted = []
    for k in range(n_actions):
        if k > 0:
            window = denoise(window, s.rolling_schedule, k)
        action, window = s.shift(window, at_one[:, k + W])
        emitted.append(action)
    torch.testing.assert_close(torch.stack(emitted, 1), traj[:, :n_actions], atol=1e-4, rtol=0)


def textbook_estimates(s: RollingDiffusionScheduler, output: torch.Tensor, sample: torch.Tensor,
                       tau: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(x0_hat, eps_hat)`` from ``sample = alpha x0 + sigma eps`` and the prediction target, the clean
    estimate clipped as in diffusers' DDIM step (eps from the unclipped one)."""
    alpha, sigma = (v[..., None] for v in s.alpha_sigma(tau))
    if s.prediction_type == "epsilon":
        eps = output
        x0 = (sample - sigma * eps) / alpha
    elif s.prediction_type == "v_prediction":
        x0, eps = alpha * sample - sigma * output, sigma * sample + alpha * output
    else:
        x0 = output
        eps = torch.where(sigma > 0, (sample - alpha * x0) / sigma.clamp(min=1e-12), torch.zeros_like(x0))
    if s.clip_sample:
        x0 = x0.clamp(-s.clip_sample_range, s.clip_sample_range)
    return x0, eps


@pytest.mark.parametrize("schedule,prediction", [("cosine", "sample"), ("cosine", "v_prediction"),
                                                 ("squaredcos_cap_v2", "epsilon")])
def test_precomputed_steps_equal_the_general_step(schedule, prediction):
    """The policy steps with ``rolling_steps`` / ``init_steps``, computed once in set_timesteps and folded
    into per-token scales; they must give what ``step`` computes from the time rows, and the DDIM update
    written out from the clean and noise estimates."""
    s = RollingDiffusionScheduler(W, noise_schedule=schedule, prediction_type=prediction,
                                  num_inference_steps=2, num_init_steps=5)
    for rows, steps in ((s.rolling_schedule, s.rolling_steps), (s.init_schedule, s.init_steps)):
        assert len(steps) == len(rows) - 1
        for k, c in enumerate(steps):
            x, out = torch.randn(3, W, 2), torch.randn(3, W, 2)
            want = s.step(out, rows[k].expand(3, -1), rows[k + 1], x)
            got = s.step_with(out, c, x)
            torch.testing.assert_close(got.prev_sample, want.prev_sample, rtol=1e-6, atol=1e-6)
            # The folded scales against the textbook DDIM update, written out here.
            x0, eps = textbook_estimates(s, out, x, rows[k].expand(3, -1))
            alpha_to, sigma_to = (v[..., None] for v in s.alpha_sigma(rows[k + 1].expand(3, -1)))
            ddim = torch.where(c.moving, alpha_to * x0 + sigma_to * eps, x)
            torch.testing.assert_close(got.prev_sample, ddim, rtol=1e-5, atol=1e-5)
            torch.testing.assert_close(got.pred_original_sample, x0, rtol=1e-5, atol=1e-5)
            still = ~c.moving[:, 0]
            assert torch.equal(got.prev_sample[:, still], x[:, still])  # unmoved tokens: bit for bit
            assert c.key == tuple(rows[k].tolist())  # the host-side key of the row
    s.set_timesteps(3, 4)  # new times, new coefficients
    assert len(s.rolling_steps) == 3 and len(s.init_steps) == 4
    assert s.to("cpu") is s and s.device == torch.device("cpu")
    assert s.rolling_steps[0].key == tuple(s.rolling_schedule[0].tolist())  # to() keeps the keys
