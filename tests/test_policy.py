"""RollingDiffusionPolicy: evaluation counts, the sampling loop, checkpoints, determinism, learning."""

from __future__ import annotations

import copy
import itertools

import pytest
import torch
from conftest import image_features, keypoint_obs, small_config, training_batch
from torch import nn

from lerobot_rdp import RollingDiffusionPolicy


def count_evals(policy: RollingDiffusionPolicy) -> list[int]:
    calls = [0]
    policy.model.denoiser.register_forward_hook(lambda *_: calls.__setitem__(0, calls[0] + 1))
    return calls


@pytest.mark.parametrize("steps,k_init", [(1, 8), (3, 5)])
def test_network_evaluations_per_action(steps, k_init):
    policy = RollingDiffusionPolicy(small_config(num_inference_steps=steps, num_init_steps=k_init)).eval()
    calls = count_evals(policy)
    obs = keypoint_obs(3)
    assert policy.select_action(obs).shape == (3, 2)
    assert calls[0] == k_init  # first call after reset(): the init phase only (a_0 is clean after it)
    for _ in range(20):
        before = calls[0]
        policy.select_action(obs)
        assert calls[0] - before == steps  # steady state: S per action, batched over environments
    policy.reset()
    before = calls[0]
    policy.select_action(obs)
    assert calls[0] - before == k_init


def test_chunk_rolls_the_window():
    policy = RollingDiffusionPolicy(small_config(n_action_steps=4, num_init_steps=6)).eval()
    calls = count_evals(policy)
    chunk = policy.predict_action_chunk(keypoint_obs(2))
    assert chunk.shape == (2, 4, 2)
    assert calls[0] == 6 + 3  # init (emits the first action), then S = 1 for each of the other 3
    policy.predict_action_chunk(keypoint_obs(2))
    assert calls[0] == 9 + 4


class StandInDenoiser(nn.Module):
    """The denoiser's interface with no time embedding of its own (``forward`` reads ``tau``)."""

    def __init__(self):
        super().__init__()
        self.time_embed = nn.Linear(1, 1)

    def embed_time(self, tau):
        return None


class OracleDenoiser(StandInDenoiser):
    """Knows the true trajectory; checks that every window it sees sits on one noise path per token."""

    def __init__(self, policy: RollingDiffusionPolicy, traj: torch.Tensor):
        super().__init__()
        self.policy, self.traj, self.calls, self.noise = policy, traj, 0, {}

    def forward(self, sample, tau, cond, time_emb=None):
        cfg = self.policy.config
        rolling = (self.calls - cfg.num_init_steps) // cfg.num_inference_steps
        k = 0 if self.calls < cfg.num_init_steps else 1 + rolling
        self.calls += 1
        x0 = self.traj[:, k : k + cfg.horizon]
        alpha, sigma = (v[..., None] for v in self.policy.model.scheduler.alpha_sigma(tau))
        eps = torch.where(sigma > 0, (sample - alpha * x0) / sigma.clamp_min(1e-12), torch.zeros_like(x0))
        for w in range(cfg.horizon):
            if tau[0, w] > 0:  # the noise implied for absolute token k + w never changes
                seen = self.noise.setdefault(k + w, eps[:, w])
                torch.testing.assert_close(eps[:, w], seen, atol=1e-4, rtol=0)
        return {"sample": x0, "v_prediction": alpha * eps - sigma * x0}[cfg.prediction_type]


@pytest.mark.parametrize("prediction,steps", [("sample", 1), ("v_prediction", 2)])
def test_policy_loop_with_oracle_reproduces_trajectory(prediction, steps):
    policy = RollingDiffusionPolicy(small_config(prediction_type=prediction,
                                                 num_inference_steps=steps)).eval()
    n = 30
    t = torch.linspace(0, 6, n + policy.config.horizon)
    traj = torch.stack([0.9 * torch.sin(t), 0.5 * torch.cos(t)], -1).expand(2, -1, -1)
    policy.model.denoiser = OracleDenoiser(policy, traj)
    actions = torch.stack([policy.select_action(keypoint_obs(2)) for _ in range(n)], 1)
    torch.testing.assert_close(actions, traj[:, :n], atol=1e-4, rtol=0)
    assert policy.model.denoiser.calls == policy.config.num_init_steps + (n - 1) * steps


def test_same_seed_same_actions():
    def rollout(seed):
        torch.manual_seed(seed)
        policy = RollingDiffusionPolicy(small_config()).eval()
        return torch.stack([policy.select_action(keypoint_obs(2, seed=i)) for i in range(10)])

    assert torch.equal(rollout(3), rollout(3))
    assert not torch.equal(rollout(3), rollout(4))


def test_save_load_round_trip_is_bit_exact(tmp_path):
    torch.manual_seed(0)
    policy = RollingDiffusionPolicy(small_config(inputs=image_features(),
                                                 spatial_softmax_num_keypoints=8)).eval()
    policy.save_pretrained(tmp_path)
    assert {p.name for p in tmp_path.iterdir()} == {"config.json", "model.safetensors"}  # no EMA kept yet
    loaded = RollingDiffusionPolicy.from_pretrained(tmp_path).eval()
    assert loaded.config == policy.config
    for (k, a), (k2, b) in zip(policy.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(a, b)
    obs = {"observation.image": torch.rand(2, 3, 96, 96), "observation.state": torch.rand(2, 2)}
    acts = []
    for p in (policy, loaded):
        torch.manual_seed(1)
        acts.append(torch.stack([p.select_action(obs) for _ in range(5)]))
    assert torch.equal(*acts)


@pytest.mark.parametrize("adaln_zero", [False, True])
def test_loss_falls_when_overfitting_one_batch(adaln_zero):
    torch.manual_seed(0)
    policy = RollingDiffusionPolicy(small_config(adaln_zero=adaln_zero)).train()
    batch = training_batch(16)
    opt = torch.optim.Adam(policy.get_optim_params(), lr=1e-3)
    losses = []
    for _ in range(200):
        loss, info = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < 0.5 * first, (first, last)
    per_sample, _ = policy.forward(batch, reduction="none")
    assert per_sample.shape == (16,)


class ZeroDenoiser(StandInDenoiser):
    def forward(self, sample, tau, cond, time_emb=None):
        return torch.zeros_like(sample)


def test_observation_noise_displaces_training_states_only():
    """Training shifts each sample's low-dimensional observations by one offset for all its frames;
    evaluation sees them as they are."""
    encoder = RollingDiffusionPolicy(small_config(observation_noise_std=0.5)).model.obs_encoder
    batch = training_batch(64)
    clean = torch.cat([batch["observation.state"], batch["observation.environment_state"]], dim=-1)
    encoder.eval()
    assert torch.equal(encoder(batch), clean)
    encoder.train()
    offset = encoder(batch) - clean
    assert offset.abs().min() > 0
    torch.testing.assert_close(offset[:, 0], offset[:, 1])  # the frames' motion is kept
    assert 0.4 < offset[:, 0].std().item() < 0.6
    plain = RollingDiffusionPolicy(small_config()).model.obs_encoder.train()
    assert torch.equal(plain(batch), clean)


@pytest.mark.parametrize("global_cond", [False, True])
def test_global_cond_gives_every_action_token_all_frames(global_cond):
    """With the transformer layers taken out, tokens do not mix: an action token can see the observation
    only through the global path, and then all its frames."""
    torch.manual_seed(0)
    denoiser = RollingDiffusionPolicy(small_config(global_cond=global_cond)).model.denoiser
    denoiser.encoder = nn.Identity()
    sample, tau = torch.randn(2, 8, 2), torch.rand(2, 8)
    cond = torch.randn(2, 2, 18)
    for frame in (0, 1):
        other = cond.clone()
        other[:, frame] += 1.0
        changed = not torch.equal(denoiser(sample, tau, cond), denoiser(sample, tau, other))
        assert changed == global_cond, frame


class FirstInput(nn.Module):
    def forward(self, x, *_):
        return x


def test_adaln_zero_starts_as_the_identity_and_runs_the_same_at_inference(tmp_path):
    """Zero modulation makes every layer the identity at initialisation; once trained off zero, the
    layers modulate, and the inference path (eval, no grad, inference weight layout) computes what
    training computes, and a saved checkpoint acts the same."""
    torch.manual_seed(0)
    policy = RollingDiffusionPolicy(small_config(adaln_zero=True))
    denoiser = policy.model.denoiser
    sample, tau, cond = torch.randn(2, 8, 2), torch.rand(2, 8), torch.randn(2, 2, 18)
    out = denoiser(sample, tau, cond)
    identity = copy.deepcopy(denoiser)
    identity.encoder = FirstInput()
    torch.testing.assert_close(out, identity(sample, tau, cond))

    opt = torch.optim.Adam(policy.get_optim_params(), lr=1e-2)
    for _ in range(5):
        policy.train()
        policy.forward(training_batch(8))[0].backward()
        opt.step()
        opt.zero_grad()
    assert all(layer.modulation[1].weight.abs().max() > 0 for layer in denoiser.encoder.layers)
    trained = denoiser.train()(sample, tau, cond)
    assert not torch.allclose(trained, identity(sample, tau, cond))
    with torch.no_grad():
        torch.testing.assert_close(denoiser.eval()(sample, tau, cond), trained)

    policy.eval().save_pretrained(tmp_path)
    loaded = RollingDiffusionPolicy.from_pretrained(tmp_path).eval()
    acts = []
    for p in (policy, loaded):
        torch.manual_seed(1)
        acts.append(torch.stack([p.select_action(keypoint_obs(2, seed=i)) for i in range(6)]))
    assert torch.equal(*acts)


def test_padding_and_clean_tokens_are_masked():
    """With a denoiser that predicts 0 and sample prediction, the loss is the mean of ``a^2`` over
    the tokens that are neither padding nor already clean."""
    policy = RollingDiffusionPolicy(small_config(p_init=1.0)).train()
    policy.model.denoiser = ZeroDenoiser()
    batch = {
        "observation.state": torch.rand(4, 2, 2),
        "observation.environment_state": torch.rand(4, 2, 16),
        "action": torch.rand(4, 8, 2),
        "action_is_pad": torch.zeros(4, 8, dtype=torch.bool),
    }
    batch["action_is_pad"][:, 5:] = True
    batch["action"][:, 5:] = 1e3  # garbage in the padded part must not reach the loss
    tau = torch.tensor([0.0, 0.1, 0.5, 1.0])[:, None] * torch.linspace(0, 1, 8)  # sample 0: all clean
    policy.model.scheduler.sample_training_times = lambda *args, **kwargs: tau
    loss, _ = policy.forward(batch, reduction="none")
    valid = (tau > 0) & ~batch["action_is_pad"]
    expected = [(batch["action"][i][valid[i]] ** 2).mean() if valid[i].any() else torch.tensor(0.0)
                for i in range(4)]
    torch.testing.assert_close(loss, torch.stack(expected))
    assert loss.max() < 1.0


@pytest.mark.parametrize("prediction", ["sample", "epsilon", "v_prediction"])
@pytest.mark.parametrize("gamma", [5.0, 20.0])
def test_min_snr_puts_its_capped_snr_on_the_clean_action_error(prediction, gamma):
    """Whatever the target, ``min_snr`` makes a token's loss ``min(SNR, gamma)`` times its clean-action
    error: the target's own error times the weight, divided by what that target's error is worth in
    clean-action units (1 for a sample, SNR for epsilon, SNR + 1 for v)."""
    schedule = "cosine" if prediction != "epsilon" else "squaredcos_cap_v2"
    model = RollingDiffusionPolicy(small_config(loss_weighting="min_snr", min_snr_gamma=gamma,
                                                prediction_type=prediction, noise_schedule=schedule)).model
    tau = torch.linspace(0.05, 0.95, 19)[None]
    alpha, sigma = model.scheduler.alpha_sigma(tau)
    snr = alpha**2 / sigma**2
    in_clean_units = {"sample": 1.0, "epsilon": snr, "v_prediction": snr + 1}[prediction]
    torch.testing.assert_close(model._loss_weight(tau) * in_clean_units, snr.clamp(max=gamma))
    assert (snr > gamma).any() and (snr < gamma).any()  # both sides of the cap are checked


def test_training_at_inference_times_feeds_the_sampler_rows():
    """``training_times="inference"``: the denoiser is trained only on the time rows it is called with
    at inference."""
    policy = RollingDiffusionPolicy(small_config(training_times="inference", p_init=0.5)).train()
    seen = []
    policy.model.denoiser.register_forward_hook(lambda _m, args, _out: seen.append(args[1].clone()))
    batch = {"observation.state": torch.rand(64, 2, 2),
             "observation.environment_state": torch.rand(64, 2, 16),
             "action": torch.rand(64, 8, 2), "action_is_pad": torch.zeros(64, 8, dtype=torch.bool)}
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss)
    scheduler = policy.model.scheduler
    rows = torch.cat([scheduler.rolling_schedule[:-1], scheduler.init_schedule[:-1]])
    assert (seen[0][:, None] == rows[None]).all(-1).any(1).all()


def test_inference_history_is_stacked_as_in_training():
    """The denoiser must see the cached frames exactly as training stacks a sample's observations
    (oldest first, the newest last; the first frame repeated at an episode's start)."""
    policy = RollingDiffusionPolicy(small_config(n_obs_steps=3)).eval()
    frames = [keypoint_obs(2, seed=i) for i in range(5)]
    seen = []
    policy.model.denoiser.register_forward_hook(lambda _m, args, _out: seen.append(args[2].clone()))

    def stacked(indices):
        return policy.model.obs_encoder({k: torch.stack([frames[i][k] for i in indices],
                                                        1) for k in frames[0]})

    for n, obs in enumerate(frames):
        policy.select_action(obs)
        want = stacked([max(0, i) for i in range(n - 2, n + 1)])
        torch.testing.assert_close(seen[-1], want, rtol=0, atol=0)


@pytest.mark.parametrize("name", ["cosine", "constant", "constant, then linear"])
def test_learning_rate_schedules(name):
    """After the warm-up, `cosine` decays to zero by the last step and `constant` stays at the peak, or
    with `scheduler_decay_steps` falls linearly to zero over the last steps."""
    steps, warmup, decay = 40, 10, 10
    opt = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=1.0)
    extra = {"scheduler_decay_steps": decay} if name.endswith("linear") else {}
    sched = small_config(scheduler_name=name.split(",")[0], scheduler_warmup_steps=warmup,
                         **extra).get_scheduler_preset().build(opt, steps)
    lrs = []
    for _ in range(steps):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[warmup // 2] == pytest.approx(0.5)
    after = lrs[warmup:]
    if name == "constant":
        assert after == pytest.approx([1.0] * len(after))
    elif name.endswith("linear"):  # 1 up to the anneal's first step, then down by 1/decay a step
        assert after == pytest.approx([1.0] * (steps - warmup - decay + 1) + [k / decay for k in
                                                                              range(decay - 1, 0, -1)])
    else:
        assert after[0] == pytest.approx(1.0) and all(a > b for a,
                                                      b in itertools.pairwise(after)) and after[-1] < 0.01


def test_an_anneal_longer_than_the_run_is_refused():
    opt = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=1.0)
    preset = small_config(scheduler_name="constant", scheduler_warmup_steps=10,
                          scheduler_decay_steps=40).get_scheduler_preset()
    with pytest.raises(ValueError, match="do not fit in 40 training steps"):
        preset.build(opt, 40)


@pytest.mark.parametrize(("name", "want"), [("adam", 0.9), ("adamw", 0.95)])
def test_optimizer_presets_apply_weight_decay_their_own_way(name, want):
    """With no loss gradient, Adam's L2 decay is a gradient that its scaling turns into a full ``lr`` step;
    AdamW's decoupled decay shrinks the weight by ``lr * weight_decay``."""
    weight = torch.ones(1, requires_grad=True)
    cfg = small_config(optimizer_name=name, optimizer_lr=0.1, optimizer_weight_decay=0.5)
    opt = cfg.get_optimizer_preset().build([weight])
    weight.grad = torch.zeros(1)
    opt.step()
    assert weight.item() == pytest.approx(want)


def test_drop_queued_actions_reruns_the_init_phase_on_the_kept_history():
    """LeRobot main's ``lerobot-rollout --interactive`` drops queued actions on a new instruction: for
    RDP that is the rolling window. The next call re-runs the init phase; the observation history and
    the held action stay, unlike after ``reset()``."""
    policy = RollingDiffusionPolicy(small_config(num_init_steps=5)).eval()
    calls = count_evals(policy)
    for seed in range(3):
        policy.select_action(keypoint_obs(2, seed=seed))
    history, last_action = policy.state.history.clone(), policy.state.last_action.clone()
    policy.drop_queued_actions()
    assert policy.state.window is None
    assert torch.equal(policy.state.history, history) and torch.equal(policy.state.last_action, last_action)

    # The same next step as a policy whose window was never made from these observations' past:
    twin = RollingDiffusionPolicy(small_config(num_init_steps=5)).eval()
    twin.load_state_dict(policy.state_dict())
    twin.state.history, twin.state.last_action = history.clone(), last_action.clone()
    noise, obs = torch.randn(2, 8, 2), keypoint_obs(2, seed=9)
    before = calls[0]
    action = policy.select_action(obs, noise=noise)
    assert calls[0] - before == 5  # K_init evaluations, then S = 1 per call again
    assert torch.equal(action, twin.select_action(obs, noise=noise))
    before = calls[0]
    policy.select_action(obs)
    assert calls[0] - before == 1
