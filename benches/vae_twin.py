#!/usr/bin/env python3
"""PyTorch twin of qemesh's tiny VAE training step (docs/model.md, "The VAE": the tiny config,
exactly"), for side-by-side throughput: `cargo bench --bench train -- --twin` runs it right
after qemesh's own steps and prints the ratio. On its own:

    python3 benches/vae_twin.py [--steps 5] [--warmup 2] [--batch 8] [--threads 2]
                                [--config tiny|FILE.json] [--check DIR]

The network reads qemesh's config JSON (src/model/configs/<name>.json) and builds the same
module tree, so its state-dict names are qemesh's parameter names (encoder.stem.weight,
encoder.levels.0.res.0.norm1.weight, decoder.trunk.stages.1.up.conv.weight,
decoder.head_points.conv2.bias, occupancy.layers.3.weight, ...). The step is the trainer's:
forward, the same loss (the QEM terms of docs/representation.md as src/ops/qem_loss.rs defines
them: each sample assigned to the nearest of its own cell's K points; point-to-plane, normal,
quadric, bidirectional Chamfer; BCE with logits of D_occ; KL per element; the config's
weights), backward, gradient clipping and AdamW. Timing data is random but of the right
structure (B shapes, `surface_samples` samples per shape spread over ~1200 active cells each,
`occupancy_points` query points per shape).

--check DIR (written by the bench's --check): load qemesh's weights.safetensors (every name
must match, both ways, with the same shapes) and batch.safetensors (a real batch and qemesh's
eval-mode outputs on it), run the same forward in eval mode (z = mu) and compare mu, logvar,
the raw head outputs, the occupancy logits and the seven loss terms. Exits 1 on a mismatch.

Last line: `twin: {json}` with shapes_per_s, ms_per_step, cpu_s_per_step (process CPU time),
threads, torch and check.
"""
import argparse
import json
import math
import os
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TERM_NAMES = ["loss", "point_plane", "normal", "quadric", "chamfer", "occupancy", "kl"]
# Tap offsets of D_occ in units of half a latent cell (src/model/occupancy.rs TAPS).
TAPS = [(0, 0, 0), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]


def groups_for(c):
    return max(1, min(32, c // 4))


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


class ResBlock(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.norm1 = nn.GroupNorm(groups_for(c), c)
        self.conv1 = nn.Conv3d(c, c, 3, padding=1)
        self.norm2 = nn.GroupNorm(groups_for(c), c)
        self.conv2 = nn.Conv3d(c, c, 3, padding=1)
        nn.init.zeros_(self.conv2.weight)
        nn.init.zeros_(self.conv2.bias)

    def forward(self, x):
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(F.silu(self.norm2(h)))
        return x + h


class Head(nn.Module):
    def __init__(self, ci, co):
        super().__init__()
        self.norm = nn.GroupNorm(groups_for(ci), ci)
        self.conv1 = nn.Conv3d(ci, 2 * ci, 1)
        self.conv2 = nn.Conv3d(2 * ci, co, 1)

    def forward(self, x):
        return self.conv2(F.silu(self.conv1(F.silu(self.norm(x)))))


class Level(nn.Module):
    def __init__(self, ci, co, blocks):
        super().__init__()
        self.down = Down(ci, co)
        self.res = nn.ModuleList([ResBlock(co) for _ in range(blocks)])


class Encoder(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        e = cfg["encoder"]
        self.c = cfg["latent_channels"]
        self.stem = nn.Conv3d(1, e["stem"], 2)
        self.stem_norm = nn.GroupNorm(groups_for(e["stem"]), e["stem"])
        levels, ch = [], e["stem"]
        for co, blocks in e["levels"]:
            levels.append(Level(ch, co, blocks))
            ch = co
        self.levels = nn.ModuleList(levels)
        self.norm_out = nn.GroupNorm(groups_for(ch), ch)
        self.conv_out = nn.Conv3d(ch, 2 * self.c, 1)

    def forward(self, sdf):
        h = F.silu(self.stem_norm(self.stem(sdf)))
        for lv in self.levels:
            h = lv.down(h)
            for r in lv.res:
                h = r(h)
        out = self.conv_out(F.silu(self.norm_out(h)))
        return out[:, : self.c], out[:, self.c :]


class Stage(nn.Module):
    def __init__(self, ci, co, blocks, up):
        super().__init__()
        self.up = Up(ci, co) if up else None
        self.res = nn.ModuleList([ResBlock(co) for _ in range(blocks)])

    def forward(self, h):
        if self.up is not None:
            h = self.up(h)
        for r in self.res:
            h = r(h)
        return h


class Trunk(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        d = cfg["decoder"]
        ch = d["channels"]
        self.conv_in = nn.Conv3d(cfg["latent_channels"], ch[0], 3, padding=1)
        self.stages = nn.ModuleList(
            [Stage(ch[i - 1] if i else ch[0], ch[i], d["res_blocks"][i], i > 0) for i in range(len(ch))]
        )

    def forward(self, z):
        h = self.conv_in(z)
        for s in self.stages:
            h = s(h)
        return h


class SharedDecoder(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        k, last = cfg["k"], cfg["decoder"]["channels"][-1]
        self.trunk = Trunk(cfg)
        self.head_points = Head(last, 3 * k)
        self.head_normals = Head(last, 3 * k)
        self.head_quadrics = Head(last, 6 * k)

    def forward(self, z):
        h = self.trunk(z)
        return self.head_points(h), self.head_normals(h), self.head_quadrics(h)


class FieldDecoder(nn.Module):
    def __init__(self, cfg, co):
        super().__init__()
        self.trunk = Trunk(cfg)
        self.head = Head(cfg["decoder"]["channels"][-1], co)

    def forward(self, z):
        return self.head(self.trunk(z))


class OccupancyDecoder(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        o = cfg["occupancy"]
        width, layers = 7 * cfg["latent_channels"] + 3, []
        for _ in range(o["layers"]):
            layers.append(nn.Linear(width, o["hidden"]))
            width = o["hidden"]
        layers.append(nn.Linear(width, 1))
        self.layers = nn.ModuleList(layers)
        self.slope = o["slope"]
        self.latent_n = cfg["latent_n"]

    def forward(self, z, points):
        b, c = z.shape[:2]
        p = points.shape[1]
        d = 1.0 / self.latent_n
        offs = torch.tensor(TAPS, dtype=points.dtype) * d  # [7, 3]
        taps = (points[:, None, :, :] + offs[None, :, None, :]).reshape(b, 7 * p, 3)
        # qemesh: point component 0 indexes the first spatial axis; grid_sample's first
        # component indexes the last one, so flip to (z, y, x).
        grid = taps.flip(-1).reshape(b, 1, 1, 7 * p, 3)
        f = F.grid_sample(z, grid, mode="bilinear", padding_mode="border", align_corners=False)
        f = f.reshape(b, c, 7, p).permute(0, 3, 2, 1).reshape(b * p, 7 * c)
        h = torch.cat([f, points.reshape(b * p, 3)], 1)
        for i, l in enumerate(self.layers):
            h = l(h)
            if i + 1 < len(self.layers):
                h = F.leaky_relu(h, self.slope)
        return h.reshape(b, p)


class Vae(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        k = cfg["k"]
        if cfg["decoder"]["shared_trunk"]:
            self.decoder = SharedDecoder(cfg)
        else:
            self.decoder_points = FieldDecoder(cfg, 3 * k)
            self.decoder_normals = FieldDecoder(cfg, 3 * k)
            self.decoder_quadrics = FieldDecoder(cfg, 6 * k)
        self.occupancy = OccupancyDecoder(cfg)

    def fields(self, z):
        if self.cfg["decoder"]["shared_trunk"]:
            return self.decoder(z)
        return self.decoder_points(z), self.decoder_normals(z), self.decoder_quadrics(z)


def ponq_head(raw_p, raw_n, raw_q, k, n):
    """Raw head outputs [B, C, N, N, N] -> per cell and point: v̂ [B, N³, K, 3], unit normals
    [B, N³, K, 3], A as (xx, xy, xz, yy, yz, zz) [B, N³, K, 6] (src/ops/ponq_head.rs)."""
    b = raw_p.shape[0]
    h = 2.0 / n
    idx = torch.arange(n, dtype=raw_p.dtype)
    cx, cy, cz = torch.meshgrid(idx, idx, idx, indexing="ij")  # z fastest
    centre = (-1.0 + (torch.stack([cx, cy, cz], -1).reshape(n**3, 1, 3) + 0.5) * h)
    per_cell = lambda t, c: t.reshape(b, k, c, n**3).permute(0, 3, 1, 2)
    v = centre + (h / 2) * torch.tanh(per_cell(raw_p, 3))
    rn = per_cell(raw_n, 3)
    nrm = rn / torch.sqrt((rn * rn).sum(-1, keepdim=True) + 1e-12)
    r = per_cell(raw_q, 6)
    l00, l10, l11 = F.softplus(r[..., 0]), r[..., 1], F.softplus(r[..., 2])
    l20, l21, l22 = r[..., 3], r[..., 4], F.softplus(r[..., 5])
    a = torch.stack(
        [l00 * l00, l00 * l10, l00 * l20, l10 * l10 + l11 * l11, l10 * l20 + l11 * l21,
         l20 * l20 + l21 * l21 + l22 * l22], -1)
    return v, nrm, a


def qem_loss(v, nrm, a, cells, points, normals):
    """The four QEM terms (src/ops/qem_loss.rs): cells [C, 4] = (b, flat cell, first, count)."""
    k = v.shape[2]
    counts = cells[:, 3]
    sample_cell = torch.repeat_interleave(torch.arange(len(cells)), counts)  # [S]
    first = torch.repeat_interleave(cells[:, 2], counts)
    offset = torch.arange(len(sample_cell)) - torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)
    sidx = first + offset  # sample rows in cell-table order
    s, ns = points[sidx], normals[sidx]
    cv = v[cells[:, 0], cells[:, 1]]  # [C, K, 3]
    cn = nrm[cells[:, 0], cells[:, 1]]
    ca = a[cells[:, 0], cells[:, 1]]
    d = ((cv[sample_cell] - s[:, None, :]) ** 2).sum(-1)  # [S, K]
    assign = d.detach().argmin(1)  # ties -> lowest k
    pick = lambda t: t[sample_cell, assign]
    va, na, aa = pick(cv), pick(cn), pick(ca)
    S = float(len(sidx))
    pp = (((va - s) * ns).sum(-1) ** 2).sum() / S
    nl = ((na - ns) ** 2).sum() / S
    nnT = torch.stack(
        [ns[:, 0] * ns[:, 0], ns[:, 0] * ns[:, 1], ns[:, 0] * ns[:, 2], ns[:, 1] * ns[:, 1],
         ns[:, 1] * ns[:, 2], ns[:, 2] * ns[:, 2]], -1)
    dq = aa - nnT
    wq = torch.tensor([1.0, 2.0, 2.0, 1.0, 2.0, 1.0])
    ql = (dq * dq * wq).sum() / S
    fwd = d.gather(1, assign[:, None]).sum() / S
    # backward Chamfer: per (cell, k), the nearest of the cell's samples
    with torch.no_grad():
        cell_k = sample_cell[:, None].expand(-1, k)
        dmin = torch.full((len(cells), k), math.inf).scatter_reduce(0, cell_k, d, "amin")
        rows = torch.arange(len(sidx))[:, None].expand(-1, k)
        cand = torch.where(d == dmin[sample_cell], rows, len(sidx))
        arg = torch.full((len(cells), k), len(sidx)).scatter_reduce(0, cell_k, cand, "amin")
    bwd = ((cv - s[arg]) ** 2).sum() / float(len(cells) * k)
    return torch.stack([pp, nl, ql, fwd + bwd])


def vae_loss(model, batch, train=True, gen=None):
    cfg = model.cfg
    mu, logvar = model.encoder(batch["sdf"])
    z = mu + torch.exp(0.5 * logvar) * torch.randn(mu.shape, generator=gen) if train else mu
    raw = model.fields(z)
    v, nrm, a = ponq_head(*raw, cfg["k"], cfg["grid_n"])
    qem = qem_loss(v, nrm, a, batch["cells"], batch["sample_points"], batch["sample_normals"])
    logits = model.occupancy(z, batch["occ_points"])
    bce = F.binary_cross_entropy_with_logits(logits, batch["occ_targets"])
    kl = (-0.5 * (1 + logvar - mu * mu - torch.exp(logvar))).mean()
    w = cfg["loss"]
    wq = torch.tensor([w["point_plane"], w["normal"], w["quadric"], w["chamfer"]])
    total = (qem * wq).sum() + w["occupancy"] * bce + w["kl"] * kl
    terms = torch.cat([total[None], qem, bce[None], kl[None]]).detach()
    return total, terms, dict(mu=mu, logvar=logvar, raw=raw, logits=logits)


def random_batch(cfg, b, gen):
    n, t = cfg["grid_n"], cfg["train"]
    m, h = n + 1, 2.0 / n
    cells, pts, nrm = [], [], []
    for i in range(b):
        active = torch.randperm(n**3, generator=gen)[:1200].sort().values
        per = torch.bincount(torch.randint(0, len(active), (t["surface_samples"],), generator=gen),
                             minlength=len(active))
        active, per = active[per > 0], per[per > 0]
        first = sum(len(p) for p in pts) + torch.cumsum(per, 0) - per
        cells.append(torch.stack([torch.full_like(active, i), active, first, per], 1))
        cid = torch.repeat_interleave(active, per)
        ijk = torch.stack([cid // (n * n), (cid // n) % n, cid % n], 1).float()
        pts.append(-1.0 + (ijk + torch.rand(len(cid), 3, generator=gen)) * h)
        nr = torch.randn(len(cid), 3, generator=gen)
        nrm.append(nr / nr.norm(dim=1, keepdim=True))
    p = t["occupancy_points"]
    return dict(
        sdf=torch.rand(b, 1, m, m, m, generator=gen) * 2 - 1,
        cells=torch.cat(cells).long(),
        sample_points=torch.cat(pts),
        sample_normals=torch.cat(nrm),
        occ_points=torch.rand(b, p, 3, generator=gen) * 2 - 1,
        occ_targets=(torch.rand(b, p, generator=gen) > 0.5).float(),
    )


def read_safetensors(path):
    """{name: float32 array} of a safetensors file (F32 only), without the safetensors package."""
    with open(path, "rb") as f:
        raw = f.read()
    hlen = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8 : 8 + hlen])
    body = memoryview(raw)[8 + hlen :]
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        if info["dtype"] != "F32":
            raise SystemExit(f"{path}: tensor {name} is {info['dtype']}, expected F32")
        s, e = info["data_offsets"]
        out[name] = np.frombuffer(body[s:e], dtype="<f4").reshape(info["shape"]).copy()
    return out


def check(model, cfg, d):
    weights = read_safetensors(os.path.join(d, "weights.safetensors"))
    ours = model.state_dict()
    missing = sorted(set(ours) - set(weights))
    extra = sorted(set(weights) - set(ours))
    if missing or extra:
        raise SystemExit(f"state-dict names differ: missing in qemesh {missing}, extra in qemesh {extra}")
    for k, v in weights.items():
        if tuple(ours[k].shape) != v.shape:
            raise SystemExit(f"{k}: qemesh shape {v.shape}, twin {tuple(ours[k].shape)}")
    model.load_state_dict({k: torch.from_numpy(v) for k, v in weights.items()})
    bt = read_safetensors(os.path.join(d, "batch.safetensors"))
    batch = {k: torch.from_numpy(bt[k]) for k in ["sdf", "sample_points", "sample_normals", "occ_points", "occ_targets"]}
    batch["cells"] = torch.from_numpy(bt["cells"]).long()
    with torch.no_grad():
        _, terms, out = vae_loss(model, batch, train=False)
    got = {
        "mu": out["mu"], "logvar": out["logvar"], "raw_points": out["raw"][0],
        "raw_normals": out["raw"][1], "raw_quadrics": out["raw"][2], "logits": out["logits"],
        "terms": terms,
    }
    worst, report = 0.0, []
    for k, g in got.items():
        want = bt[k]
        g = g.numpy().reshape(want.shape)
        scale = max(float(np.abs(want).max()), 1e-6)
        err = float(np.abs(g - want).max()) / scale
        if k == "terms":
            err = float((np.abs(g - want) / np.maximum(np.abs(want), 1e-8)).max())
        report.append(f"{k} {err:.1e}")
        worst = max(worst, err)
    msg = f"max relative difference {worst:.1e} ({', '.join(report)}); terms qemesh " + \
        " ".join(f"{n}={v:.4g}" for n, v in zip(TERM_NAMES, bt["terms"])) + "; twin " + \
        " ".join(f"{n}={v:.4g}" for n, v in zip(TERM_NAMES, terms.tolist()))
    print(f"forward check: {msg}")
    if worst > 2e-3:
        raise SystemExit(f"the twin's forward pass differs from qemesh's: {msg}")
    return f"ok, {worst:.1e} max relative difference over {len(got)} outputs and {len(weights)} named tensors"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--check", default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    path = args.config if os.path.exists(args.config) else os.path.join(ROOT, "src/model/configs", args.config + ".json")
    with open(path) as f:
        cfg = json.load(f)
    b = args.batch or cfg["train"]["batch"]
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    model = Vae(cfg)
    nparams = sum(p.numel() for p in model.parameters())
    checked = check(model, cfg, args.check) if args.check else None
    t = cfg["train"]
    opt = torch.optim.AdamW(model.parameters(), lr=t["lr"], weight_decay=t["weight_decay"])
    batches = [random_batch(cfg, b, gen) for _ in range(2)]

    def step(i):
        batch = batches[i % len(batches)]
        total, terms, _ = vae_loss(model, batch, True, gen)
        opt.zero_grad(set_to_none=True)
        total.backward()
        terms = terms.tolist()  # the trainer reads the terms back every step
        if not all(math.isfinite(v) for v in terms):
            raise SystemExit(f"twin step {i}: non-finite loss {terms}")
        torch.nn.utils.clip_grad_norm_(model.parameters(), t["clip"])
        opt.step()

    for i in range(args.warmup):
        step(i)
    c0, w0 = time.process_time(), time.perf_counter()
    for i in range(args.steps):
        step(args.warmup + i)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    rate = args.steps * b / wall
    print(f"PyTorch {torch.__version__} twin ({cfg['name']}, {nparams} parameters, batch {b}, "
          f"{args.threads} threads, {args.steps} steps): {rate:.2f} shapes/s, "
          f"{1e3 * wall / args.steps:.0f} ms per step, {cpu / args.steps:.2f} CPU-s per step")
    print("twin: " + json.dumps(dict(
        shapes_per_s=rate, ms_per_step=1e3 * wall / args.steps, cpu_s_per_step=cpu / args.steps,
        threads=args.threads, torch=torch.__version__, check=checked)))


if __name__ == "__main__":
    main()
