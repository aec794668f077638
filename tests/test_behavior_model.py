"""The behaviour network and its diffusion process, on tiny configs and synthetic token data."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from uniphys_rl.behavior import (
    Diffusion,
    DiffusionCfg,
    HashTextEncoder,
    UniPhysModelCfg,
    UniPhysTransformer,
    cosine_alphas_bar,
    noise_level_embedding,
    num_parameters,
    parameter_count,
)
from uniphys_rl.behavior import schedules as sch
from uniphys_rl.behavior.model import CausalSelfAttention

D = 398
K = 50


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """The ops here are tiny: one thread is as fast as two on an idle machine, and it is immune to
    OpenMP's spin-waiting, which made a training step 35x slower while another process kept the
    cores busy."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def tiny_cfg(**kw) -> UniPhysModelCfg:
    base = dict(width=32, depth=2, heads=4, ffn=64, dropout=0.0, max_len=12, text_dim=8)
    base.update(kw)
    return UniPhysModelCfg(**base)


@pytest.fixture
def model() -> UniPhysTransformer:
    torch.manual_seed(0)
    return UniPhysTransformer(tiny_cfg()).eval()


# ------------------------------------------------------------------------------------- configs


def test_parameter_counts_of_the_recipes():
    paper = parameter_count(UniPhysModelCfg.paper())
    assert 95e6 < paper < 97.5e6  # the paper's "about 96 M"
    small = parameter_count(UniPhysModelCfg())
    assert small * 2 < 16 * 2**20  # fp16 inside the 16 MB shipping budget
    assert UniPhysModelCfg() == UniPhysModelCfg.small()
    assert UniPhysModelCfg.paper(text_dim=384).text_dim == 384
    assert UniPhysModelCfg().token_dim == D


def test_config_validation():
    with pytest.raises(ValueError, match="multiple of heads"):
        UniPhysModelCfg(width=100, heads=8)
    with pytest.raises(ValueError, match="cond_drop_prob"):
        UniPhysModelCfg(cond_drop_prob=1.5)
    with pytest.raises(ValueError, match="noise_emb_dim"):
        UniPhysModelCfg(noise_emb_dim=63)
    with pytest.raises(ValueError, match="num_levels"):
        DiffusionCfg(num_levels=1)
    with pytest.raises(ValueError, match="weighting"):
        DiffusionCfg(weighting="p2")
    assert DiffusionCfg().K == 50


# --------------------------------------------------------------------------------------- model


def test_shapes_and_conditions(model):
    x, k = torch.randn(3, 12, D), torch.randint(0, K, (3, 12))
    assert model(x, k).shape == (3, 12, D)
    assert model(x, k, torch.randn(3, 8)).shape == (3, 12, D)
    mem = torch.randn(3, 5, 8)
    mask = torch.tensor([[1, 1, 0, 0, 0], [1, 1, 1, 1, 1], [1, 0, 0, 0, 0]], dtype=torch.bool)
    out = model(x, k, mem, cond_mask=mask)
    # masked memory entries change nothing
    mem2 = mem.clone()
    mem2[~mask] = 100.0
    torch.testing.assert_close(model(x, k, mem2, cond_mask=mask), out)
    assert model(x[:, :5], k[:, :5]).shape == (3, 5, D)  # shorter windows
    assert model(x, k[0]).shape == (3, 12, D)  # levels shared by the batch


def test_bad_inputs(model):
    with pytest.raises(ValueError, match="398"):
        model(torch.randn(2, 4, 397), torch.zeros(2, 4, dtype=torch.long))
    with pytest.raises(ValueError, match="max_len 12"):
        model(torch.randn(2, 13, D), torch.zeros(2, 13, dtype=torch.long))
    with pytest.raises(ValueError, match="text_dim=8"):
        model(torch.randn(2, 4, D), torch.zeros(2, 4, dtype=torch.long), torch.randn(2, 7))


def test_causal(model):
    x, k = torch.randn(2, 12, D), torch.randint(0, K, (2, 12))
    c = torch.randn(2, 8)
    out = model(x, k, c)
    for t in (0, 5, 10):
        x2, k2 = x.clone(), k.clone()
        x2[:, t + 1 :] = torch.randn_like(x2[:, t + 1 :]) * 5
        k2[:, t + 1 :] = torch.randint(0, K, k2[:, t + 1 :].shape)
        out2 = model(x2, k2, c)
        torch.testing.assert_close(out2[:, : t + 1], out[:, : t + 1], atol=1e-5, rtol=1e-5)
        assert not torch.allclose(out2[:, t + 1 :], out[:, t + 1 :])


def test_noise_level_embedding_changes_outputs(model):
    emb = noise_level_embedding(torch.arange(K), 64)
    assert emb.shape == (K, 64) and torch.unique(emb, dim=0).shape[0] == K
    x = torch.randn(2, 12, D)
    k = torch.full((2, 12), 10)
    out = model(x, k)
    k2 = k.clone()
    k2[:, 4] = 40
    out2 = model(x, k2)
    torch.testing.assert_close(out2[:, :4], out[:, :4])
    assert (out2[:, 4] - out[:, 4]).abs().max() > 1e-3


def test_uses_sdpa_causal_kernels(model, monkeypatch):
    calls = []
    sdpa = F.scaled_dot_product_attention

    def spy(*args, **kwargs):
        calls.append(kwargs.get("is_causal", False))
        return sdpa(*args, **kwargs)

    monkeypatch.setattr(F, "scaled_dot_product_attention", spy)
    model(torch.randn(1, 12, D), torch.zeros(1, 12, dtype=torch.long))
    assert len(calls) == 2 * model.cfg.depth
    assert sum(calls) == model.cfg.depth  # every self-attention with is_causal=True


def test_self_attention_kv_prefix_matches_full_sequence():
    torch.manual_seed(0)
    attn = CausalSelfAttention(32, 4).eval()
    x = torch.randn(2, 10, 32)
    full, _ = attn(x)
    _, past = attn(x[:, :6])
    tail, kv = attn(x[:, 6:], past_kv=past)
    torch.testing.assert_close(tail, full[:, 6:], atol=1e-5, rtol=1e-5)
    assert kv[0].shape == (2, 4, 10, 8)


def test_classifier_free_dropout():
    torch.manual_seed(0)
    x, k, c = torch.randn(64, 6, D), torch.randint(0, K, (64, 6)), torch.randn(64, 8)
    always = UniPhysTransformer(tiny_cfg(cond_drop_prob=1.0)).train()
    null = always(x, k, None)
    torch.testing.assert_close(always(x, k, c), null)  # dropped -> the null embedding
    assert not torch.allclose(always.eval()(x, k, c), null)  # eval mode never drops

    never = UniPhysTransformer(tiny_cfg(cond_drop_prob=0.0)).train()
    assert not torch.allclose(never(x, k, c), never(x, k, None))

    half = UniPhysTransformer(tiny_cfg(cond_drop_prob=0.5)).train()
    out, out_null = half(x, k, c), half(x, k, None)
    dropped = (out - out_null).abs().amax(dim=(1, 2)) < 1e-6
    assert 12 < int(dropped.sum()) < 52
    # the null embedding learns from the dropped samples; the text projection from the rest
    half.zero_grad()
    out.square().mean().backward()
    assert half.null_cond.grad.abs().sum() > 0 and half.text_proj.weight.grad.abs().sum() > 0

    # an explicit drop mask overrides the random one, in any mode
    drop = torch.arange(64) % 2 == 0
    forced = never.eval()(x, k, c, drop_cond=drop)
    torch.testing.assert_close(forced[drop], never(x, k, None)[drop])
    torch.testing.assert_close(forced[~drop], never(x, k, c)[~drop])


def test_num_parameters(model):
    assert num_parameters(model) == parameter_count(model.cfg)


# ----------------------------------------------------------------------------------- diffusion


def test_cosine_schedule_and_min_snr_weights():
    ab = cosine_alphas_bar(K)
    assert ab[0] == 1.0 and (ab[1:] < ab[:-1]).all() and 0 < ab[-1] < 1e-2
    diff = Diffusion()
    snr = ab / (1 - ab)
    expected = snr.clamp(max=5.0).float()
    torch.testing.assert_close(diff.loss_weights, expected)
    assert diff.loss_weights[0] == 5.0  # clean tokens: SNR infinite, capped
    assert diff.loss_weights[-1] < 1e-2  # pure noise: SNR about 0
    first_uncapped = int((snr < 5).nonzero()[0])
    assert 5 < first_uncapped < K - 5
    uniform = Diffusion(DiffusionCfg(weighting="uniform"))
    assert (uniform.loss_weights == 1).all()


def test_noise_is_clipped_and_levels_uniform():
    diff = Diffusion()
    g = torch.Generator().manual_seed(0)
    noise = diff.sample_noise((4096, 8), generator=g)
    assert noise.abs().max() == 1.0
    assert 0.68 < noise.std() < 0.76  # N(0, 1) clamped to +-1: std 0.72
    levels = diff.sample_levels((200, 32), generator=g)
    assert levels.min() == 0 and levels.max() == K - 1
    counts = torch.bincount(levels.flatten(), minlength=K).float()
    assert counts.min() > 0.6 * counts.mean()
    free = Diffusion(DiffusionCfg(noise_clip=None)).sample_noise((4096, 8), generator=g)
    assert free.abs().max() > 2.5


def test_loss_matches_manual_computation(model):
    diff = Diffusion()
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(3, 12, D)
    k = torch.randint(0, K, (3, 12), generator=g)
    noise = diff.sample_noise((3, 12, D), generator=g)
    mask = torch.ones(3, 12, dtype=torch.bool)
    mask[0, 8:] = False
    c = torch.randn(3, 8)
    out = diff.loss(model, x0, c, mask, k=k, noise=noise)
    xk = (
        diff.alphas_bar[k].sqrt()[..., None] * x0
        + (1 - diff.alphas_bar[k]).sqrt()[..., None] * noise
    )
    err = (model(xk, k, c) - x0).square().mean(-1)
    w = diff.snr[k].clamp(max=5)
    torch.testing.assert_close(out.loss, (w * err)[mask].mean())
    torch.testing.assert_close(out.mse, err[mask].mean())
    assert out.level_count.sum() == mask.sum()
    torch.testing.assert_close(out.level_sum.sum(), err[mask].sum())
    per = out.per_level
    present = torch.unique(k[mask])
    assert torch.isfinite(per[present]).all() and per.isnan().sum() == K - len(present)
    out.loss.backward()
    no_grad = [n for n, p in model.named_parameters() if p.grad is None]
    assert no_grad == ["null_cond"]  # eval mode with text: the null embedding is not used


def test_q_sample_and_ddim_are_consistent():
    diff = Diffusion()
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(4, 10, D, generator=g)
    eps = diff.sample_noise((4, 10, D), generator=g)
    k = torch.randint(1, K, (4, 10), generator=g)
    k_next = (k - torch.randint(0, 12, k.shape, generator=g)).clamp(min=0)
    xk = diff.q_sample(x0, k, eps)
    assert torch.equal(diff.q_sample(x0, torch.zeros_like(k), eps), x0)
    # with the true x0, a DDIM step lands exactly on the forward process with the same noise
    stepped = diff.ddim_step(xk, x0, k, k_next)
    torch.testing.assert_close(stepped, diff.q_sample(x0, k_next, eps), atol=1e-5, rtol=1e-5)
    # tokens whose level does not change are returned as they are
    same = diff.ddim_step(xk, torch.randn_like(x0), k, k)
    assert torch.equal(same, xk)


class Oracle(nn.Module):
    """Predicts the true clean window whatever it is given."""

    def __init__(self, window: torch.Tensor) -> None:
        super().__init__()
        self.cfg = tiny_cfg(max_len=window.shape[1])
        self.window = window
        self.calls = []

    def forward(self, x, k, cond=None, *, cond_mask=None, drop_cond=None):
        self.calls.append((x.clone(), k.clone()))
        reps = x.shape[0] // self.window.shape[0]
        return self.window[:, : x.shape[1]].repeat(reps, 1, 1)


@pytest.mark.parametrize(
    "schedule,steps",
    [
        (sch.full_sequence(6, 5), 5),
        (sch.pyramid(6, 5, 1), 5),
        (sch.autoregressive(6, 5), 5),
        (sch.trapezoid(6, 5), 5),
        (sch.full_sequence(6, K - 1), K - 1),
    ],
)
def test_oracle_recovers_x0_exactly_from_pure_noise(schedule, steps):
    diff = Diffusion()
    g = torch.Generator().manual_seed(1)
    window = torch.randn(2, 10, D, generator=g)
    oracle = Oracle(window)
    plan = diff.sample(oracle, schedule, steps, history=window[:, :4], generator=g)
    torch.testing.assert_close(plan, window[:, 4:], atol=1e-5, rtol=0)
    assert len(oracle.calls) == sch.num_calls(schedule)


def test_ddim_is_deterministic(model):
    diff = Diffusion()
    x_init = diff.sample_noise((2, 8, D), generator=torch.Generator().manual_seed(0))
    hist = torch.randn(2, 4, D)
    c = torch.randn(2, 8)
    a = diff.sample(model, sch.full_sequence(8, K - 1), K - 1, history=hist, cond=c, x_init=x_init)
    b = diff.sample(model, sch.full_sequence(8, K - 1), K - 1, history=hist, cond=c, x_init=x_init)
    assert torch.equal(a, b)
    s1 = diff.sample(
        model, sch.pyramid(8, 5), 5, cond=c, generator=torch.Generator().manual_seed(3)
    )
    s2 = diff.sample(
        model, sch.pyramid(8, 5), 5, cond=c, generator=torch.Generator().manual_seed(3)
    )
    s3 = diff.sample(
        model, sch.pyramid(8, 5), 5, cond=c, generator=torch.Generator().manual_seed(4)
    )
    assert torch.equal(s1, s2) and not torch.allclose(s1, s3)


def test_truncated_windows_give_the_same_samples(model):
    diff = Diffusion()
    hist, c = torch.randn(2, 4, D), torch.randn(2, 8)
    x_init = diff.sample_noise((2, 8, D), generator=torch.Generator().manual_seed(0))
    for schedule in (sch.autoregressive(8, 5), sch.pyramid(8, 5, 1)):
        kw = dict(history=hist, cond=c, x_init=x_init, guidance_scale=2.5, stabilization_level=3)
        a = diff.sample(model, schedule, 5, truncate=True, **kw)
        b = diff.sample(model, schedule, 5, truncate=False, **kw)
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


def test_stabilization_labels_clean_tokens_without_noise():
    diff = Diffusion()
    window = torch.randn(1, 7, D)
    oracle = Oracle(window)
    hist = window[:, :4]
    diff.sample(oracle, sch.autoregressive(3, 2), 2, history=hist, stabilization_level=3)
    levels = sch.to_diffusion_levels(sch.autoregressive(3, 2), 2, K)
    scale = diff.alphas_bar[3].sqrt()
    for m, (x, k) in enumerate(oracle.calls):
        assert (k[:4] == 3).all()  # history labelled n ...
        torch.testing.assert_close(x[:, :4], hist * scale)  # ... scaled like x_n, no noise
        plan_k = levels[m][: k.shape[0] - 4]
        finished = plan_k == 0
        assert (k[4:][finished] == 3).all() and (k[4:][~finished] == plan_k[~finished]).all()
        plan_true = window[:, 4 : 4 + len(plan_k)]
        torch.testing.assert_close(x[:, 4:][:, finished], plan_true[:, finished] * scale)
    # unscaled variant, and n = 0: clean tokens as they are, labelled clean
    oracle.calls.clear()
    kw = dict(history=hist, stabilization_level=3, scale_stabilized=False)
    diff.sample(oracle, sch.autoregressive(3, 2), 2, **kw)
    assert all(torch.equal(x[:, :4], hist) and (k[:4] == 3).all() for x, k in oracle.calls)
    oracle.calls.clear()
    diff.sample(oracle, sch.autoregressive(3, 2), 2, history=hist)
    assert all(torch.equal(x[:, :4], hist) and (k[:4] == 0).all() for x, k in oracle.calls)
    with pytest.raises(ValueError, match="stabilization_level"):
        diff.sample(oracle, sch.autoregressive(3, 2), 2, history=hist, stabilization_level=K)


def test_classifier_free_guidance_formula(model):
    diff = Diffusion()
    x, k, c = torch.randn(3, 6, D), torch.randint(0, K, (6,)), torch.randn(3, 8)
    with_c, null = model(x, k, c), model(x, k, None)
    torch.testing.assert_close(diff.predict_x0(model, x, k, c, guidance_scale=1.0), with_c)
    got = diff.predict_x0(model, x, k, c, guidance_scale=2.5)
    torch.testing.assert_close(got, null + 2.5 * (with_c - null), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(
        diff.predict_x0(model, x, k, c, guidance_scale=0.0), null, atol=1e-5, rtol=1e-5
    )
    torch.testing.assert_close(diff.predict_x0(model, x, k, None, guidance_scale=2.5), null)


def test_x0_guidance_hook(model):
    diff = Diffusion()
    hist, c = torch.randn(2, 4, D), torch.randn(2, 8)
    x_init = diff.sample_noise((2, 8, D), generator=torch.Generator().manual_seed(0))
    seen = []

    def push_z_up(x0_hat, x_k, k):
        assert x0_hat.shape == x_k.shape == (2, 8, D) and k.shape == (8,)
        cost = -x0_hat[..., 0].sum()
        (grad,) = torch.autograd.grad(cost, x_k)
        seen.append(grad.abs().sum().item())
        return x0_hat - 10.0 * grad

    kw = dict(history=hist, cond=c, x_init=x_init, guidance_scale=2.5)
    plain = diff.sample(model, sch.pyramid(8, 5), 5, **kw)
    guided = diff.sample(model, sch.pyramid(8, 5), 5, x0_guidance=push_z_up, **kw)
    assert len(seen) == sch.num_calls(sch.pyramid(8, 5)) and min(seen) > 0
    assert guided[..., 0].mean() > plain[..., 0].mean()
    assert not guided.requires_grad


def test_bf16_autocast_path(model):
    """The mixed-precision path used on the GPU, run with CPU autocast."""
    diff = Diffusion()
    x, c = torch.randn(4, 12, D), torch.randn(4, 3, 8)
    cm = torch.tensor([[True, True, False]] * 4)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = diff.loss(model.train(), x, c, cond_mask=cm)
        out.loss.backward()
        kw = dict(history=x[:, :4], cond=c, cond_mask=cm, guidance_scale=2.5, stabilization_level=3)
        plan = diff.sample(model.eval(), sch.pyramid(8, 5), 5, **kw)
    assert out.loss.dtype == torch.float32 and torch.isfinite(out.loss)
    assert plan.dtype == torch.float32 and torch.isfinite(plan).all()


def test_sample_argument_errors(model):
    diff = Diffusion()
    with pytest.raises(ValueError, match="max_len 12"):
        diff.sample(model, sch.pyramid(9, 5), 5, history=torch.randn(1, 4, D))
    with pytest.raises(ValueError, match="batch_size"):
        diff.sample(model, sch.pyramid(4, 5), 5)
    with pytest.raises(ValueError, match="last row"):
        diff.sample(model, sch.pyramid(4, 5)[:-1], 5, batch_size=1)
    with pytest.raises(ValueError, match="K-1"):
        diff.sample(model, sch.pyramid(4, 50), 50, batch_size=1)
    with pytest.raises(ValueError, match=r"diffusion.to\(device\)"):
        diff.sample(model, sch.pyramid(4, 5), 5, history=torch.randn(1, 4, D, device="meta"))


# ---------------------------------------------------------------------------- it learns (tiny)


def _synthetic_clips(num_clips: int, frames: int, seed: int = 0):
    """Smooth clips in raw units: per number an offset, a scale and a frequency; a phase per clip."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(frames, dtype=torch.float32)[None, :, None]
    offset = torch.randn(1, 1, D, generator=g) * 3
    scale = torch.rand(1, 1, D, generator=g) * 2 + 0.1
    freq = torch.rand(1, 1, D, generator=g) * 0.15 + 0.02
    phase = torch.rand(num_clips, 1, D, generator=g) * 2 * math.pi
    return offset + scale * torch.sin(2 * math.pi * freq * t + phase)


@pytest.fixture(scope="module")
def overfit():
    """A tiny model trained to memorise 4 labelled clips of 8 tokens (paper loss: min-SNR)."""
    torch.manual_seed(0)
    raw = _synthetic_clips(4, 8)
    mean, std = raw.mean(dim=(0, 1)), raw.std(dim=(0, 1))
    x0 = (raw - mean) / std
    cond = HashTextEncoder(dim=16).encode(["walk", "jog", "turn left", "kick"])
    cfg = UniPhysModelCfg(
        width=64, depth=2, heads=4, ffn=128, dropout=0.0, max_len=8, text_dim=16, cond_drop_prob=0.0
    )
    model, diff = UniPhysTransformer(cfg), Diffusion()
    steps = 2500
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.0)
    lr = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=3e-3, total_steps=steps, pct_start=0.1)
    xb, cb = x0.repeat(4, 1, 1), cond.repeat(4, 1)
    g = torch.Generator().manual_seed(0)
    first = None
    for _ in range(steps):
        out = diff.loss(model, xb, cb, generator=g)
        first = out.loss.item() if first is None else first
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        lr.step()
    model.eval()
    with torch.no_grad():
        evals = [diff.loss(model, x0, cond, generator=g) for _ in range(10)]
    return dict(
        model=model,
        diff=diff,
        x0=x0,
        raw=raw,
        mean=mean,
        std=std,
        cond=cond,
        first=first,
        loss=sum(e.loss.item() for e in evals) / len(evals),
        mse=sum(e.mse.item() for e in evals) / len(evals),
    )


def test_overfits_a_handful_of_clips(overfit):
    assert overfit["first"] > 1.0
    assert overfit["loss"] < 0.005 * overfit["first"]  # the weighted loss: near zero
    assert overfit["mse"] < 0.03  # x0 error, in units of the data's std


@pytest.mark.parametrize("schedule", ["autoregressive", "gradual", "full_sequence"])
def test_samples_of_the_overfit_model_lie_in_the_data_range(overfit, schedule):
    model, diff, x0, cond = overfit["model"], overfit["diff"], overfit["x0"], overfit["cond"]
    g = torch.Generator().manual_seed(0)
    plan = diff.sample(
        model, sch.make_schedule(schedule, 4, 5), 5, history=x0[:, :4], cond=cond, generator=g
    )
    raw = plan * overfit["std"] + overfit["mean"]  # de-normalised
    lo, hi = overfit["raw"].amin(dim=(0, 1)), overfit["raw"].amax(dim=(0, 1))
    span = hi - lo
    assert ((raw >= lo - 0.25 * span) & (raw <= hi + 0.25 * span)).float().mean() > 0.99
    assert ((raw >= lo - span) & (raw <= hi + span)).all()
    # each sample continues its own clip: closer to it than to any other clip (rms 1.36 apart);
    # full-sequence denoising (no clean token before the plan's first) is the least accurate
    dist = (plan[:, None] - x0[None, :, 4:]).square().mean(dim=(2, 3)).sqrt()  # (sample, clip)
    assert (dist.argmin(dim=1) == torch.arange(4)).all()
    assert dist.masked_fill(torch.eye(4, dtype=torch.bool), 9).min() > 1.2
    assert dist.diagonal().max() < (1.0 if schedule == "full_sequence" else 0.5)


def test_overfit_model_same_seed_same_samples(overfit):
    model, diff, x0, cond = overfit["model"], overfit["diff"], overfit["x0"], overfit["cond"]

    def draw(seed):
        g = torch.Generator().manual_seed(seed)
        schedule = sch.pyramid(4, 5)
        return diff.sample(
            model, schedule, 5, history=x0[:, :4], cond=cond, generator=g, guidance_scale=2.0
        )

    assert torch.equal(draw(7), draw(7))
    assert not torch.equal(draw(7), draw(8))
