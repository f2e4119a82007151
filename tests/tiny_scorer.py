"""A small deterministic ImageTextScorer for wrapper tests (the real ones need minutes to train).

Images: per-view mean colour and a coarse 4x4 grid of grey levels through a fixed random
projection; texts: a vector seeded by a stable hash of the text. Both are real encoders of the
interface (unit vectors, batched), just tiny.
"""

from __future__ import annotations

import hashlib

import numpy as np
import torch
import torch.nn.functional as F

from evovla_sb3.rewards.scorer import ImageTextScorer


class TinyScorer(ImageTextScorer):
    embed_dim = 16

    def __init__(self, num_views: int = 2, seed: int = 0) -> None:
        super().__init__("cpu")
        self.num_views = num_views
        gen = torch.Generator().manual_seed(seed)
        self.proj = torch.randn(num_views * 19, self.embed_dim, generator=gen)

    def _encode_texts(self, texts):
        out = []
        for t in texts:
            seed = int(hashlib.sha256(t.encode()).hexdigest()[:8], 16)
            out.append(torch.randn(self.embed_dim, generator=torch.Generator().manual_seed(seed)))
        return torch.stack(out)

    def _encode_images(self, images):
        x = images.float() / 255.0  # (n, V, H, W, 3)
        n, v = x.shape[:2]
        colour = x.mean(dim=(2, 3))  # (n, V, 3)
        grey = x.mean(-1).reshape(n * v, 1, x.shape[2], x.shape[3])
        grid = F.adaptive_avg_pool2d(grey, 4).reshape(n, v, 16)
        feats = torch.cat([colour, grid], dim=-1).reshape(n, -1) - 0.5
        return feats @ self.proj


def fake_embed(texts):
    """Deterministic stand-in for MiniLM (unit 384-d vectors seeded by the text): no 10 s load."""
    out = []
    for t in texts:
        rng = np.random.default_rng(int(hashlib.sha256(t.encode()).hexdigest()[:8], 16))
        v = rng.normal(size=384)
        out.append(v / np.linalg.norm(v))
    return np.asarray(out, dtype=np.float32)
