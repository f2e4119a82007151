"""OpenCLIPScorer: any open_clip model as the frozen image-text scorer of the Stage-Aligned Reward.

The paper scores stages with a frozen CLIP ViT-B/16 at 224x224. This scorer builds any model that
``open_clip.list_models()`` names, loads its weights from a pretrained *tag* found in the local
cache or from a local checkpoint file, freezes it, and encodes a whole batch of env frames in one
forward pass. Preprocessing runs on tensors on the model's device (no PIL per image): resize the
shortest side to the model's input size and center-crop (open_clip's ``resize_mode``), then
normalize with the model's mean/std (OpenAI's unless the tag says otherwise).

No weights can be downloaded here: a tag whose weights are not already cached fails at once with
:class:`OfflineWeightsError`, never after a network timeout. Copy the weights file (for example
``open_clip_model.safetensors`` of the Hugging Face repo ``laion/CLIP-ViT-B-16-laion2B-s34B-b88K``)
here and pass its path. ``pretrained=None`` gives random weights, for tests and timing.

Example (runs offline; random weights, so the similarities mean nothing)::

    import numpy as np
    from evovla_sb3.rewards.openclip_scorer import OpenCLIPScorer
    from evovla_sb3.stages.dictionary import StageDictionary, Triplet

    scorer = OpenCLIPScorer("ViT-B-16", pretrained=None)  # or pretrained="/path/to/weights.bin"
    d = StageDictionary("stack", "Stack", [Triplet("cube on cube", "arm idle", "cube hovers")])
    frames = np.zeros((4, 2, 128, 128, 3), dtype=np.uint8)  # 4 envs, 2 views; view 0 is read
    sims, emb = scorer.similarities(frames, d)             # (4, 1, 3), (4, 512)
"""

from __future__ import annotations

import difflib
import os
from pathlib import Path

import torch
import torch.nn.functional as F

from evovla_sb3.errors import EvoVLAError, InvalidConfigError
from evovla_sb3.extras import require
from evovla_sb3.rewards.scorer import ImageTextScorer, ScorerCheckpointError

__all__ = ["OfflineWeightsError", "OpenCLIPScorer", "UnknownOpenCLIPModelError", "PRECISIONS"]

PRECISIONS = ("fp32", "fp16", "bf16")


class UnknownOpenCLIPModelError(EvoVLAError, ValueError):
    """A ``model_name`` that open_clip has no architecture config for."""


class OfflineWeightsError(ScorerCheckpointError):
    """A pretrained tag whose weights are not in the local cache (and cannot be downloaded)."""


def _open_clip():
    """Import open_clip lazily (it takes seconds), with the Hugging Face hub switched offline."""
    # Works only before huggingface_hub's import; our own cache lookup never connects anyway.
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    return require("open_clip", extra="openclip", feature="OpenCLIPScorer")


def _cached_tag_file(cfg: dict, cache_dir: str | None) -> tuple[str | None, str]:
    """Path of a tag's weights in the local cache (or None), and where they would come from."""
    if cfg.get("file"):
        return (cfg["file"] if os.path.isfile(cfg["file"]) else None), cfg["file"]
    if cfg.get("hf_hub"):
        from huggingface_hub import try_to_load_from_cache

        # open_clip's convention: 'org/repo/' (default file names) or 'org/repo/file.bin'.
        repo, filename = os.path.split(cfg["hf_hub"])
        names = [filename[:-4] + ".safetensors", filename] if filename else []
        names = names or ["open_clip_model.safetensors", "open_clip_pytorch_model.bin"]
        for name in names:
            hit = try_to_load_from_cache(repo, name, cache_dir=cache_dir)
            if isinstance(hit, str):
                return hit, f"huggingface.co/{repo}"
        return None, f"huggingface.co/{repo}"
    url = cfg.get("url", "")
    target = os.path.join(cache_dir or os.path.expanduser("~/.cache/clip"), os.path.basename(url))
    return (target if url and os.path.isfile(target) else None), url


def _fitting_models(open_clip, state: dict) -> list[str]:
    """Registered ViT-CLIP architectures whose sizes match a checkpoint's tensors."""
    try:
        conv, proj = state["visual.conv1.weight"], state["text_projection"]
        tok = state["token_embedding.weight"]
    except KeyError:  # not a standard open_clip ViT checkpoint: nothing to compare against
        return []

    def depth(prefix: str) -> int:
        return len({k[len(prefix) :].split(".")[0] for k in state if k.startswith(prefix)})

    found = (conv.shape[0], conv.shape[-1], depth("visual.transformer.resblocks."))
    found += (proj.shape[1], tok.shape[1], depth("transformer.resblocks."))
    names = []
    for name in open_clip.list_models():
        cfg = open_clip.get_model_config(name) or {}
        v, t = cfg.get("vision_cfg", {}), cfg.get("text_cfg", {})
        want = (v.get("width"), v.get("patch_size"), v.get("layers"), cfg.get("embed_dim"))
        if want + (t.get("width"), t.get("layers")) == found:
            names.append(name)
    return names


class OpenCLIPScorer(ImageTextScorer):
    """A frozen open_clip model scoring env frames against stage texts.

    Args:
        model_name: an open_clip architecture, one of ``open_clip.list_models()`` (e.g.
            ``"ViT-B-16"``, the paper's; ``"ViT-B-32"`` is ~2x faster). Custom architectures can
            be registered first with ``open_clip.add_model_config(path_to_json)``.
        pretrained: a pretrained tag of that model whose file is in the local cache
            (``"openai"``, the paper's CLIP; ``"laion2b_s34b_b88k"``; see
            ``open_clip.list_pretrained_tags_by_model``), or the path of a local state-dict file
            (``.bin``, ``.pt``, ``.safetensors``), or ``None`` for random weights (tests, timing).
            OpenAI's weights from a file need ``model_name="ViT-B-16-quickgelu"`` (tags set it).
        device: torch device the model runs on (``"cpu"``, ``"cuda"``, ``"cuda:1"``).
        precision: ``"fp32"``, ``"fp16"`` or ``"bf16"`` (half precision is for GPUs).
        view: which camera view of ``(n, V, H, W, 3)`` frames to read, ``0 <= view < V``
            (0: third-person, 1: wrist in our tasks). ``num_views`` is ``view + 1``.
        image_size: input size override in pixels (> 0; ``None``: the model's, 224 for
            ViT-B-16). Checkpoint position embeddings are interpolated to fit.
        cache_dir: where tag weights are looked up (``None``: the Hugging Face hub cache, and
            ``~/.cache/clip`` for URL-hosted weights).
        text_batch_size: texts per text-encoder forward pass (> 0; bounds memory).

    Raises:
        UnknownOpenCLIPModelError: ``model_name`` is not a registered architecture.
        OfflineWeightsError: ``pretrained`` is a tag whose weights are not cached.
        ScorerCheckpointError: the path does not exist, cannot be read, or does not fit.
        InvalidConfigError: another argument is out of its range.
    """

    def __init__(
        self,
        model_name: str = "ViT-B-16",
        pretrained: str | Path | None = "openai",
        device: str | torch.device = "cpu",
        precision: str = "fp32",
        view: int = 0,
        image_size: int | None = None,
        cache_dir: str | Path | None = None,
        text_batch_size: int = 64,
    ) -> None:
        super().__init__(device)
        if precision not in PRECISIONS:
            raise InvalidConfigError(f"precision={precision!r}: use one of {PRECISIONS}")
        for name, value, low in (("view", view, 0), ("text_batch_size", text_batch_size, 1)):
            if not isinstance(value, int) or value < low:
                raise InvalidConfigError(f"{name}={value!r}: must be an integer >= {low}")
        if image_size is not None and (not isinstance(image_size, int) or image_size <= 0):
            raise InvalidConfigError(f"image_size={image_size!r}: a positive int or None")
        oc = _open_clip()
        names = oc.list_models()
        if model_name not in names:
            close = difflib.get_close_matches(str(model_name), names, n=5)
            common = [n for n in ("ViT-B-16", "ViT-B-32", "ViT-L-14", "RN50") if n in names]
            raise UnknownOpenCLIPModelError(
                f"unknown open_clip model_name {model_name!r}; close matches: {close or 'none'}; "
                f"common: {common} ({len(names)} in open_clip.list_models()). Register a custom "
                "architecture first with open_clip.add_model_config('/path/to/config.json')"
            )
        self.model_name, self.view, self.num_views = model_name, view, view + 1
        self.precision, self.text_batch_size = precision, text_batch_size
        cache = None if cache_dir is None else str(cache_dir)
        self.checkpoint_path, tag_cfg = self._resolve_weights(oc, pretrained, cache)
        keys = ("mean", "std", "interpolation", "resize_mode")
        preprocess = {k: tag_cfg[k] for k in keys if k in tag_cfg}
        model = oc.create_model(
            model_name,
            pretrained=None,  # loaded below, so that a mismatch gets a useful message
            precision=precision,
            device=self.device,
            force_image_size=image_size,
            force_preprocess_cfg=preprocess if tag_cfg else None,
            # OpenAI weights were trained with QuickGELU; open_clip only warns about it.
            force_quick_gelu=bool(tag_cfg.get("quick_gelu", False)),
            pretrained_text=False,  # never fetch base text-tower weights from the hub
        )
        if self.checkpoint_path is not None:
            self._load(oc, model, self.checkpoint_path)
        self.model = model.eval().requires_grad_(False)
        try:
            self.tokenizer = oc.get_tokenizer(model_name)
        except Exception as exc:  # HF tokenizers need files that may not be cached offline
            msg = f"its tokenizer cannot be loaded offline ({exc}); use a CLIP ViT/RN model"
            raise ScorerCheckpointError(model_name, msg) from exc
        # size/mean/std/interpolation/resize_mode, as open_clip's own transforms would use them
        self.preprocess_cfg = cfg = oc.get_model_preprocess_cfg(model)
        size = cfg["size"]
        self.image_size = (size, size) if isinstance(size, int) else tuple(size[-2:])
        self.embed_dim = int(oc.get_model_config(model_name)["embed_dim"])
        self._input_dtype = oc.get_input_dtype(precision) or torch.float32
        self._mean = torch.tensor(cfg["mean"], device=self.device).view(1, 3, 1, 1)
        self._std = torch.tensor(cfg["std"], device=self.device).view(1, 3, 1, 1)

    # -- weights ------------------------------------------------------------------------------
    def _resolve_weights(self, oc, pretrained, cache_dir) -> tuple[str | None, dict]:
        """The checkpoint file to load (None: random weights) and the tag's config ({} if none)."""
        if pretrained is None:
            return None, {}
        is_tag = isinstance(pretrained, str)
        tag_cfg = oc.get_pretrained_cfg(self.model_name, pretrained) if is_tag else {}
        if tag_cfg:
            path, source = _cached_tag_file(tag_cfg, cache_dir)
            if path is None:
                raise OfflineWeightsError(
                    pretrained,
                    f"the weights of pretrained tag {pretrained!r} of {self.model_name} "
                    f"({source}) are not in the local cache ({cache_dir or 'default cache'}) "
                    "and cannot be downloaded on this offline machine. Copy the weights file "
                    "here and pass its path: OpenCLIPScorer(model_name="
                    f"'{self.model_name}', pretrained='/path/to/open_clip_model.bin')",
                )
            return path, tag_cfg
        path = Path(pretrained).expanduser()
        if path.is_file():
            return str(path), {}
        tags = oc.list_pretrained_tags_by_model(self.model_name)
        raise ScorerCheckpointError(
            path,
            ("is a directory, not a checkpoint file" if path.exists() else "no such file")
            + f" (nor a pretrained tag of {self.model_name}: {tags or 'it has none'}). Pass the "
            "path of a local checkpoint file, e.g. pretrained='/path/to/open_clip_model.bin', "
            "or pretrained=None for random weights",
        )

    def _load(self, oc, model: torch.nn.Module, path: str):
        """Load ``path`` into ``model`` strictly; on failure, say which keys and models fit."""
        try:  # open_clip's loader: converts other formats, resizes position embeddings
            return oc.load_checkpoint(model, path, strict=True)
        except Exception as exc:
            load_error = exc
        try:
            state = oc.factory.load_state_dict(path)
        except Exception as exc:
            raise ScorerCheckpointError(
                path,
                f"cannot be read as a state dict ({type(exc).__name__}: {exc}); save one "
                "with torch.save(model.state_dict(), path)",
            ) from exc
        ours = model.state_dict()
        missing = sorted(set(ours) - set(state))
        unexpected = sorted(set(state) - set(ours))
        shapes = [
            f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(ours[k].shape)}"
            for k in sorted(set(ours) & set(state))
            if hasattr(state[k], "shape") and tuple(state[k].shape) != tuple(ours[k].shape)
        ]
        found = {"missing keys": missing, "unexpected keys": unexpected, "shape mismatches": shapes}
        parts = [f"{len(v)} {k} (e.g. {', '.join(v[:3])})" for k, v in found.items() if v]
        parts = parts or [str(load_error)]
        fits = [n for n in _fitting_models(oc, state) if n != self.model_name]
        advice = (
            f"Its tensors fit {fits}: pass model_name={fits[0]!r}"
            if fits
            else "No registered architecture matches its shapes: pass the model_name it was "
            "trained with (register its config with open_clip.add_model_config if custom)"
        )
        raise ScorerCheckpointError(
            path, f"does not fit model_name={self.model_name!r}: {'; '.join(parts)}. {advice}"
        ) from load_error

    # -- encoders -----------------------------------------------------------------------------
    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """The model's input ``(n, 3, h, w)`` from ``uint8`` frames ``(n, V, H, W, 3)``: the
        configured view, resized (open_clip's resize mode) and normalized with its mean/std."""
        x = images[:, self.view].permute(0, 3, 1, 2).to(self.device, torch.float32) / 255.0
        (th, tw), (h, w) = self.image_size, x.shape[-2:]
        if (h, w) != (th, tw):
            # The sizes of open_clip's torchvision transforms (Resize, ResizeKeepRatio, CenterCrop).
            resize_mode, cfg = self.preprocess_cfg["resize_mode"], self.preprocess_cfg
            mode = "bilinear" if cfg["interpolation"] == "bilinear" else "bicubic"
            if resize_mode == "squash":
                nh, nw = th, tw
            elif resize_mode == "shortest" and th == tw:  # Resize(int) truncates the long side
                nh, nw = (th, int(th * w / h)) if h <= w else (int(tw * h / w), tw)
            else:
                pick = min if resize_mode == "shortest" else max
                ratio = pick(h / th, w / tw)
                nh, nw = max(1, round(h / ratio)), max(1, round(w / ratio))
            x = F.interpolate(x, size=(nh, nw), mode=mode, antialias=True, align_corners=False)
            dh, dw = th - nh, tw - nw
            if resize_mode == "longest":  # pad the short side, centred
                pad = (dw // 2, dw - dw // 2, dh // 2, dh - dh // 2)
                x = F.pad(x, pad, value=cfg.get("fill_color", 0) / 255.0)
            elif resize_mode == "shortest":  # center-crop the long side
                top, left = int(round(-dh / 2.0)), int(round(-dw / 2.0))
                x = x[..., top : top + th, left : left + tw]
            x = x.clamp(0.0, 1.0)  # bicubic overshoots; PIL clips to uint8 the same way
        return ((x - self._mean) / self._std).to(self._input_dtype)

    def _encode_images(self, images: torch.Tensor) -> torch.Tensor:
        return self.model.encode_image(self.preprocess(images))

    def _encode_texts(self, texts: list[str]) -> torch.Tensor:
        tokens = self.tokenizer(texts).to(self.device).split(self.text_batch_size)
        return torch.cat([self.model.encode_text(chunk) for chunk in tokens])
