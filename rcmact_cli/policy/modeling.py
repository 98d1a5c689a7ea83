"""The RCM-ACT network: ACT (Zhao et al. 2023) as the paper uses it, in one file.

Shape letters: B batch, N cameras, H/W image height/width, C channels, h/w feature-map
height/width, S tokens, D dim_model, K chunk length, A action dim, L latent dim.

The realignment into C0 happens before the data reaches this module (calibrate stage in
training, `runtime.Policy` in deployment); the network itself is ACT with three deliberate
departures from the original code, each cited where it happens:
* every decoder layer feeds the action head (the original took layer 0's output, act#25);
* each camera gets a learned embedding added to its 2-D sine positions (the original gives
  both views the same positions, so the encoder cannot tell left from right);
* the reconstruction loss averages over valid (non-padded) entries only (lerobot PR #3442).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from rcmact_cli.policy.configuration import PolicyConfig


# --- backbones ---------------------------------------------------------------------------
def conv_relu(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    # No BatchNorm in the small CNN: on 2 CPU cores it cost ~15% of a training step (profiled)
    # and four conv layers train well without it.
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1), nn.ReLU(inplace=True))


class SmallCNN(nn.Module):
    """A 3x3-conv stack for CPU training: stride-2 stages down to `stride`, then one stride-1 stage."""

    def __init__(self, width: int, stride: int):
        super().__init__()
        n_down = int(math.log2(stride))
        chans = [3] + [width * min(2 ** i, 2) for i in range(n_down)]
        layers = [conv_relu(chans[i], chans[i + 1], 2) for i in range(n_down)]
        layers.append(conv_relu(chans[-1], chans[-1], 1))
        self.body = nn.Sequential(*layers)
        self.out_channels = chans[-1]
        self.mid_channels = chans[min(2, n_down)]  # channels of the stride-4 map

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)  # (B', C, h, w)

    def forward_with_mid(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The final map and the stride-4 map (after the second stride-2 stage)."""
        mid = None
        for i, layer in enumerate(self.body):
            x = layer(x)
            if i == 1:
                mid = x  # (B', C_mid, H/4, W/4)
        return x, mid  # (B', C, h, w), (B', C_mid, H/4, W/4)


def spatial_softmax(logits: torch.Tensor, temperature: torch.Tensor) -> torch.Tensor:
    """Expected (x, y) in [-1, 1] of each channel's softmax over the map (Levine et al. 2016).

    logits (B', K, h, w) -> (B', K, 2). Soft-argmax makes each keypoint a coordinate the
    transformer can read linearly: location enters the token's content, not only its key.
    """
    b, k, h, w = logits.shape
    p = torch.softmax(logits.flatten(2) / temperature, dim=-1)  # (B', K, h*w)
    ys = torch.linspace(-1.0, 1.0, h, device=logits.device)
    xs = torch.linspace(-1.0, 1.0, w, device=logits.device)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    grid = torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=-1)  # (h*w, 2)
    return p @ grid  # (B', K, 2)


class BasicBlock(nn.Module):
    """ResNet basic block (He et al. 2016)."""

    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.down = None
        if stride != 1 or c_in != c_out:
            self.down = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.down is None else self.down(x)
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        return F.relu(self.bn2(self.conv2(y)) + identity, inplace=True)


class ResNet18(nn.Module):
    """ResNet-18 up to layer4 (stride 32), as ACT uses it; trained from scratch (no weights downloaded)."""

    def __init__(self, width: int = 64):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, width, 7, 2, 3, bias=False), nn.BatchNorm2d(width),
                                  nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1))
        chans = [width, width * 2, width * 4, width * 8]
        blocks, c_in = [], width
        for i, c in enumerate(chans):
            blocks += [BasicBlock(c_in, c, 1 if i == 0 else 2), BasicBlock(c, c, 1)]
            c_in = c
        self.layers = nn.Sequential(*blocks)
        self.out_channels = chans[-1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(self.stem(x))  # (B', 8*width, H/32, W/32)


# --- positions ---------------------------------------------------------------------------
def sine_2d(h: int, w: int, dim: int, temperature: float = 10000.0) -> torch.Tensor:
    """DETR 2-D sine positions, normalised to 2*pi over the map: (h*w, dim), first half y, second x."""
    y = (torch.arange(h, dtype=torch.float32) + 1) / h * 2 * math.pi  # (h,)
    x = (torch.arange(w, dtype=torch.float32) + 1) / w * 2 * math.pi  # (w,)
    n = dim // 2
    freq = temperature ** (2 * (torch.arange(n) // 2) / n)  # (n,)
    py = y[:, None] / freq  # (h, n)
    px = x[:, None] / freq  # (w, n)
    py = torch.stack([py[:, 0::2].sin(), py[:, 1::2].cos()], dim=2).flatten(1)  # (h, n)
    px = torch.stack([px[:, 0::2].sin(), px[:, 1::2].cos()], dim=2).flatten(1)  # (w, n)
    pos = torch.cat([py[:, None, :].expand(h, w, n), px[None, :, :].expand(h, w, n)], dim=2)
    return pos.reshape(h * w, dim)  # (h*w, D)


def sine_1d(length: int, dim: int) -> torch.Tensor:
    """The fixed 1-D sinusoid table of the CVAE encoder (ACT's get_sinusoid_encoding_table)."""
    pos = torch.arange(length, dtype=torch.float32)[:, None]  # (S, 1)
    i = torch.arange(dim)[None, :]  # (1, D)
    angle = pos / 10000 ** (2 * (i // 2) / dim)  # (S, D)
    return torch.where(i % 2 == 0, angle.sin(), angle.cos())  # (S, D)


class Dropout(nn.Module):
    """Inverted dropout from a uint8 random mask: same semantics as nn.Dropout, ~10x cheaper on CPU,
    where drawing the Bernoulli mask (not the model's matmuls) dominated a training step (profiled)."""

    def __init__(self, p: float):
        super().__init__()
        self.p = p
        self.threshold = int(round(p * 256))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.threshold == 0:
            return x
        # Uniform random bytes, eight per 64-bit draw over the full int64 range (4x cheaper than
        # randint's one draw per uint8; a plain random_() would leave every eighth byte's top bit 0).
        n = x.numel()
        bits = torch.empty((n + 7) // 8, dtype=torch.int64, device=x.device).random_(-2 ** 63, None)
        keep = bits.view(torch.uint8)[:n].view(x.shape) >= self.threshold
        # One float mask with the scale folded in: one multiply forward and one backward (x * keep *
        # scale promoted the bool mask to float in both passes and multiplied twice).
        return x * keep.to(x.dtype).mul_(256.0 / (256 - self.threshold))


# --- transformer layers (DETR style: positions added to queries and keys, never values) ---
def attention(mha: nn.MultiheadAttention, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
              key_padding_mask: torch.Tensor | None = None) -> torch.Tensor:
    """nn.MultiheadAttention's computation on batch-first tensors, with its own parameters.

    q (B, Sq, D), k and v (B, Sk, D) -> (B, Sq, D). Projects batch-first (one matmul for q and
    k when they are the same tensor) and calls scaled_dot_product_attention on (B, H, S, Dh)
    views, so none of the (S, B, D) transposes and copies of the module's own forward are
    made: same function, same state dict, ~3 % of a cpu-preset training step saved (profiled).
    key_padding_mask (B, Sk), True = ignore, as for the module.
    """
    b, sq, d = q.shape
    h = mha.num_heads
    w, bias = mha.in_proj_weight, mha.in_proj_bias
    if q is k:
        qk = F.linear(q, w[:2 * d], bias[:2 * d])  # (B, Sq, 2D)
        qp, kp = qk[..., :d], qk[..., d:]
    else:
        qp, kp = F.linear(q, w[:d], bias[:d]), F.linear(k, w[d:2 * d], bias[d:2 * d])
    vp = F.linear(v, w[2 * d:], bias[2 * d:])  # (B, Sk, D)
    sk = kp.shape[1]
    heads = lambda t, s: t.reshape(b, s, h, d // h).transpose(1, 2)  # noqa: E731  (B, H, S, Dh)
    mask = None if key_padding_mask is None else ~key_padding_mask[:, None, None, :]  # (B, 1, 1, Sk) True = attend
    o = F.scaled_dot_product_attention(heads(qp, sq), heads(kp, sk), heads(vp, sk), attn_mask=mask,
                                       dropout_p=mha.dropout if mha.training else 0.0)  # (B, H, Sq, Dh)
    return mha.out_proj(o.transpose(1, 2).reshape(b, sq, d))  # (B, Sq, D)



class EncoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ff: int, p: float, p_attn: float):
        super().__init__()
        self.attn = nn.MultiheadAttention(d, heads, dropout=p_attn, batch_first=True)
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.ReLU(inplace=True), Dropout(p), nn.Linear(ff, d))
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop1, self.drop2 = Dropout(p), Dropout(p)

    def forward(self, x: torch.Tensor, pos: torch.Tensor, pad: torch.Tensor | None = None,
                rows: int | None = None) -> torch.Tensor:
        """Attend over all S tokens; with `rows`, return only the first `rows` outputs (B, rows, D)
        and compute nothing else for the other tokens (the CVAE's last layer needs only CLS)."""
        k = x + pos  # (B, S, D)
        q = k if rows is None else k[:, :rows]  # queries (B, S or rows, D)
        a = attention(self.attn, q, k, x, pad)  # (B, S or rows, D)
        x = x if rows is None else x[:, :rows]
        x = self.norm1(x + self.drop1(a))
        return self.norm2(x + self.drop2(self.ff(x)))  # (B, S or rows, D)


class DecoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ff: int, p: float, p_attn: float):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=p_attn, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(d, heads, dropout=p_attn, batch_first=True)
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.ReLU(inplace=True), Dropout(p), nn.Linear(ff, d))
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop1, self.drop2, self.drop3 = Dropout(p), Dropout(p), Dropout(p)

    def forward(self, x: torch.Tensor, query_pos: torch.Tensor, memory: torch.Tensor,
                memory_pos: torch.Tensor, zero_input: bool = False) -> torch.Tensor:
        if zero_input and (self.self_attn.dropout == 0 or not self.training):
            # x == 0 (the first layer, DETR/ACT): every value is the bias b_v and attention weights
            # sum to 1, so self-attention returns out_proj(b_v) at every query, whatever it attends
            # (with attention dropout in training the weights no longer sum to 1: computed in full).
            d = x.shape[-1]
            sa = self.self_attn.out_proj(self.self_attn.in_proj_bias[2 * d:]).expand_as(x)  # (B, K, D)
        else:
            q = x + query_pos  # (B, K, D)
            sa = attention(self.self_attn, q, q, x)  # (B, K, D)
        x = self.norm1(x + self.drop1(sa))
        a = attention(self.cross_attn, x + query_pos, memory + memory_pos, memory)  # (B, K, D)
        x = self.norm2(x + self.drop2(a))
        return self.norm3(x + self.drop3(self.ff(x)))  # (B, K, D)


# --- the model ---------------------------------------------------------------------------
class ACTModel(nn.Module):
    """CVAE encoder q(z | a_{t:t+k}, q_t) and decoder pi(a_{t:t+k} | o_t, z).

    Inputs are normalised proprioception and actions (runtime/data apply the checkpoint's
    statistics) and raw uint8 frames, which the model scales to [0, 1] and normalises with
    the per-channel training statistics held as buffers.
    """

    def __init__(self, cfg: PolicyConfig, state_dim: int, action_dim: int, n_cameras: int,
                 image_mean: tuple[float, float, float] = (0.5, 0.5, 0.5),
                 image_std: tuple[float, float, float] = (0.25, 0.25, 0.25)):
        super().__init__()
        self.cfg, self.state_dim, self.action_dim, self.n_cameras = cfg, state_dim, action_dim, n_cameras
        d, k = cfg.dim_model, cfg.chunk
        self.register_buffer("image_mean", torch.tensor(image_mean, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor(image_std, dtype=torch.float32).view(1, 3, 1, 1))
        # CVAE encoder (training only)
        self.vae_cls = nn.Embedding(1, d)
        self.vae_state = nn.Linear(state_dim, d)
        self.vae_action = nn.Linear(action_dim, d)
        self.vae_layers = nn.ModuleList(EncoderLayer(d, cfg.n_heads, cfg.dim_feedforward, cfg.dropout, cfg.attn_dropout)
                                        for _ in range(cfg.n_vae_layers))
        self.vae_out = nn.Linear(d, 2 * cfg.latent_dim)
        self.register_buffer("vae_pos", sine_1d(k + 2, d)[None], persistent=False)  # (1, K+2, D)
        # observation encoder
        self.backbone = (SmallCNN(cfg.backbone_width, cfg.backbone_stride) if cfg.backbone == "small"
                         else ResNet18(cfg.backbone_width))
        self.image_proj = nn.Conv2d(self.backbone.out_channels, d, 1)
        if cfg.keypoints:
            self.keypoint_logits = nn.Conv2d(self.backbone.mid_channels, cfg.keypoints, 1)
            self.keypoint_temperature = nn.Parameter(torch.ones(()))
            self.keypoint_proj = nn.Linear(2, d)
            self.keypoint_embed = nn.Embedding(cfg.keypoints + 1, d)  # which keypoint; last = pooled token
        self.camera_embed = nn.Embedding(n_cameras, d)
        self.latent_proj = nn.Linear(cfg.latent_dim, d)
        self.state_proj = nn.Linear(state_dim, d)
        self.token_pos = nn.Embedding(2, d)  # learned positions of the z and q_t tokens
        self.encoder_layers = nn.ModuleList(EncoderLayer(d, cfg.n_heads, cfg.dim_feedforward, cfg.dropout, cfg.attn_dropout)
                                            for _ in range(cfg.n_encoder_layers))
        # action decoder
        self.query_embed = nn.Embedding(k, d)
        self.decoder_layers = nn.ModuleList(DecoderLayer(d, cfg.n_heads, cfg.dim_feedforward, cfg.dropout, cfg.attn_dropout)
                                            for _ in range(cfg.n_decoder_layers))
        if cfg.attn_dropout == 0:
            # Layer 0's self-attention is computed in closed form from its biases (DecoderLayer), so its
            # q/k/v weights take no part in training: frozen, which DistributedDataParallel requires of
            # parameters that produce no gradient. They stay in the state dict and parameter counts.
            self.decoder_layers[0].self_attn.in_proj_weight.requires_grad_(False)
        self.decoder_norm = nn.LayerNorm(d)
        self.action_head = nn.Linear(d, action_dim)
        self._pos_cache: dict[tuple[int, int], torch.Tensor] = {}

    def image_tokens(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Backbone features of every camera as tokens, with their positions."""
        b, n, h_img, w_img, _ = images.shape  # (B, N, H, W, 3) uint8 or float in 0..255
        x = images.reshape(b * n, h_img, w_img, 3).permute(0, 3, 1, 2).float() / 255.0  # (B*N, 3, H, W)
        x = (x - self.image_mean) / self.image_std
        if self.cfg.keypoints:
            return self.keypoint_tokens(x, b, n)
        f = self.image_proj(self.backbone(x))  # (B*N, D, h, w)
        _, d, h, w = f.shape
        tokens = f.flatten(2).transpose(1, 2).reshape(b, n * h * w, d)  # (B, N*h*w, D)
        if (h, w) not in self._pos_cache:
            self._pos_cache[(h, w)] = sine_2d(h, w, d).to(f.device)
        pos = self._pos_cache[(h, w)][None] + self.camera_embed.weight[:, None, :]  # (N, h*w, D)
        return tokens, pos.reshape(1, n * h * w, d)  # (B, N*h*w, D), (1, N*h*w, D)

    def keypoint_tokens(self, x: torch.Tensor, b: int, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """K keypoint tokens (content = projected (x, y) in the frame) and one token per camera of
        the mean-pooled final map (a summary of the whole view), with their positions."""
        final, mid = self.backbone.forward_with_mid(x)  # (B*N, C, h, w), (B*N, C_mid, H/4, W/4)
        kp = spatial_softmax(self.keypoint_logits(mid), self.keypoint_temperature)  # (B*N, K, 2)
        tokens = self.keypoint_proj(kp)  # (B*N, K, D)
        pooled = self.image_proj(final).mean(dim=(2, 3))[:, None]  # (B*N, 1, D)
        tokens = torch.cat([tokens, pooled], dim=1)  # (B*N, K+1, D)
        t, d = tokens.shape[1], tokens.shape[2]
        pos = self.keypoint_embed.weight[None, :t] + self.camera_embed.weight[:, None, :]  # (N, T, D)
        return tokens.reshape(b, n * t, d), pos.reshape(1, n * t, d)  # (B, N*T, D), (1, N*T, D)

    def encode_latent(self, qpos: torch.Tensor, actions: torch.Tensor,
                      is_pad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """q(z | a_{t:t+k}, q_t): mu and log-variance from the CLS token."""
        b = qpos.shape[0]
        x = torch.cat([self.vae_cls.weight[None].expand(b, 1, -1),  # (B, 1, D)
                       self.vae_state(qpos)[:, None],  # (B, 1, D)
                       self.vae_action(actions)], dim=1)  # (B, K+2, D)
        pad = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=qpos.device), is_pad], dim=1)  # (B, K+2)
        last = len(self.vae_layers) - 1
        for i, layer in enumerate(self.vae_layers):
            x = layer(x, self.vae_pos, pad, rows=1 if i == last else None)  # last: CLS only, (B, 1, D)
        stats = self.vae_out(x[:, 0])  # (B, 2L)
        return stats.chunk(2, dim=1)  # (B, L), (B, L)

    def forward(self, qpos: torch.Tensor, images: torch.Tensor, actions: torch.Tensor | None = None,
                is_pad: torch.Tensor | None = None, latent: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Predict the chunk (B, K, A); with `actions` (training) also return mu, logvar of z
        (None, None at inference). At inference z is `latent` (B, L) if given, else 0."""
        b = qpos.shape[0]  # qpos (B, A_state), images (B, N, H, W, 3), actions (B, K, A)
        if actions is not None:
            if is_pad is None:
                is_pad = torch.zeros(actions.shape[:2], dtype=torch.bool, device=qpos.device)
            mu, logvar = self.encode_latent(qpos, actions, is_pad)
            z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()  # (B, L) reparameterised
        else:
            mu = logvar = None
            # z = 0 at inference (ACT), or a given draw (the runtime's `latent = "sample"`)
            z = qpos.new_zeros(b, self.cfg.latent_dim) if latent is None else latent  # (B, L)
        img, img_pos = self.image_tokens(images)
        x = torch.cat([self.latent_proj(z)[:, None], self.state_proj(qpos)[:, None], img], dim=1)  # (B, S, D)
        pos = torch.cat([self.token_pos.weight[None], img_pos], dim=1)  # (1, S, D)
        for layer in self.encoder_layers:
            x = layer(x, pos)
        query_pos = self.query_embed.weight[None]  # (1, K, D)
        y = torch.zeros(b, self.cfg.chunk, self.cfg.dim_model, device=qpos.device)  # (B, K, D)
        for i, layer in enumerate(self.decoder_layers):  # every layer, output of the last one is used
            y = layer(y, query_pos, x, pos, zero_input=i == 0)
        out = self.action_head(self.decoder_norm(y))  # (B, K, A)
        return out, mu, logvar


def act_loss(pred: torch.Tensor, target: torch.Tensor, is_pad: torch.Tensor, mu: torch.Tensor | None,
             logvar: torch.Tensor | None, kind: str = "mse", kl_weight: float = 0.5) -> dict[str, torch.Tensor]:
    """Reconstruction over valid entries only (paper: MSE) plus kl_weight * KL(q || N(0, I))."""
    valid = (~is_pad).unsqueeze(-1).to(pred.dtype)  # (B, K, 1)
    err = (pred - target).abs() if kind == "l1" else (pred - target) ** 2  # (B, K, A)
    recon = (err * valid).sum() / (valid.sum() * pred.shape[-1]).clamp(min=1.0)
    if mu is None:
        kl = pred.new_zeros(())
    else:
        kl = (-0.5 * (1 + logvar - mu ** 2 - logvar.exp())).sum(dim=1).mean()  # summed over L, batch mean
    return {"loss": recon + kl_weight * kl, "recon": recon, "kl": kl}


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())  # frozen ones too: they are in every checkpoint
