"""The ACT network: shapes, masks, every decoder layer learning, presets, golden output, checkpoints."""

import dataclasses

import numpy as np
import pytest
import torch

from policy_helpers import TINY
from rcmact_cli.core.errors import ConfigError, InputError
from rcmact_cli.policy.checkpoint import load_checkpoint, save_checkpoint
from rcmact_cli.policy.configuration import PRESETS, PolicyConfig, policy_config_from_dict, preset
from rcmact_cli.policy.modeling import ACTModel, Dropout, act_loss, attention, count_parameters, sine_2d


def batch(cfg, b=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(b, 5, generator=g)
    img = torch.randint(0, 256, (b, 2, cfg.image_height, cfg.image_width, 3), generator=g, dtype=torch.uint8)
    a = torch.randn(b, cfg.chunk, 5, generator=g)
    pad = torch.zeros(b, cfg.chunk, dtype=torch.bool)
    pad[0, 5:] = True
    return q, img, a, pad


def test_shapes_train_and_inference():
    torch.manual_seed(0)
    m = ACTModel(TINY, 5, 5, 2)
    q, img, a, pad = batch(TINY)
    pred, mu, logvar = m(q, img, a, pad)
    assert pred.shape == (3, TINY.chunk, 5) and mu.shape == logvar.shape == (3, TINY.latent_dim)
    m.eval()
    pred, mu, logvar = m(q, img)
    assert pred.shape == (3, TINY.chunk, 5) and mu is None


def test_every_decoder_layer_gets_gradient():
    """The original ACT read only decoder layer 0 (act#25): layers 2..n had no gradient."""
    cfg = dataclasses.replace(TINY, n_decoder_layers=3, dropout=0.0)
    torch.manual_seed(0)
    m = ACTModel(cfg, 5, 5, 2)
    q, img, a, pad = batch(cfg)
    pred, mu, logvar = m(q, img, a, pad)
    act_loss(pred, a, pad, mu, logvar)["loss"].backward()
    for i, layer in enumerate(m.decoder_layers):
        for name, p in layer.named_parameters():
            if i == 0 and name.split(".")[0] in ("self_attn", "norm1"):
                # Layer 0's self-attention block sees the all-zero decoder input (ACT/DETR), so it is
                # constant by construction; its cross-attention and feed-forward still learn.
                continue
            assert p.grad is not None and p.grad.abs().sum() > 0, f"decoder layer {i} {name} got no gradient"
    for name, p in m.named_parameters():
        if name == "decoder_layers.0.self_attn.in_proj_weight":
            continue  # ... which is why it is computed in closed form from the biases (no weights used)
        assert p.grad is not None, f"{name} got no gradient"


def test_shortcuts_equal_the_full_computation():
    """The CVAE's CLS-only last layer and the first decoder layer's closed-form self-attention
    give what the full layers give (eval mode: no dropout)."""
    torch.manual_seed(0)
    m = ACTModel(dataclasses.replace(TINY, n_vae_layers=2), 5, 5, 2).eval()
    for p in m.parameters():  # biases are zero-initialised in MultiheadAttention: make them matter
        p.data += 0.1 * torch.randn_like(p)
    g = torch.Generator().manual_seed(1)
    b, s, d = 3, TINY.chunk + 2, TINY.dim_model
    x, pos = torch.randn(b, s, d, generator=g), torch.randn(1, s, d, generator=g)
    pad = torch.zeros(b, s, dtype=torch.bool)
    pad[0, 7:] = True
    layer = m.vae_layers[-1]
    assert torch.allclose(layer(x, pos, pad, rows=1), layer(x, pos, pad)[:, :1], atol=1e-5)
    dec = m.decoder_layers[0]
    y0 = torch.zeros(b, TINY.chunk, d)
    qpos, mem, mpos = m.query_embed.weight[None], torch.randn(b, 9, d, generator=g), torch.randn(1, 9, d, generator=g)
    full = dec(y0, qpos, mem, mpos)
    assert torch.allclose(dec(y0, qpos, mem, mpos, zero_input=True), full, atol=1e-5)
    assert not torch.allclose(full[:, 0], full[:, 1])  # the test is not vacuous: queries differ


@pytest.mark.parametrize("case", ["self", "self_padded", "cross", "cls_rows"])
def test_attention_equals_the_multihead_attention_module(case):
    """`attention` (batch-first projections + scaled_dot_product_attention) gives the module's
    output and the same gradients, with q is k, a key padding mask, and distinct q / k / v."""
    torch.manual_seed(0)
    mha = torch.nn.MultiheadAttention(16, 4, batch_first=True)
    for p in mha.parameters():
        p.data += 0.1 * torch.randn_like(p)  # non-zero biases
    g = torch.Generator().manual_seed(1)
    x, y = torch.randn(3, 7, 16, generator=g), torch.randn(3, 5, 16, generator=g)
    pad = None
    if case == "self_padded":
        pad = torch.zeros(3, 7, dtype=torch.bool)
        pad[0, 4:] = pad[2, 6:] = True
    q, k, v = {"self": (x, x, y[:, :0].new_ones(3, 7, 16)), "self_padded": (x, x, x),
               "cross": (y, x, x * 2), "cls_rows": (x[:, :1], x, x)}.get(case)
    outs = []
    for fn in (lambda: attention(mha, q, k, v, pad),
               lambda: mha(q, k, v, key_padding_mask=pad, need_weights=False)[0]):
        mha.zero_grad()
        out = fn()
        out.square().sum().backward()
        outs.append((out.detach(), torch.cat([p.grad.flatten() for p in mha.parameters()])))
    assert torch.allclose(outs[0][0], outs[1][0], atol=1e-6)
    assert torch.allclose(outs[0][1], outs[1][1], rtol=1e-5, atol=1e-5)
    if pad is not None:  # a padded key changes nothing
        v2 = v.clone()
        v2[0, 5] += 100.0
        assert torch.allclose(attention(mha, q, k, v2, pad)[0], outs[0][0][0], atol=1e-5)


def test_loss_ignores_padded_entries_and_averages_over_valid_ones():
    pred = torch.zeros(1, 4, 2)
    target = torch.ones(1, 4, 2)
    pad = torch.tensor([[False, False, True, True]])
    target2 = target.clone()
    target2[0, 2:] = 100.0  # changing padded targets changes nothing
    l1 = act_loss(pred, target, pad, None, None)["recon"]
    l2 = act_loss(pred, target2, pad, None, None)["recon"]
    assert float(l1) == pytest.approx(1.0) and float(l2) == pytest.approx(1.0)
    assert float(act_loss(pred, target * 2, pad, None, None, kind="l1")["recon"]) == pytest.approx(2.0)


def test_kl_is_zero_at_the_prior_and_positive_elsewhere():
    z = torch.zeros(2, 4)
    assert float(act_loss(torch.zeros(2, 1, 1), torch.zeros(2, 1, 1), torch.zeros(2, 1, dtype=bool), z, z)["kl"]) == 0
    kl = act_loss(torch.zeros(2, 1, 1), torch.zeros(2, 1, 1), torch.zeros(2, 1, dtype=bool), z + 1, z)["kl"]
    assert float(kl) == pytest.approx(0.5 * 4)  # 0.5 * mu^2 summed over 4 latent dims


def test_cvae_encoder_masks_padded_actions():
    torch.manual_seed(0)
    m = ACTModel(TINY, 5, 5, 2).eval()
    q, img, a, pad = batch(TINY)
    mu1, _ = m.encode_latent(q, a, pad)
    a2 = a.clone()
    a2[0, 5:] += 50.0  # only padded entries of sample 0
    mu2, _ = m.encode_latent(q, a2, pad)
    assert torch.allclose(mu1, mu2, atol=1e-5)
    a2[0, 0] += 5.0
    assert not torch.allclose(mu1, m.encode_latent(q, a2, pad)[0], atol=1e-4)


def test_camera_embedding_tells_views_apart():
    torch.manual_seed(0)
    m = ACTModel(TINY, 5, 5, 2).eval()
    q, img, _, _ = batch(TINY)
    swapped = img.flip(1)
    assert not torch.allclose(m(q, img)[0], m(q, swapped)[0], atol=1e-5)


def test_sine_positions_are_distinct_per_cell():
    pos = sine_2d(3, 4, 32)
    assert pos.shape == (12, 32)
    assert torch.cdist(pos, pos).add(torch.eye(12) * 10).min() > 1e-3


def golden_forward(cfg: PolicyConfig) -> torch.Tensor:
    """The chunk (2, K, 5) of a seed-0 model of `cfg` on seeded random states and stereo frames."""
    torch.manual_seed(0)
    m = ACTModel(cfg, 5, 5, 2).eval()
    g = torch.Generator().manual_seed(1)
    q = torch.randn(2, 5, generator=g)
    img = torch.randint(0, 256, (2, 2, cfg.image_height, cfg.image_width, 3), generator=g, dtype=torch.uint8)
    with torch.no_grad():
        return m(q, img)[0]


def test_golden_output_of_a_fixed_seed_model():
    """Pins the network's numbers so a silent change to the model shows up here.

    Regenerate (only after an intended model change) with:
        torch.manual_seed(0); m = ACTModel(TINY, 5, 5, 2).eval()
        g = torch.Generator().manual_seed(1); q = torch.randn(2, 5, generator=g)
        img = torch.randint(0, 256, (2, 2, 24, 32, 3), generator=g, dtype=torch.uint8)
        out = m(q, img)[0]; print(out[0, 0].tolist(), out.sum(), out[1, -1].sum())
    """
    out = golden_forward(TINY)
    assert out.shape == (2, 8, 5)
    np.testing.assert_allclose(out[0, 0].numpy(), [-0.083268, 0.148126, -0.092758, -1.094555, 0.0608], atol=2e-4)
    assert float(out.sum()) == pytest.approx(-16.72679, abs=2e-3)
    assert float(out[1, -1].sum()) == pytest.approx(-1.124361, abs=2e-4)


def test_golden_output_of_the_deployed_cpu_preset():
    """Pins the cpu preset's path (16 spatial-softmax keypoints and a pooled token per camera,
    96x72 frames), the network every reproduction trains and deploys.

    Regenerate (only after an intended model change) with:
        torch.manual_seed(0); m = ACTModel(PRESETS["cpu"], 5, 5, 2).eval()
        g = torch.Generator().manual_seed(1); q = torch.randn(2, 5, generator=g)
        img = torch.randint(0, 256, (2, 2, 72, 96, 3), generator=g, dtype=torch.uint8)
        out = m(q, img)[0]; print(out[0, 0].tolist(), out.sum(), out[1, -1].sum())
    """
    out = golden_forward(PRESETS["cpu"])
    assert out.shape == (2, 90, 5)
    np.testing.assert_allclose(out[0, 0].numpy(), [-0.812872, 0.195732, -0.856196, 0.654833, 0.461581], atol=2e-4)
    assert float(out.sum()) == pytest.approx(-46.56045, abs=5e-3)
    assert float(out[1, -1].sum()) == pytest.approx(-0.266102, abs=2e-4)


def test_presets_build_and_paper_is_resnet18_with_seven_decoder_layers():
    cpu, paper = PRESETS["cpu"], PRESETS["paper"]
    assert cpu.chunk == paper.chunk == 90 and cpu.kl_weight == 0.5 and cpu.lr == 3e-4 and cpu.batch_size == 32
    assert (cpu.beta1, cpu.beta2) == (0.9, 0.95) and cpu.dropout == 0.1
    assert paper.backbone == "resnet18" and paper.n_decoder_layers == 7 and paper.dim_model == 512
    # the paper preset's network on a small image, to keep the test quick
    small_paper = dataclasses.replace(paper, image_width=64, image_height=64, chunk=4)
    m = ACTModel(small_paper, 5, 5, 2).eval()
    assert count_parameters(m) > 40e6
    out = m(torch.zeros(1, 5), torch.zeros(1, 2, 64, 64, 3, dtype=torch.uint8))[0]
    assert out.shape == (1, 4, 5)
    assert count_parameters(ACTModel(cpu, 5, 5, 2)) < 2e6


def test_config_validation_names_the_field():
    with pytest.raises(ConfigError, match="--n-heads"):
        PolicyConfig(dim_model=30, n_heads=4)
    with pytest.raises(ConfigError, match="--loss"):
        preset("cpu", loss="huber")
    with pytest.raises(ConfigError, match="--preset"):
        preset("gpu")
    with pytest.raises(ConfigError, match="--chunk"):
        PolicyConfig(chunk=0)
    assert policy_config_from_dict(dataclasses.asdict(TINY)) == TINY
    with pytest.raises(ConfigError):
        policy_config_from_dict({**dataclasses.asdict(TINY), "bogus": 1})


def test_checkpoint_round_trip_and_bad_files(tmp_path):
    torch.manual_seed(0)
    m = ACTModel(TINY, 5, 5, 2)
    payload = {"policy_config": dataclasses.asdict(TINY), "model": m.state_dict(), "stats": {}, "cameras": ["l", "r"],
               "rate_hz": 15.0, "state_dim": 5, "action_dim": 5}
    p = tmp_path / "c.pt"
    save_checkpoint(p, payload)
    d = load_checkpoint(p)
    assert d["format"] == "rcmact-policy" and torch.equal(d["model"]["action_head.weight"], m.action_head.weight)
    # corrupted: truncated file
    bad = tmp_path / "bad.pt"
    bad.write_bytes(p.read_bytes()[:200])
    with pytest.raises(InputError, match="corrupted"):
        load_checkpoint(bad)
    # another version
    save_checkpoint(tmp_path / "v2.pt", {**payload, "format_version": 2})
    with pytest.raises(InputError, match="format_version"):
        load_checkpoint(tmp_path / "v2.pt")
    # not a policy checkpoint
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="expected 'rcmact-policy'"):
        load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(InputError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    # an interrupted save leaves the old file intact
    class Boom:
        def __reduce__(self):
            raise RuntimeError("disk full")
    with pytest.raises(RuntimeError):
        save_checkpoint(p, {**payload, "x": Boom()})
    assert load_checkpoint(p)["rate_hz"] == 15.0
    assert [x.name for x in tmp_path.iterdir() if x.name.startswith(".")] == []


def test_spatial_softmax_finds_the_peak():
    """A sharp logit peak at cell (row 1, col 3) of a 3x5 map sits at (x, y) = (0.5, 0) in [-1, 1]."""
    import torch

    from rcmact_cli.policy.modeling import spatial_softmax

    logits = torch.full((1, 2, 3, 5), -50.0)
    logits[0, 0, 1, 3] = 50.0
    logits[0, 1, 0, 0] = 50.0
    kp = spatial_softmax(logits, torch.tensor(1.0))
    assert torch.allclose(kp[0, 0], torch.tensor([0.5, 0.0]), atol=1e-4)
    assert torch.allclose(kp[0, 1], torch.tensor([-1.0, -1.0]), atol=1e-4)
    flat = spatial_softmax(torch.zeros(1, 1, 3, 5), torch.tensor(1.0))
    assert torch.allclose(flat[0, 0], torch.zeros(2), atol=1e-6)  # uniform: the centre


def test_dropout_drops_its_fraction_uniformly_and_keeps_the_mean():
    d = Dropout(0.1).train()
    torch.manual_seed(0)
    x = torch.ones(3, 1001, 7)  # numel not a multiple of 8
    y = d(x)
    kept = y != 0
    p_drop = 26 / 256  # threshold round(0.1 * 256) on uniform bytes
    assert abs(1 - kept.float().mean().item() - p_drop) < 0.004
    assert torch.allclose(y[kept], torch.full_like(y[kept], 256 / 230))  # inverted scaling
    assert abs(y.mean().item() - 1.0) < 0.01  # mean preserved
    for pos in range(8):  # every byte of the 64-bit draws is uniform, not only the low ones
        sub = kept.flatten()[pos::8].float().mean().item()
        assert abs(1 - sub - p_drop) < 0.01, pos
    torch.manual_seed(0)
    assert torch.equal(d(x), y)  # seeded
    assert torch.equal(d.eval()(x), x)



def test_configs_with_retired_options_load_only_where_they_were_off():
    d = dataclasses.asdict(TINY)
    assert policy_config_from_dict({**d, "aim_aux": 0.0, "pooled_token": True}) == TINY
    with pytest.raises(ConfigError, match="retired"):
        policy_config_from_dict({**d, "aim_aux": 1.0})
    with pytest.raises(ConfigError, match="unknown"):
        policy_config_from_dict({**d, "warp": 2})
