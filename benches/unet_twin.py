#!/usr/bin/env python3
"""PyTorch twin of qemesh's U-Net training step (src/model/unet.rs, src/train/diffusion.rs),
for side-by-side throughput: `cargo bench --bench train -- --unet --twin` runs it right after
qemesh's own U-Net steps and prints the ratio. On its own:

    python3 benches/unet_twin.py [--steps 5] [--warmup 2] [--batch 16] [--threads 2]
                                 [--config unet_tiny|FILE.json] [--latent-channels 8]
                                 [--latent-n 8]

The module tree mirrors src/model/unet.rs, so the state-dict names are qemesh's parameter
names (time_embed.0.weight, down.0.res.0.conv1.weight, down.0.attn.qkv.weight,
mid.res1.time_emb_proj.bias, up.1.res.skip.weight, up.1.up.conv.weight, conv_out.bias, ...).
The step is the trainer's: uniform integer t, ε ~ N(0, 1), x_t = √ᾱ_t x_0 + √(1 - ᾱ_t) ε,
ε̂ = U-Net(x_t, t) in train mode (dropout on), L1(ε̂, ε), backward, loss read back, gradient
clipping, AdamW (the config's lr and weight decay). Unconditional, on random latents of the
VAE's latent shape (8 × 8³ for `tiny`).

Last line: `twin: {json}` with latents_per_s, ms_per_step, cpu_s_per_step, threads, torch.
"""
import argparse
import json
import math
import os
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MAX_PERIOD = 10_000.0  # src/ops/diffusion.rs


def groups_for(c):
    return max(1, min(32, c // 4))


def timestep_embedding(t, dim):
    # cos half then sin half, f_i = MAX_PERIOD^(-i / half) (ops::diffusion::timestep_embedding)
    half = dim // 2
    f = torch.exp(-math.log(MAX_PERIOD) * torch.arange(half, dtype=torch.float32) / half)
    a = t.float()[:, None] * f[None]
    return torch.cat([torch.cos(a), torch.sin(a)], dim=1)


def zero_(m):
    nn.init.zeros_(m.weight)
    nn.init.zeros_(m.bias)
    return m


class Down(nn.Module):
    def __init__(self, ci, co):
        super().__init__()
        self.conv = nn.Conv3d(ci, co, 3, stride=2, padding=1)

    def forward(self, x):
        return self.conv(x)


class Up(nn.Module):
    def __init__(self, ci, co):
        super().__init__()
        self.conv = nn.Conv3d(ci, co, 3, padding=1)

    def forward(self, x):
        return self.conv(F.interpolate(x, scale_factor=2, mode="nearest"))


class TimeResBlock(nn.Module):
    def __init__(self, ci, co, temb, dropout):
        super().__init__()
        self.norm1 = nn.GroupNorm(groups_for(ci), ci)
        self.conv1 = nn.Conv3d(ci, co, 3, padding=1)
        self.time_emb_proj = nn.Linear(temb, co)
        self.norm2 = nn.GroupNorm(groups_for(co), co)
        self.conv2 = zero_(nn.Conv3d(co, co, 3, padding=1))
        self.skip = nn.Conv3d(ci, co, 1) if ci != co else None
        self.dropout = nn.Dropout(dropout)

    def forward(self, x, temb_act):
        h = self.conv1(F.silu(self.norm1(x)))
        h = h + self.time_emb_proj(temb_act)[:, :, None, None, None]
        h = self.conv2(self.dropout(F.silu(self.norm2(h))))
        return (self.skip(x) if self.skip is not None else x) + h


class AttentionBlock(nn.Module):
    def __init__(self, c, heads):
        super().__init__()
        self.norm = nn.GroupNorm(groups_for(c), c)
        self.qkv = nn.Linear(c, 3 * c)
        self.proj_out = zero_(nn.Linear(c, c))
        self.heads = heads

    def forward(self, x):
        b, c = x.shape[:2]
        tokens = self.norm(x).reshape(b, c, -1).permute(0, 2, 1)  # [B, N, C]
        q, k, v = self.qkv(tokens).split(c, dim=2)
        split = lambda u: u.reshape(b, -1, self.heads, c // self.heads).transpose(1, 2)
        a = F.scaled_dot_product_attention(split(q), split(k), split(v))
        a = a.transpose(1, 2).reshape(b, -1, c)
        return x + self.proj_out(a).permute(0, 2, 1).reshape(x.shape)


class Unet(nn.Module):
    def __init__(self, cfg, latent_channels, latent_n):
        super().__init__()
        base, temb = cfg["base_channels"], cfg["time_embed_mult"] * cfg["base_channels"]
        chans = [m * base for m in cfg["channel_mult"]]
        drop, heads = cfg["dropout"], cfg["heads"]
        self.base = base
        self.time_embed = nn.Sequential(nn.Linear(base, temb), nn.SiLU(), nn.Linear(temb, temb))
        self.conv_in = nn.Conv3d(latent_channels, base, 3, padding=1)
        attn_at = lambda level: (latent_n >> level) <= cfg["attention_max_side"]
        self.down = nn.ModuleList()
        ch = base
        for i, co in enumerate(chans):
            level = nn.Module()
            level.res = nn.ModuleList(
                [TimeResBlock(ch if j == 0 else co, co, temb, drop) for j in range(cfg["res_blocks"])])
            level.attn = AttentionBlock(co, heads) if attn_at(i) else None
            level.down = Down(co, co) if i + 1 < len(chans) else None
            self.down.append(level)
            ch = co
        self.mid = nn.Module()
        self.mid.res1 = TimeResBlock(ch, ch, temb, drop)
        self.mid.attn = AttentionBlock(ch, heads)
        self.mid.res2 = TimeResBlock(ch, ch, temb, drop)
        # qemesh names the up levels by level index (up.{i}); keep that order in a dict
        ups = {}
        for i in reversed(range(len(chans))):
            co = chans[i]
            level = nn.Module()
            level.res = TimeResBlock(ch + co, co, temb, drop)
            level.attn = AttentionBlock(co, heads) if attn_at(i) else None
            level.up = Up(co, chans[i - 1]) if i > 0 else None
            ups[str(i)] = level
            ch = chans[i - 1] if i > 0 else co
        self.up = nn.ModuleDict(ups)
        self.up_order = [str(i) for i in reversed(range(len(chans)))]
        self.norm_out = nn.GroupNorm(groups_for(ch), ch)
        self.conv_out = zero_(nn.Conv3d(ch, latent_channels, 3, padding=1))

    def forward(self, x, t):
        temb = F.silu(self.time_embed(timestep_embedding(t, self.base)))
        h = self.conv_in(x)
        skips = []
        for level in self.down:
            for r in level.res:
                h = r(h, temb)
            if level.attn is not None:
                h = level.attn(h)
            skips.append(h)
            if level.down is not None:
                h = level.down(h)
        h = self.mid.res2(self.mid.attn(self.mid.res1(h, temb)), temb)
        for key in self.up_order:
            level = self.up[key]
            h = level.res(torch.cat([h, skips.pop()], dim=1), temb)
            if level.attn is not None:
                h = level.attn(h)
            if level.up is not None:
                h = level.up(h)
        return self.conv_out(F.silu(self.norm_out(h)))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--config", default="unet_tiny")
    ap.add_argument("--latent-channels", type=int, default=8)
    ap.add_argument("--latent-n", type=int, default=8)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    path = args.config if os.path.exists(args.config) else os.path.join(ROOT, "src/model/configs", args.config + ".json")
    with open(path) as f:
        cfg = json.load(f)
    b = args.batch or cfg["train"]["batch"]
    c, n = args.latent_channels, args.latent_n
    torch.manual_seed(0)
    model = Unet(cfg, c, n).train()
    nparams = sum(p.numel() for p in model.parameters())
    t = cfg["train"]
    opt = torch.optim.AdamW(model.parameters(), lr=t["lr"], weight_decay=t["weight_decay"])
    d = cfg["diffusion"]
    betas = torch.linspace(d["beta_start"], d["beta_end"], d["timesteps"], dtype=torch.float64)
    alpha_bar = torch.cumprod(1.0 - betas, 0).float()
    latents = torch.randn(2 * b, c, n, n, n)

    def step(i):
        x0 = latents[(i % 2) * b:][:b]
        ts = torch.randint(0, d["timesteps"], (b,))
        eps = torch.randn_like(x0)
        ab = alpha_bar[ts][:, None, None, None, None]
        x_t = ab.sqrt() * x0 + (1 - ab).sqrt() * eps
        # the config's target, as qemesh's trainer: ε or v = √ᾱ ε - √(1-ᾱ) x_0
        goal = eps if d.get("prediction", "epsilon") == "epsilon" else ab.sqrt() * eps - (1 - ab).sqrt() * x0
        loss = F.l1_loss(model(x_t, ts), goal)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        lv = loss.item()  # the trainer reads the loss back every step
        if not math.isfinite(lv):
            raise SystemExit(f"twin step {i}: non-finite loss {lv}")
        torch.nn.utils.clip_grad_norm_(model.parameters(), t["clip"])
        opt.step()

    for i in range(args.warmup):
        step(i)
    c0, w0 = time.process_time(), time.perf_counter()
    for i in range(args.steps):
        step(args.warmup + i)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    rate = args.steps * b / wall
    print(f"PyTorch {torch.__version__} U-Net twin ({cfg['name']}, {nparams} parameters, "
          f"{c}x{n}^3 latents, batch {b}, {args.threads} threads, {args.steps} steps): "
          f"{rate:.2f} latents/s, {1e3 * wall / args.steps:.0f} ms per step, "
          f"{cpu / args.steps:.2f} CPU-s per step")
    print("twin: " + json.dumps(dict(
        latents_per_s=rate, ms_per_step=1e3 * wall / args.steps, cpu_s_per_step=cpu / args.steps,
        threads=args.threads, parameters=nparams, torch=torch.__version__)))


if __name__ == "__main__":
    main()
