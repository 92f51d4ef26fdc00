"""PyTorch anchor of the world-model training step: the same RSSM, the same sizes, the authors' way.

    python -m benchmarks.bench_world_model_torch --preset paper --out DIR [--modes tf32 bf16] [--compile]

A faithful re-implementation in eager PyTorch (as dreamerv3-torch, which the authors' code builds
on) of :mod:`unisafe_jax.world_model`: CNN encoder (4x4 stride-2 convs, LayerNorm, SiLU, depth
doubling to 4x4), DreamerV3 RSSM (DenseNormAct into a LayerNorm GRU, Gaussian prior / posterior
heads, std = 2 sigmoid(x / 2) + 0.1), mirror transposed-conv decoder, failure-margin MLP; loss =
summed image MSE + KL balance (dyn 0.5 / rep 0.1, free bits 1) + weighted BCE; Adam with global-norm
clipping. Random data of the paper's shapes (speed does not depend on content). Modes: ``tf32``
(float32 with TF32 matmuls / convs), ``bf16`` (autocast), ``f32``. Writes
``bench_world_model_torch.json``. Needs only torch + numpy (no JAX).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

PRESETS = {
    "smoke": dict(image=32, depth=4, deter=32, stoch=8, hidden=32, units=32, batch=4, length=8, steps=3),
    "quick": dict(image=64, depth=8, deter=128, stoch=16, hidden=128, units=128, batch=16, length=16, steps=10),
    "paper": dict(image=128, depth=32, deter=512, stoch=32, hidden=512, units=512, batch=16, length=32, steps=30),
}
ACTIONS = 3


class ChannelNorm(nn.Module):
    """LayerNorm over channels of an NCHW map (what the JAX model's LayerNorm on NHWC does)."""

    def __init__(self, c):
        super().__init__()
        self.ln = nn.LayerNorm(c, eps=1e-3)

    def forward(self, x):
        return self.ln(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


def dense_norm_act(i, o):
    return nn.Sequential(nn.Linear(i, o, bias=False), nn.LayerNorm(o, eps=1e-3), nn.SiLU())


class WorldModel(nn.Module):
    def __init__(self, p):
        super().__init__()
        s, d, h, dep = p["stoch"], p["deter"], p["hidden"], p["depth"]
        enc, ch, res, cin = [], dep, p["image"], 3
        while res > 4:
            enc += [nn.Conv2d(cin, ch, 4, 2, 1, bias=False), ChannelNorm(ch), nn.SiLU()]
            cin, ch, res = ch, ch * 2, res // 2
        self.encoder = nn.Sequential(*enc)
        self.embed = cin * 16
        self.img_in = dense_norm_act(s + ACTIONS, h)
        self.gru = nn.Linear(h + d, 3 * d, bias=False)
        self.gru_norm = nn.LayerNorm(3 * d, eps=1e-3)
        self.prior = nn.Sequential(dense_norm_act(d, h), nn.Linear(h, 2 * s))
        self.post = nn.Sequential(dense_norm_act(d + self.embed, h), nn.Linear(h, 2 * s))
        layers = len(enc) // 3
        ch = dep * 2 ** (layers - 1)
        self.dec_in = nn.Linear(s + d, 16 * ch)
        dec = []
        self.dec_ch = ch
        for i in range(layers):
            last = i == layers - 1
            out = 3 if last else ch // 2
            dec.append(nn.ConvTranspose2d(ch, out, 4, 2, 1, bias=last))
            if not last:
                dec += [ChannelNorm(out), nn.SiLU()]
            ch //= 2
        self.decoder = nn.Sequential(*dec)
        self.failure = nn.Sequential(dense_norm_act(s + d, p["units"]), dense_norm_act(p["units"], p["units"]),
                                     nn.Linear(p["units"], 1))
        self.s, self.d = s, d

    @staticmethod
    def stats(raw):
        mean, std = raw.chunk(2, -1)
        return mean, 2.0 * torch.sigmoid(std / 2.0) + 0.1

    def loss(self, obs, action, label, w):
        b, t = action.shape[:2]
        x = obs.reshape(b * t, *obs.shape[2:]).permute(0, 3, 1, 2).float() / 255.0 - 0.5
        embed = self.encoder(x).reshape(b, t, -1)
        stoch = torch.zeros(b, self.s, device=obs.device)
        deter = torch.zeros(b, self.d, device=obs.device)
        prev_a = torch.zeros(b, ACTIONS, device=obs.device)
        feats, kl_dyn, kl_rep, kls = [], [], [], []
        for i in range(t):
            hx = self.img_in(torch.cat([stoch, prev_a], -1))
            parts = self.gru_norm(self.gru(torch.cat([hx, deter], -1)))
            reset, cand, update = parts.chunk(3, -1)
            cand = torch.tanh(torch.sigmoid(reset) * cand)
            u = torch.sigmoid(update - 1.0)
            deter = u * cand + (1 - u) * deter
            pm, ps = self.stats(self.prior(deter))
            qm, qs = self.stats(self.post(torch.cat([deter, embed[:, i]], -1)))
            stoch = qm + qs * torch.randn_like(qs)
            feats.append(torch.cat([stoch, deter], -1))

            def kl(m1, s1, m2, s2):
                return (torch.log(s2 / s1) + (s1 ** 2 + (m1 - m2) ** 2) / (2 * s2 ** 2) - 0.5).sum(-1)
            kl_dyn.append(kl(qm.detach(), qs.detach(), pm, ps))
            kl_rep.append(kl(qm, qs, pm.detach(), ps.detach()))
            prev_a = action[:, i]
        feat = torch.stack(feats, 1).reshape(b * t, -1)
        img = self.decoder(self.dec_in(feat).reshape(b * t, self.dec_ch, 4, 4)) + 0.5
        recon = ((img - (x + 0.5)) ** 2).sum((1, 2, 3)).mean()
        logit = self.failure(feat)[:, 0]
        safe = (label.reshape(-1) > 0).float()
        bce = F.binary_cross_entropy_with_logits(logit, safe, reduction="none")
        fail = (torch.where(safe > 0, w[1], w[0]) * bce).mean()
        dyn = torch.clamp(torch.stack(kl_dyn, 1), min=1.0).mean()
        rep = torch.clamp(torch.stack(kl_rep, 1), min=1.0).mean()
        return recon + fail + 0.5 * dyn + 0.1 * rep


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def bench(p, mode, device, compile_: bool, seed: int) -> dict:
    torch.manual_seed(seed)
    torch.backends.cuda.matmul.allow_tf32 = mode != "f32"
    torch.backends.cudnn.allow_tf32 = mode != "f32"
    model = WorldModel(p).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4, eps=1e-8)
    b, t, s = p["batch"], p["length"], p["image"]
    obs = torch.randint(0, 256, (b, t, s, s, 3), dtype=torch.uint8, device=device)
    action = F.one_hot(torch.randint(0, ACTIONS, (b, t), device=device), ACTIONS).float()
    label = torch.where(torch.rand(b, t, device=device) < 0.05, -1, 1)
    w = torch.tensor([10.0, 0.53], device=device)
    loss_fn = torch.compile(model.loss) if compile_ else model.loss

    def step():
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=mode == "bf16"):
            loss = loss_fn(obs, action, label, w)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1000.0)
        opt.step()
        return loss

    t0 = time.perf_counter()
    for _ in range(2):
        step()
    sync(device)
    warm = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(p["steps"]):
        loss = step()
    sync(device)
    dt = (time.perf_counter() - t0) / p["steps"]
    return {"steps_per_second": 1.0 / dt, "ms_per_step": 1e3 * dt, "warmup_s": warm, "final_loss": float(loss.detach()),
            "parameters": sum(q.numel() for q in model.parameters()), "compiled": compile_}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="quick")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--modes", nargs="+", default=["tf32", "bf16"], choices=["tf32", "bf16", "f32"])
    ap.add_argument("--compile", action="store_true", help="also time torch.compile of the loss")
    args = ap.parse_args(argv)
    p = PRESETS[args.preset]
    args.out.mkdir(parents=True, exist_ok=True)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    res = {"device": {"torch_version": torch.__version__, "device": str(device),
                      "device_name": torch.cuda.get_device_name(0) if device.type == "cuda" else platform.processor(),
                      "host": platform.node(), "cpu_count": os.cpu_count()},
           "preset": args.preset, "config": p, "modes": {}}
    for mode in args.modes:
        for comp in (False, True) if args.compile else (False,):
            r = bench(p, mode, device, comp, args.seed)
            res["modes"][mode + ("_compiled" if comp else "")] = r
            print(f"torch {mode}{' compiled' if comp else ''}: {r['steps_per_second']:.2f} steps/s "
                  f"({r['ms_per_step']:.1f} ms/step, {r['parameters'] / 1e6:.1f}M parameters)", flush=True)
            (args.out / "bench_world_model_torch.json").write_text(json.dumps(res, indent=2) + "\n")
    return res


if __name__ == "__main__":
    main()
