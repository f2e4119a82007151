"""Image-text scorers: the frozen models whose cosine similarities feed the Stage-Aligned Reward.

A scorer embeds text and images into one space (unit vectors). SAR needs, for a batch of ``n``
env frames and a stage dictionary of ``K`` stages, the ``(n, K, 3)`` cosine similarities against
each stage's ``[positive, negative, hard_negative]`` texts. Texts are encoded once and cached
(per text, so two dictionaries sharing a sentence share its embedding); images are encoded for
the whole batch of envs in one call.

Images arrive as ``uint8`` arrays ``(n, V, H, W, 3)``: ``V`` camera views per env (our tasks have
a third-person and a wrist view). A scorer reads the first :attr:`ImageTextScorer.num_views`
views, so a one-view model (CLIP) and a two-view one (the compact evaluator) share the interface.

Subclasses implement :meth:`ImageTextScorer._encode_texts` and
:meth:`ImageTextScorer._encode_images`; everything else (validation, caching, normalization,
the similarity tensor, call counting) lives here once.

Example::

    scorer = SomeScorer(...)
    texts = scorer.stage_texts(dictionary)          # (K, 3, D), encoded once per dictionary
    sims, emb = scorer.similarities(frames, dictionary)  # (n, K, 3), (n, D)
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from evovla_sb3.errors import EvoVLAError

__all__ = [
    "ImageInputError",
    "ImageTextScorer",
    "ScorerCheckpointError",
    "as_image_batch",
]


class ImageInputError(EvoVLAError, ValueError):
    """Images of the wrong dtype, rank or channel count for a scorer."""


class ScorerCheckpointError(EvoVLAError, ValueError):
    """A scorer checkpoint that does not exist, cannot be read, or does not fit the model."""

    def __init__(self, path: str | Path, message: str) -> None:
        super().__init__(f"scorer checkpoint {path}: {message}")
        self.path = Path(path)


def as_image_batch(images, num_views: int) -> np.ndarray:
    """Validate ``images`` and return a contiguous ``uint8`` array ``(n, num_views, H, W, 3)``.

    Accepts ``(n, V, H, W, 3)`` with ``V >= num_views`` (extra views are dropped) or, when
    ``num_views == 1``, a single view per env ``(n, H, W, 3)``.
    """
    arr = np.asarray(images)
    if arr.dtype != np.uint8:
        raise ImageInputError(
            f"images must be uint8 RGB in [0, 255], got dtype {arr.dtype}; pass camera frames "
            "as rendered (convert float images with (x * 255).astype(np.uint8))"
        )
    if arr.ndim == 4 and num_views == 1:
        arr = arr[:, None]
    if arr.ndim != 5 or arr.shape[-1] != 3:
        raise ImageInputError(
            f"images must have shape (n_envs, views, H, W, 3), got {arr.shape}; stack each "
            "env's camera views on axis 1"
        )
    if arr.shape[1] < num_views:
        raise ImageInputError(
            f"this scorer reads {num_views} camera view(s) per env but got {arr.shape[1]}; give "
            "the image provider more camera keys (e.g. image_keys=('image', 'wrist_image'))"
        )
    return np.ascontiguousarray(arr[:, :num_views])


class ImageTextScorer(ABC):
    """A frozen image-text model with cached text embeddings and batched image encoding.

    Attributes:
        embed_dim: size ``D`` of the shared embedding space.
        num_views: camera views per env the image encoder reads (the first ones given).
        device: torch device the model runs on.
        text_encoder_calls: how many times the text encoder has run (one call encodes every
            not-yet-cached text of a request); the overhead benchmark reports it.
        image_encoder_calls: how many batched image-encoder calls have run.
    """

    embed_dim: int
    num_views: int = 1

    def __init__(self, device: str | torch.device = "cpu") -> None:
        self.device = torch.device(device)
        self.text_encoder_calls = 0
        self.image_encoder_calls = 0
        self._text_cache: dict[str, np.ndarray] = {}
        self._stage_cache: dict[tuple[str, ...], np.ndarray] = {}

    # -- what a model implements -------------------------------------------------------------
    @abstractmethod
    def _encode_texts(self, texts: list[str]) -> torch.Tensor:
        """Embed ``texts`` (not normalized needed): a float tensor ``(len(texts), D)``."""

    @abstractmethod
    def _encode_images(self, images: torch.Tensor) -> torch.Tensor:
        """Embed a ``uint8`` tensor ``(n, num_views, H, W, 3)`` on :attr:`device`: ``(n, D)``."""

    # -- the shared interface -----------------------------------------------------------------
    def encode_texts(self, texts: Sequence[str]) -> np.ndarray:
        """Unit-norm float32 embeddings ``(len(texts), D)``; each distinct text is encoded once."""
        texts = [str(t) for t in texts]
        missing = list(dict.fromkeys(t for t in texts if t not in self._text_cache))
        if missing:
            with torch.no_grad():
                emb = self._encode_texts(missing).detach().float()
            self.text_encoder_calls += 1
            emb = torch.nn.functional.normalize(emb, dim=-1).cpu().numpy()
            for text, vec in zip(missing, emb, strict=True):
                self._text_cache[text] = vec
        if not texts:
            return np.zeros((0, self.embed_dim), dtype=np.float32)
        return np.stack([self._text_cache[t] for t in texts]).astype(np.float32)

    def stage_texts(self, dictionary) -> np.ndarray:
        """The ``(K, 3, D)`` embeddings of a dictionary's triplets, computed once per dictionary."""
        key = tuple(text for triplet in dictionary.triplets for text in triplet.texts())
        cached = self._stage_cache.get(key)
        if cached is None:
            cached = self.encode_texts(key).reshape(dictionary.num_stages, 3, -1)
            self._stage_cache[key] = cached
        return cached

    def encode_images(self, images) -> np.ndarray:
        """Unit-norm float32 embeddings ``(n, D)`` of a batch of env frames (one model call)."""
        batch = as_image_batch(images, self.num_views)
        if batch.shape[0] == 0:
            return np.zeros((0, self.embed_dim), dtype=np.float32)
        with torch.no_grad():
            emb = self._encode_images(torch.from_numpy(batch).to(self.device)).detach().float()
        self.image_encoder_calls += 1
        return torch.nn.functional.normalize(emb, dim=-1).cpu().numpy()

    def similarities(self, images, dictionary) -> tuple[np.ndarray, np.ndarray]:
        """Cosine similarities ``(n, K, 3)`` of each frame with each stage's triplet, and the
        image embeddings ``(n, D)`` they came from (the memory's latent)."""
        image_emb = self.encode_images(images)
        text_emb = self.stage_texts(dictionary)
        sims = np.einsum("nd,ktd->nkt", image_emb.astype(np.float64), text_emb.astype(np.float64))
        return sims, image_emb
