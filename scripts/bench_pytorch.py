#!/usr/bin/env python3
"""PyTorch side of `asolv bench`: the same models, sizes and batch as asolv's configurations,
random weights, f32 on CPU (or on CUDA with `asolv --device cuda bench`), timed the same way
(warm-up, median of runs).

`asolv bench` runs it as a server, one JSON request per line on stdin and one JSON reply per
line on stdout, so that its runs alternate with asolv's:
  {"config": {...}}  builds that configuration's model: {"ready": true}, or false where the
                     model's library (torchvision) is not installed;
  {"run": true}      times one run of the current model: {"seconds": s}.
Never needed by tests or CI.
"""
import json
import math
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

# width, depth, heads, patch, position grid. "default": asolv's embedded default encoder's
# backbone (random weights here; the timing does not depend on them).
BACKBONES = {"vits14": (384, 12, 6, 14, 37), "vitb14": (768, 12, 12, 14, 37), "default": (128, 2, 2, 8, 16)}


def token_grid(c):
    patch = BACKBONES[c["backbone"]][3]
    return c["height"] // patch, c["width"] // patch


class Block(nn.Module):
    def __init__(self, d, heads):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(d, eps=1e-6)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.ls1 = nn.Parameter(torch.full((d,), 1e-5))
        self.norm2 = nn.LayerNorm(d, eps=1e-6)
        self.fc1 = nn.Linear(d, 4 * d)
        self.fc2 = nn.Linear(4 * d, d)
        self.ls2 = nn.Parameter(torch.full((d,), 1e-5))

    def forward(self, x):
        b, t, d = x.shape
        qkv = self.qkv(self.norm1(x)).reshape(b, t, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        x = x + self.ls1 * self.proj(a.transpose(1, 2).reshape(b, t, d))
        return x + self.ls2 * self.fc2(F.gelu(self.fc1(self.norm2(x))))


class ViT(nn.Module):
    """DINOv2's ViT forward: patch conv, CLS, bicubic position embedding, LayerScale blocks."""

    def __init__(self, name):
        super().__init__()
        d, depth, heads, patch, pos = BACKBONES[name]
        self.p, self.g = patch, pos
        self.patch = nn.Conv2d(3, d, patch, patch)
        self.cls = nn.Parameter(torch.randn(1, 1, d) * 1e-6)
        self.pos = nn.Parameter(torch.randn(1, pos * pos + 1, d) * 0.02)
        self.blocks = nn.ModuleList(Block(d, heads) for _ in range(depth))
        self.norm = nn.LayerNorm(d, eps=1e-6)

    def pos_embed(self, h, w):
        d = self.pos.shape[-1]
        g = self.g
        grid = self.pos[:, 1:].reshape(1, g, g, d).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, scale_factor=((h + 0.1) / g, (w + 0.1) / g), mode="bicubic", antialias=False)
        return torch.cat([self.pos[:, :1], grid.permute(0, 2, 3, 1).reshape(1, h * w, d)], 1)

    def forward(self, images):
        b, _, hh, ww = images.shape
        x = self.patch(images).flatten(2).transpose(1, 2)
        x = torch.cat([self.cls.expand(b, -1, -1), x], 1) + self.pos_embed(hh // self.p, ww // self.p)
        for blk in self.blocks:
            x = blk(x)
        return x


class SpatialBinder(nn.Module):
    """SOLV's invariant slot attention (8 slots of 128, 3 iterations, sigma 5)."""

    def __init__(self, d_in, grid, slots=8, dim=128, iters=3):
        super().__init__()
        h, w = grid
        xs, ys = torch.meshgrid(torch.linspace(-1, 1, w), torch.linspace(-1, 1, h), indexing="xy")
        self.abs_grid = nn.Parameter(torch.stack([xs.reshape(-1), ys.reshape(-1)], -1).reshape(1, 1, -1, 2))
        self.slots = nn.Parameter(torch.randn(1, slots, dim) * 0.1)
        self.S_s = nn.Parameter(torch.rand(1, slots, 1, 2) * 0.1 + 0.1)
        self.S_p = nn.Parameter(torch.randn(1, slots, 1, 2) * 0.02)
        self.iters, self.dim = iters, dim
        self.Q, self.K, self.V = (nn.Linear(dim, dim, bias=False) for _ in range(3))
        self.norm = nn.LayerNorm(dim)
        self.gru = nn.GRUCell(dim, dim)
        self.mlp_norm, self.mlp1, self.mlp2 = nn.LayerNorm(dim), nn.Linear(dim, 4 * dim), nn.Linear(4 * dim, dim)
        self.g = nn.Linear(2, dim)
        self.f = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(), nn.Linear(dim, dim))
        self.initial = nn.Sequential(nn.LayerNorm(d_in), nn.Linear(d_in, d_in), nn.ReLU(), nn.Linear(d_in, dim), nn.LayerNorm(dim))
        self.final = nn.Linear(dim, dim)

    def forward(self, x, token_grid=None):
        """x (B, N', D_in); token_grid (B, 1, N', 2): the kept tokens' grid rows (None = all)."""
        b, n, _ = x.shape
        s = self.slots.shape[1]
        slots = self.slots.expand(b, -1, -1)
        x = self.initial(x).unsqueeze(1)
        grid = (self.abs_grid if token_grid is None else token_grid).expand(b, s, n, 2)
        S_s, S_p = self.S_s.expand(b, -1, -1, -1), self.S_p.expand(b, -1, -1, -1)
        kx, vx = self.K(x), self.V(x)
        for t in range(self.iters + 1):
            prev = slots
            slots = self.norm(slots)
            rel = self.g((grid - S_p) / (S_s * 5))
            k, v = self.f(kx + rel), self.f(vx + rel)
            dots = torch.einsum("bsd,bsjd->bsj", self.Q(slots), k) * self.dim ** -0.5
            attn = dots.softmax(1) + 1e-8
            attn = attn / attn.sum(-1, keepdim=True)
            updates = torch.einsum("bsjd,bsj->bsd", v, attn)
            S_p = torch.einsum("bsjd,bsj->bsd", grid, attn).unsqueeze(2)
            S_s = torch.einsum("bsjd,bsj->bsd", (grid - S_p) ** 2, attn).sqrt().unsqueeze(2)
            if t != self.iters:
                slots = self.gru(updates.reshape(-1, self.dim), prev.reshape(-1, self.dim)).reshape(b, s, self.dim)
                slots = slots + self.mlp2(F.relu(self.mlp1(self.mlp_norm(slots))))
        return self.final(slots), attn


def complete_linkage_labels(vectors, k=1, distance=None):
    """Cluster ids (by smallest member) after complete-linkage merging on cosine distance down
    to k clusters, or, with `distance`, while the closest two are nearer than it (SOLV's
    merger)."""
    v = F.normalize(vectors, dim=-1)
    dist = (1 - v @ v.T).tolist()
    clusters = [[i] for i in range(len(dist))]
    while len(clusters) > k:
        d, a, b = min((max(dist[i][j] for i in clusters[a] for j in clusters[b]), a, b)
                      for a in range(len(clusters)) for b in range(a + 1, len(clusters)))
        if distance is not None and d >= distance:
            break
        clusters[a] += clusters.pop(b)
    labels = [0] * len(dist)
    for c, members in enumerate(sorted(clusters, key=min)):
        for m in members:
            labels[m] = c
    return labels


class SlotModel(nn.Module):
    """SOLV's slot model as it trains on frozen features (models/model.py): the spatial binder
    on every frame of 5-frame windows, the temporal binder (a 3-layer Transformer over each
    slot's window), the merger on the middle frame, and the spatial-broadcast decoder
    reconstructing every token's features with alpha masks over the slots."""

    def __init__(self, d_in, grid, slots=8, dim=128, hidden=1024, window=5):
        super().__init__()
        self.s_bind = SpatialBinder(d_in, grid, slots, dim)
        self.h = nn.Linear(2, dim)
        self.pos_embed_temporal = nn.Parameter(torch.randn(1, window, 1, dim) * 0.02)
        layer = nn.TransformerEncoderLayer(dim, 8, 4 * dim, batch_first=True)
        self.t_bind = nn.TransformerEncoder(layer, 3, enable_nested_tensor=False)
        self.pos_dec = nn.Parameter(torch.randn(1, grid[0] * grid[1], dim) * 0.02)
        widths = [dim, hidden, hidden, hidden, hidden, d_in + 1]
        layers = []
        for i, (a, b) in enumerate(zip(widths, widths[1:])):
            layers += [nn.Linear(a, b)] + ([nn.ReLU()] if i < len(widths) - 2 else [])
        self.dec = nn.Sequential(*layers)
        self.window, self.dim = window, dim

    def forward(self, features, token_indices, distance=0.12):
        bf, n_kept, _ = features.shape
        f = self.window
        b = bf // f
        grid = self.s_bind.abs_grid[0, 0][token_indices].unsqueeze(1)  # (B*F, 1, N', 2)
        slots, attn = self.s_bind(features, grid)
        s, d = slots.shape[1], self.dim
        mid = f // 2
        attn_mid = attn.reshape(b, f, s, n_kept)[:, mid]
        x = slots.reshape(b, f, s, d) + self.pos_embed_temporal
        x = self.t_bind(x.transpose(1, 2).reshape(b * s, f, d))
        temporal = x.reshape(b, s, f, d)[:, :, mid]
        assign = torch.zeros(b, s, s)
        for i in range(b):
            for j, c in enumerate(complete_linkage_labels(temporal[i].detach(), distance=distance)):
                assign[i, c, j] = 1
        sizes = assign.sum(2, keepdim=True)
        merged = assign @ temporal / (sizes + 1e-8)
        a = assign @ attn_mid + 1e-8
        a = (a / a.sum(-1, keepdim=True)).unsqueeze(2)  # (B, S, 1, N')
        kept_grid = grid.reshape(b, f, 1, n_kept, 2)[:, 0].expand(b, s, n_kept, 2)  # SOLV: the first B frames
        s_p = a @ kept_grid
        s_s = (a @ (kept_grid - s_p) ** 2).sqrt()
        rel = self.h((self.s_bind.abs_grid - s_p) / (s_s * 5))  # (B, S, N, D)
        out = self.dec(merged.unsqueeze(2) + self.pos_dec.unsqueeze(0) + rel)
        logits = out[..., -1:].masked_fill((sizes == 0).unsqueeze(-1), float("-inf"))
        alpha = logits.softmax(1)
        return (out[..., :-1] * alpha).sum(1)


def train_step_for(c):
    """One optimizer step of the slot model on random backbone features, as asolv's."""
    d = BACKBONES[c["backbone"]][0]
    grid = token_grid(c)
    n, b, f = grid[0] * grid[1], c["batch"], 5
    model = SlotModel(d, grid).train()
    optim = torch.optim.Adam(model.parameters(), lr=4e-4, eps=1e-8)
    features = torch.rand(b * f, n // 2, d) * 2 - 1
    indices = torch.stack([torch.randperm(n)[: n // 2].sort().values for _ in range(b * f)])
    target = torch.rand(b, n, d) * 2 - 1

    def step(_):
        optim.zero_grad()
        loss = F.mse_loss(model(features, indices), target)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optim.step()

    return step


def what_where(slots, attn, grid, k=4):
    b, s, _ = slots.shape
    out = []
    for i in range(b):
        assign = torch.zeros(k, s)
        for j, c in enumerate(complete_linkage_labels(slots[i], k)):
            assign[c, j] = 1
        what = assign @ slots[i] / assign.sum(1, keepdim=True)
        a = assign @ attn[i] + 1e-8
        a = a / a.sum(-1, keepdim=True)
        small = F.interpolate(a.reshape(1, k, *grid), size=(10, 10), mode="bilinear", align_corners=False)
        where = (small.reshape(k, 100) * attn.shape[-1]).softmax(-1)
        out.append(torch.cat([what, where], -1).reshape(-1))
    return torch.stack(out)


class ClipTower(nn.Module):
    """OpenAI CLIP's ViT-B/32 image tower: patch conv, class token, pre-LN, QuickGELU blocks,
    ln_post on the class token, projection."""

    def __init__(self, width=768, layers=12, heads=12, patch=32, grid=7, out=512):
        super().__init__()
        self.conv1 = nn.Conv2d(3, width, patch, patch, bias=False)
        self.class_embedding = nn.Parameter(torch.randn(width) * width ** -0.5)
        self.positional_embedding = nn.Parameter(torch.randn(grid * grid + 1, width) * width ** -0.5)
        self.ln_pre, self.ln_post = nn.LayerNorm(width), nn.LayerNorm(width)
        self.attn = nn.ModuleList(nn.MultiheadAttention(width, heads, batch_first=True) for _ in range(layers))
        self.ln_1 = nn.ModuleList(nn.LayerNorm(width) for _ in range(layers))
        self.ln_2 = nn.ModuleList(nn.LayerNorm(width) for _ in range(layers))
        self.c_fc = nn.ModuleList(nn.Linear(width, 4 * width) for _ in range(layers))
        self.c_proj = nn.ModuleList(nn.Linear(4 * width, width) for _ in range(layers))
        self.proj = nn.Parameter(torch.randn(width, out) * width ** -0.5)

    def forward(self, images):
        x = self.conv1(images).flatten(2).transpose(1, 2)
        x = torch.cat([self.class_embedding.expand(x.shape[0], 1, -1), x], 1) + self.positional_embedding
        x = self.ln_pre(x)
        for attn, ln_1, ln_2, c_fc, c_proj in zip(self.attn, self.ln_1, self.ln_2, self.c_fc, self.c_proj):
            h = ln_1(x)
            x = x + attn(h, h, h, need_weights=False)[0]
            h = c_fc(ln_2(x))
            x = x + c_proj(h * torch.sigmoid(1.702 * h))
        return self.ln_post(x[:, 0]) @ self.proj


def baseline_for(name):
    """The Table I baselines; None where the library that defines one is not installed."""
    if name in ("resnet50", "byol"):
        try:
            import torchvision
        except ImportError:
            return None
        net = (torchvision.models.resnet50 if name == "resnet50" else torchvision.models.resnet18)()
        net.fc = nn.Identity()
        return net.eval()
    if name == "clip":
        return ClipTower().eval()
    vit = ViT("vitb14").eval()
    return lambda x: vit.norm(vit(x))[:, 0]


def model_for(c):
    if c["model"] == "train-step":
        return train_step_for(c)
    if c["model"] == "baseline":
        return baseline_for(c["backbone"])
    grid = token_grid(c)
    binder = SpatialBinder(BACKBONES[c["backbone"]][0], grid).eval()

    def slot_model(features):
        slots, attn = binder(features)
        return what_where(slots, attn, grid)

    if c["model"] == "slots":
        return slot_model
    vit = ViT(c["backbone"]).eval()
    if c["model"] == "backbone":
        return lambda x: vit.norm(vit(x))
    return lambda x: slot_model(vit(x)[:, 1:])


def input_for(c):
    """Frames, or for the slot model alone its backbone features (B, N, D)."""
    if c["model"] == "slots":
        rows, cols = token_grid(c)
        return torch.randn(c["batch"], rows * cols, BACKBONES[c["backbone"]][0])
    return torch.randn(c["batch"], 3, c["height"], c["width"])


def use_device(c):
    """The configuration's device as PyTorch's default (models and inputs are made there); False
    where PyTorch has no such device here."""
    device = c.get("device", "cpu")
    if device == "cuda" and torch.cuda.is_available():
        # asolv's f32 is f32: no TF32 on tensor cores for PyTorch either.
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
    elif device != "cpu":
        return False
    torch.set_default_device(device)
    return True


def sync(c):
    if c.get("device") == "cuda":
        torch.cuda.synchronize()


def main():
    torch.manual_seed(0)
    f = x = c = None
    for line in sys.stdin:
        request = json.loads(line)
        if "config" in request:
            c = request["config"]
            f = model_for(c) if use_device(c) else None
            x = input_for(c) if f is not None else None
            reply = {"ready": f is not None}
        else:
            # asolv's bf16 matmuls are compared with PyTorch's bf16 autocast (oneDNN, AMX where
            # the CPU has it); everything else runs in f32.
            bf16 = c.get("precision") == "bf16"
            with torch.inference_mode(c["model"] != "train-step"), torch.autocast(c.get("device", "cpu"), dtype=torch.bfloat16, enabled=bf16):
                sync(c)
                t = time.perf_counter()
                f(x)
                sync(c)
                reply = {"seconds": time.perf_counter() - t}
        print(json.dumps(reply), flush=True)


if __name__ == "__main__":
    main()
