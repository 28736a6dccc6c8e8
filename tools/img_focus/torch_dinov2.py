"""A minimal PyTorch forward of the converted HF Dinov2Model folder (no transformers needed).

Used by bench.py and probe.py in the project venv (torch only). It follows transformers 5.27.1's
Dinov2Model exactly (bicubic position interpolation without antialias, eps from config.json, exact GELU,
LayerScale); check.py proves the folder against onnxruntime through transformers itself, and
bench.py compares this module with onnxruntime once more before timing it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

import common

DTYPES = {"F32": np.float32, "F16": np.float16, "I64": np.int64, "U8": np.uint8}


def read_safetensors(path: Path) -> dict[str, np.ndarray]:
    """All tensors of a safetensors file as numpy arrays (F32/F16/I64/U8)."""
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(n))
        data = f.read()
    out = {}
    for name, h in header.items():
        if name == "__metadata__":
            continue
        a, b = h["data_offsets"]
        out[name] = np.frombuffer(data[a:b], dtype=DTYPES[h["dtype"]]).reshape(h["shape"])
    return out


class Dinov2:
    """Dinov2Model forward over a converted folder. forward: [B, 3, H, W] -> hidden states list."""

    def __init__(self, folder: Path, dtype: torch.dtype = torch.float32):
        folder = Path(folder)
        self.cfg = json.loads((folder / "config.json").read_text())
        self.w = {k: torch.from_numpy(v.copy()).to(dtype) for k, v in read_safetensors(folder / "model.safetensors").items()}
        self.dtype = dtype
        self.heads = self.cfg["num_attention_heads"]
        self.eps = self.cfg["layer_norm_eps"]
        self.patch = self.cfg["patch_size"]

    def pos(self, h: int, w: int) -> torch.Tensor:
        """[1, 1 + h*w, D] position embeddings for an h x w patch grid."""
        pe = self.w["embeddings.position_embeddings"]
        n = pe.shape[1] - 1
        side = int(round(n**0.5))
        if h == side and w == side:
            return pe
        grid = pe[:, 1:].reshape(1, side, side, -1).permute(0, 3, 1, 2).float()
        grid = F.interpolate(grid, size=(h, w), mode="bicubic", align_corners=False).to(pe.dtype)
        return torch.cat([pe[:, :1], grid.permute(0, 2, 3, 1).reshape(1, h * w, -1)], dim=1)

    def lin(self, x: torch.Tensor, name: str) -> torch.Tensor:
        return F.linear(x, self.w[name + ".weight"], self.w[name + ".bias"])

    def ln(self, x: torch.Tensor, name: str) -> torch.Tensor:
        return F.layer_norm(x, x.shape[-1:], self.w[name + ".weight"], self.w[name + ".bias"], self.eps)

    @torch.no_grad()
    def forward(self, x: torch.Tensor, attn_of_layer: int | None = None):
        """x [B, 3, H, W] -> (hidden_states: list of [B, T, D], 0 = embeddings ... 12 = last block,
        last_hidden_state [B, T, D], attention [B, heads, T, T] of layer `attn_of_layer` or None)."""
        x = x.to(self.dtype)
        b, _, hh, ww = x.shape
        p = F.conv2d(x, self.w["embeddings.patch_embeddings.projection.weight"],
                     self.w["embeddings.patch_embeddings.projection.bias"], stride=self.patch)
        gh, gw = p.shape[-2:]
        t = torch.cat([self.w["embeddings.cls_token"].expand(b, -1, -1), p.flatten(2).transpose(1, 2)], dim=1)
        t = t + self.pos(gh, gw)
        hs, attn = [t], None
        for i in range(self.cfg["num_hidden_layers"]):
            pre = f"encoder.layer.{i}."
            y = self.ln(t, pre + "norm1")
            q, k, v = (self.lin(y, pre + f"attention.attention.{n}") for n in ("query", "key", "value"))
            q, k, v = (z.view(b, -1, self.heads, z.shape[-1] // self.heads).transpose(1, 2) for z in (q, k, v))
            if attn_of_layer == i:
                a = torch.softmax(q @ k.transpose(-1, -2) * q.shape[-1] ** -0.5, dim=-1)
                attn, o = a, a @ v
            else:
                o = F.scaled_dot_product_attention(q, k, v)
            o = o.transpose(1, 2).reshape(b, -1, q.shape[1] * q.shape[-1])
            t = t + self.lin(o, pre + "attention.output.dense") * self.w[pre + "layer_scale1.lambda1"]
            y = self.ln(t, pre + "norm2")
            y = self.lin(F.gelu(self.lin(y, pre + "mlp.fc1")), pre + "mlp.fc2")
            t = t + y * self.w[pre + "layer_scale2.lambda1"]
            hs.append(t)
        return hs, self.ln(t, "layernorm"), attn


def pixels(images_u8: np.ndarray) -> torch.Tensor:
    """[n, h, w, 3] u8 -> [n, 3, h, w] f32 ImageNet-normalised (common.pixels as a torch tensor)."""
    return torch.from_numpy(common.pixels(images_u8))
