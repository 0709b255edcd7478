"""The inference-only shortcuts change speed, never results: channels-last convolutions in eval mode,
the cached per-row time embedding, the transformer layers' fused op, the adaLN-Zero layers' inference path
and their weights' layout, and the per-call intra-op thread count."""

from __future__ import annotations

import pytest
import torch
from conftest import image_features, keypoint_obs, small_config, training_batch

from lerobot_rdp import RollingDiffusionPolicy


def conv_weights(policy: RollingDiffusionPolicy) -> list[torch.Tensor]:
    return [p for p in policy.model.obs_encoder.parameters() if p.ndim == 4]


def image_obs(batch_size: int = 2) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {"observation.image": torch.rand(batch_size, 3, 96, 96, generator=g),
            "observation.state": torch.rand(batch_size, 2, generator=g)}


def test_convolutions_are_channels_last_only_in_eval_mode(tmp_path):
    torch.manual_seed(0)
    policy = RollingDiffusionPolicy(small_config(inputs=image_features(), spatial_softmax_num_keypoints=8))
    params_before = [id(p) for p in policy.parameters()]
    policy.eval()
    assert all(w.is_contiguous(memory_format=torch.channels_last) for w in conv_weights(policy))
    assert sum(not w.is_contiguous() for w in conv_weights(policy)) > 10  # 1x1 kernels are both layouts
    policy.train()
    assert all(w.is_contiguous() for w in conv_weights(policy))
    # The optimizer keeps pointing at the same parameters.
    assert [id(p) for p in policy.parameters()] == params_before

    policy.eval()
    plain = RollingDiffusionPolicy(small_config(inputs=image_features(), spatial_softmax_num_keypoints=8,
                                                channels_last_inference=False))
    plain.load_state_dict(policy.state_dict())
    plain.eval()
    assert all(w.is_contiguous() for w in conv_weights(plain))
    with torch.inference_mode():
        torch.testing.assert_close(policy.model.obs_encoder(image_obs()),
                                   plain.model.obs_encoder(image_obs()),
                                   rtol=1e-5, atol=1e-5)

    # Saved in eval mode, the file holds ordinary contiguous tensors and loads back into eval mode.
    policy.save_pretrained(tmp_path)
    loaded = RollingDiffusionPolicy.from_pretrained(tmp_path)
    assert not loaded.training
    assert all(w.is_contiguous(memory_format=torch.channels_last) for w in conv_weights(loaded))
    for a, b in zip(policy.state_dict().values(), loaded.state_dict().values(), strict=True):
        assert torch.equal(a, b)

    # Training after evaluation still works: a loss with gradients on every conv weight.
    loaded.train()
    batch = {k: v[:, None].repeat(1, 2, *([1] * (v.ndim - 1))) for k, v in image_obs().items()}
    batch["action"] = torch.rand(2, loaded.config.horizon, 2) * 2 - 1
    loss, _ = loaded.forward(batch)
    loss.backward()
    assert all(w.grad is not None and w.grad.abs().sum() > 0 for w in conv_weights(loaded))


def rollout(policy: RollingDiffusionPolicy, seed: int = 1, calls: int = 6) -> torch.Tensor:
    policy.reset()
    torch.manual_seed(seed)
    with torch.inference_mode():
        return torch.stack([policy.select_action(keypoint_obs(2, seed=i)) for i in range(calls)])


def test_cached_time_embedding_gives_the_uncached_actions(monkeypatch):
    torch.manual_seed(0)
    policy = RollingDiffusionPolicy(small_config()).eval()
    cached = rollout(policy)
    assert policy.model._time_emb_cache, "the rolling rows should be cached after a few calls"
    monkeypatch.setattr(policy.model, "_time_embedding", lambda *_: None)
    torch.testing.assert_close(cached, rollout(policy), rtol=1e-6, atol=1e-6)


def test_time_embedding_cache_follows_new_weights():
    torch.manual_seed(0)
    policy = RollingDiffusionPolicy(small_config()).eval()
    torch.manual_seed(1)
    other = RollingDiffusionPolicy(small_config()).eval()
    rollout(policy)  # fills the cache with the old weights' embeddings
    policy.load_state_dict(other.state_dict())
    torch.testing.assert_close(rollout(policy), rollout(other), rtol=1e-6, atol=1e-6)

    # An optimizer step changes the weights in place: the cache must notice that too.
    policy.train()
    opt = torch.optim.SGD(policy.parameters(), lr=0.5)
    batch = {k: v[:, None].repeat(1, 2, 1) for k, v in keypoint_obs(2).items()}
    batch["action"] = torch.rand(2, policy.config.horizon, 2) * 2 - 1
    policy.forward(batch)[0].backward()
    opt.step()
    policy.eval()
    other.load_state_dict(policy.state_dict())
    other.model._time_emb_cache.clear()
    torch.testing.assert_close(rollout(policy), rollout(other), rtol=1e-6, atol=1e-6)


def inference_and_module_outputs(den: torch.nn.Module, x: torch.Tensor, tau: torch.Tensor,
                                 cond: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The denoiser's output at inference, which must not go through the layer modules, and through
    them (grad on, eval mode so dropout is off)."""
    calls = []
    hooks = [layer.register_forward_hook(lambda *_: calls.append(1)) for layer in den.encoder.layers]
    with torch.inference_mode():
        fast = den(x, tau, cond)
    assert not calls, "at inference the layers run without their modules' forward"
    with torch.enable_grad():
        module = den(x, tau, cond).detach()
    assert len(calls) == len(den.encoder.layers)
    for h in hooks:
        h.remove()
    return fast, module


def assert_training_runs_the_modules(policy: RollingDiffusionPolicy, x: torch.Tensor, tau: torch.Tensor,
                                     cond: torch.Tensor) -> None:
    """Training runs the modules (dropout on): two passes differ, and gradients reach every layer."""
    den = policy.train().model.denoiser
    out = den(x, tau, cond)
    assert not torch.equal(out, den(x, tau, cond))
    out.sum().backward()
    assert all(p.grad is not None for p in den.encoder.parameters())


@pytest.mark.parametrize("activation", ["gelu", "relu"])
def test_fused_layers_give_the_module_path_and_training_keeps_it(activation):
    torch.manual_seed(0)
    policy = RollingDiffusionPolicy(small_config(dropout=0.1, feedforward_activation=activation)).eval()
    den = policy.model.denoiser
    code = 1 if activation == "relu" else 2  # what the fused op is told: use_gelu = (code == 2)
    assert all(layer.activation_relu_or_gelu == code for layer in den.encoder.layers)
    x, tau = torch.randn(3, 8, 2), torch.rand(3, 8)
    cond = torch.randn(3, policy.config.n_obs_steps, policy.model.obs_encoder.feature_dim)
    fused, module = inference_and_module_outputs(den, x, tau, cond)
    torch.testing.assert_close(fused, module, rtol=1e-6, atol=1e-6)
    assert_training_runs_the_modules(policy, x, tau, cond)


@pytest.mark.parametrize("activation", ["gelu", "relu"])
def test_adaln_zero_inference_path_gives_the_module_path_and_follows_new_weights(activation):
    torch.manual_seed(0)
    policy = RollingDiffusionPolicy(small_config(adaln_zero=True, dropout=0.1,
                                                 feedforward_activation=activation)).eval()
    den = policy.model.denoiser
    for layer in den.encoder.layers:  # off adaLN-Zero's zero start, or every layer is the identity
        torch.nn.init.normal_(layer.modulation[1].weight, std=0.2)
        torch.nn.init.normal_(layer.modulation[1].bias, std=0.2)
    x, tau, cond = torch.randn(3, 8, 2), torch.rand(3, 8), torch.randn(3, 2, den.cond_in.in_features)
    fast, module = inference_and_module_outputs(den, x, tau, cond)
    torch.testing.assert_close(fast, module, rtol=1e-5, atol=1e-5)
    # The stacked modulation is cached: an in-place edit of one layer's must reach the next call.
    with torch.no_grad():
        den.encoder.layers[1].modulation[1].bias.add_(0.5)
    with torch.inference_mode():
        edited = den(x, tau, cond)
    with torch.enable_grad():
        module = den(x, tau, cond).detach()
    assert not torch.allclose(edited, fast, atol=1e-3)
    torch.testing.assert_close(edited, module, rtol=1e-5, atol=1e-5)
    assert_training_runs_the_modules(policy, x, tau, cond)


def test_eval_layout_keeps_values_and_saves_ordinary_tensors(tmp_path):
    """eval() stores the layers' linear weights (in, out)-contiguous, train() restores the layout; the
    values, the saved checkpoint and the loaded policy's actions do not change."""
    torch.manual_seed(0)
    policy = RollingDiffusionPolicy(small_config())
    weights = policy.model.denoiser.layer_linear_weights()
    before = [w.detach().clone() for w in weights]
    assert all(w.is_contiguous() for w in weights)
    policy.eval()
    assert all(not w.is_contiguous() and w.t().is_contiguous() for w in weights)
    assert all(torch.equal(w, b) for w, b in zip(weights, before, strict=True))
    policy.save_pretrained(tmp_path)
    loaded = RollingDiffusionPolicy.from_pretrained(tmp_path).eval()
    assert all(not w.is_contiguous() for w in loaded.model.denoiser.layer_linear_weights())
    obs = keypoint_obs(2)
    with torch.inference_mode():
        policy.reset()
        loaded.reset()
        noise = torch.randn(2, policy.config.horizon, 2)
        assert torch.equal(policy.select_action(obs, noise=noise), loaded.select_action(obs, noise=noise))
    policy.train()
    assert all(w.is_contiguous() for w in weights)
    assert all(torch.equal(w, b) for w, b in zip(weights, before, strict=True))


def test_weights_changed_in_place_in_eval_mode_are_used():
    """An EMA update or a hand edit changes weights in place without train(): inference must use them."""
    torch.manual_seed(0)
    den = RollingDiffusionPolicy(small_config()).eval().model.denoiser
    x, tau, cond = torch.randn(2, 8, 2), torch.rand(2, 8), torch.randn(2, 2, den.cond_in.in_features)
    with torch.inference_mode():
        before = den(x, tau, cond)
    with torch.no_grad():
        den.encoder.layers[-1].linear2.weight.mul_(3.0)
    with torch.inference_mode():
        after = den(x, tau, cond)
    with torch.enable_grad():
        module = den(x, tau, cond).detach()
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, module, rtol=1e-6, atol=1e-6)


def test_inference_threads_apply_to_the_call_only_and_keep_results():
    """``inference_threads=1`` runs the denoiser on one torch thread inside a 2-thread process, restores
    the process's count after each call, even one that raises, and gives the same actions."""
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        torch.manual_seed(0)
        one = RollingDiffusionPolicy(small_config(inference_threads=1)).eval()
        every = RollingDiffusionPolicy(small_config()).eval()
        every.load_state_dict(one.state_dict())
        seen = []
        one.model.denoiser.register_forward_hook(lambda *_: seen.append(torch.get_num_threads()))
        obs = keypoint_obs(batch_size=3)
        with torch.inference_mode():
            for _ in range(4):
                torch.manual_seed(1)
                a = one.select_action(obs)
                torch.manual_seed(1)
                b = every.select_action(obs)
                torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
                assert torch.get_num_threads() == 2
            assert one.predict_action_chunk(obs).shape[1] == one.config.n_action_steps
            assert torch.get_num_threads() == 2
            bad = {k: v.clone() for k, v in obs.items()}
            bad["observation.state"][0, 0] = float("nan")
            with pytest.raises(ValueError, match="Non-finite"):
                one.select_action(bad)
            assert torch.get_num_threads() == 2
        assert seen and set(seen) == {1}
    finally:
        torch.set_num_threads(previous)


def test_inference_threads_must_be_positive():
    with pytest.raises(ValueError, match="inference_threads"):
        small_config(inference_threads=0)


def test_feedforward_activation_is_checked():
    with pytest.raises(ValueError, match="feedforward_activation"):
        small_config(feedforward_activation="swish")


@pytest.mark.parametrize("case", ["op missing", "op raises", "autocast"])
def test_fused_layers_fall_back_to_the_public_modules(case, monkeypatch):
    """Where the private fused op is missing or cannot run, the ``nn.TransformerEncoder`` path runs and
    gives the same output."""
    from lerobot_rdp import inference_speedups

    monkeypatch.setattr(inference_speedups, "_fused_failed", False)
    torch.manual_seed(0)
    den = RollingDiffusionPolicy(small_config()).eval().model.denoiser
    x, tau, cond = torch.randn(2, 8, 2), torch.rand(2, 8), torch.randn(2, 2, den.cond_in.in_features)
    with torch.inference_mode():
        fused = den(x, tau, cond)
    calls = []
    for layer in den.encoder.layers:
        layer.register_forward_hook(lambda *_: calls.append(1))
    if case == "op missing":
        monkeypatch.delattr(torch, "_transformer_encoder_layer_fwd")
    elif case == "op raises":
        def unavailable(*_args, **_kwargs):
            raise NotImplementedError("no kernel for this device")
        monkeypatch.setattr(torch, "_transformer_encoder_layer_fwd", unavailable)
    with torch.inference_mode():
        if case == "autocast":
            with torch.autocast("cpu", dtype=torch.bfloat16):
                out = den(x, tau, cond).float()
            tol = 5e-2
        elif case == "op raises":
            with pytest.warns(UserWarning, match="fused transformer op unavailable"):
                out = den(x, tau, cond)
            tol = 1e-6
        else:
            out = den(x, tau, cond)
            tol = 1e-6
    assert len(calls) == len(den.encoder.layers), "the public modules ran"
    torch.testing.assert_close(out, fused, rtol=tol, atol=tol)


def test_training_threads_set_the_process_count_in_training_forward_only():
    """``training_threads`` must hold for the backward pass too, which runs after ``forward`` returns,
    so it stays set; an eval-mode forward and the default (None) leave torch's count alone."""
    previous = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        batch = training_batch()
        RollingDiffusionPolicy(small_config()).train().forward(batch)
        assert torch.get_num_threads() == 2
        policy = RollingDiffusionPolicy(small_config(training_threads=1))
        with torch.no_grad():
            policy.eval().forward(batch)
        assert torch.get_num_threads() == 2
        loss, _ = policy.train().forward(batch)
        assert torch.get_num_threads() == 1
        loss.backward()
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(previous)


def test_training_threads_must_be_positive():
    with pytest.raises(ValueError, match="training_threads"):
        small_config(training_threads=0)


def flushes_denormals() -> bool:
    """Whether this thread flushes subnormal floats to zero (x86's FTZ/DAZ flags)."""
    return bool((torch.tensor([1e-39]) * 1.0 == 0).item())


def test_flush_denormal_is_set_by_a_training_forward_only():
    """Subnormal weights and Adam moments made the recipe's steps more than twice as slow by 16,600 steps;
    a training forward turns flushing on for the process (it must outlast backward), eval and ``False`` do
    not. Each test starts with flushing off (conftest)."""
    batch = training_batch()
    with torch.no_grad():
        RollingDiffusionPolicy(small_config()).eval().forward(batch)
    assert not flushes_denormals()
    RollingDiffusionPolicy(small_config(flush_denormal=False)).train().forward(batch)
    assert not flushes_denormals()
    loss, _ = RollingDiffusionPolicy(small_config()).train().forward(batch)
    loss.backward()
    assert flushes_denormals() or not torch.set_flush_denormal(True), "flushing is on after a training step"
