"""Long-Horizon Memory (paper section 3, "LHM"; DESIGN section 5): selective context, gated fusion.

Batched over ``n`` environments (torch). Every env owns a store of ``L`` items ``m_i`` of size
``d`` with insertion timestamps ``tau_i`` (in steps of that env's episode), selection counts and
a valid flag. One :meth:`LongHorizonMemory.step` per env step does, for env ``e`` at its step
``t`` (``t = 0`` right after a reset)::

    x      = LN(P latent)                      # linear projection to d, LayerNorm (no affine)
    q      = Wq x,   k_i = Wk (m_i + PE(t - tau_i)),   v_i = Wv m_i     # PE: sinusoidal of age
    a_i    = softmax_i(<q, k_i> / sqrt(d))     # over the env's *valid* items only
    S      = TopK(a, K)                        # fewer than K while the store holds fewer items
    h      = sum_{i in S} a~_i v_i,   a~_i = a_i / sum_{j in S} a_j     # renormalized over S
    g      = sigmoid(w_g^T [h; x])             # attention gate; g = 0 and h = 0 on an empty store
    x~     = (1 - g) x + g h                   # fused latent
    s      = GRU([x~; x - x_prev], s_prev)     # single-layer GRU cell, hidden gru_hidden
    p      = sigmoid(w_o^T s + b_o)            # GRU readout = progress gate
    r_prog = sg(p) * r_base                    # gradients blocked

The GRU reads the fused stream together with the latent's step ``x - x_prev`` (zero on an
episode's first step): steady progress gives a consistent step, oscillation one that flips sign,
a difference a GRU picks up in a few hundred updates (over ``x~`` alone, with truncated gradients,
it did not learn in that budget).

**The progress gate is the GRU readout ``p``**, not the attention gate ``g``: ``p`` is the one
trained on a progress target (below), so it can learn to fall on oscillating / repeated-failure
histories; ``g`` only decides how much history enters ``x~`` and is returned as ``gate``. Both
are returned detached, so no gradient reaches the policy or the memory through ``r_prog``.

Write-back and insertion (no_grad, after the readout, in this order):

* write-back of ``LN(x~)`` to the selected items only:
  ``m_i <- (1 - beta a~_i) m_i + beta a~_i LN(x~)`` for ``i in S`` (``beta = write_rate``); their
  selection counts ``c_i`` grow by 1. The LayerNorm keeps written items on the scale of inserted
  ones: ``x~`` mixes in ``h = sum a~_i W_v m_i``, so writing it back raw fed ``W_v``'s gain into
  the store on every selection, and over a 400-step episode the items grew to 1e37 and then NaN.
* insertion of ``x`` (the projected latent, not ``x~``) every step with timestamp ``t``: into the
  first empty slot while there is one, else it **replaces** (no averaging) the valid item of lowest
  utility ``U_i = w_u * usage_i + w_r * recency_i - w_d * redundancy_i`` with
  ``usage_i = c_i / (age_i + 1)`` (selection frequency, in [0, 1]),
  ``recency_i = exp(-age_i / L)`` (in (0, 1]) and
  ``redundancy_i = max_{j != i} cos(m_i, m_j)`` (in [-1, 1]; a duplicate scores 1), ties broken by
  the lowest slot. Redundant, stale, unused items leave first.

Because attention runs before insertion, the store (and ``mask``) holds 0 items on an episode's
first step, then ``min(t, K)`` selected items at step ``t``: a policy consuming ``context`` must
accept an all-False mask on the first step.

Training target (:meth:`LongHorizonMemory.learn`): the readout logit of the last :meth:`step`
predicts whether the stage score is rising over the SAR gating window that ends at that step,
``y = 1[G(t) > epsilon]``, with ``G`` the window's sum of r_stage (``u_bar(t) - u_bar(t - 8)``
of the active stage, :class:`~evovla_sb3.rewards.sar.StageTracker`) and ``epsilon =
progress_epsilon`` (0.05, a third of the gate threshold). Oscillating scores cancel inside the
window sum and stalled ones leave it near 0, while a completion raises it for about a window; the
bare sign of r_stage (tried first) was met about as often by score jitter under random actions
as by the expert on real rollouts. ``G(t)`` is known when the step runs (the tracker scores the
frame first), so the loss is taken right after the step and a closed window's gradient step
overlaps the env step that follows. (An earlier reading predicted ``G(t + 1)``: its loss came one
env step later, just before the next memory step, which then waited for the gradient step.)
The signal is whatever :meth:`learn` is given; tests feed constructed ones. The loss is binary
cross-entropy; Adam (own optimizer, ``lr``) over all memory parameters (projection, ``Wq``,
``Wk``, ``Wv``, ``w_g``, GRU, readout), stepped once per window of ``bptt_steps`` steps with the
window's mean loss back-propagated through its GRU states (truncated BPTT); the stored items
enter each step as constants. Steady progress (r_stage > 0) pushes ``p`` towards 1; oscillation
(r_stage alternating sign) towards 0.5 and repeated failure (r_stage <= 0) towards 0, so
``r_prog`` is suppressed exactly where progress signals are spurious.
Call order per env step: env step -> ``step(x_t)`` -> ``learn(G(t))`` -> ``reset(done)``; envs
reset between ``step`` and ``learn`` are left out of the loss.

Overlap: the Adam step that closes a BPTT window runs in a worker thread while the caller steps
the envs; the next :meth:`LongHorizonMemory.step` (and ``reset``, ``state_dict``) waits for it
first, so results equal a serial run. Read the weights after :meth:`LongHorizonMemory.wait`.

Determinism: weights are initialized from a local ``torch.Generator(seed)`` (the global torch RNG
is untouched) and nothing else is random. :meth:`LongHorizonMemory.state_dict` holds the weights,
the stores, the GRU states and the optimizer, so a restored instance reproduces the next step.
"""

from __future__ import annotations

import copy
import math
import numbers
from concurrent.futures import Future
from typing import Annotated

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field, model_validator
from torch import nn

from evovla_sb3.errors import EvoVLAError, InvalidConfigError
from evovla_sb3.rewards.threads import REWARD_THREADS, worker
from evovla_sb3.settings import Settings

__all__ = ["LongHorizonMemory", "MemoryConfig", "MemoryInputError", "sinusoidal_encoding"]


class MemoryInputError(EvoVLAError, ValueError):
    """A latent, reward or mask of the wrong shape, or holding NaN or infinite values."""


_NONNEGATIVE = Field(ge=0, allow_inf_nan=False)


class MemoryConfig(Settings):
    """LHM hyperparameters (paper Table 7 where it gives them); validated on construction.

    Attributes:
        length: store capacity ``L`` per env, int >= 1 (paper: 16).
        dim: item / latent size ``d``, int >= 2 (paper: 128).
        top_k: selected items ``K``, int in [1, length] (default 4).
        input_dim: size of the env-side latent fed to :meth:`LongHorizonMemory.step` (e.g. the
            scorer's image embedding, 512 for CLIP ViT-B/16), int >= 1; projected to ``dim``.
        lr: Adam learning rate of the memory's own optimizer, finite > 0 (default 1e-3).
        gru_hidden: GRU hidden width, int >= 1 (paper: 128).
        write_rate: write-back strength ``beta`` in [0, 1] (0 disables write-back).
        w_usage: eviction weight of selection frequency, finite >= 0 (used items stay).
        w_recency: eviction weight of recency ``exp(-age / L)``, finite >= 0 (new items stay).
        w_redundancy: eviction weight of redundancy (max cosine to the other items), finite >= 0
            (duplicates leave).
        bptt_steps: truncated-BPTT window of :meth:`LongHorizonMemory.learn`, int >= 1: the
            losses of this many steps are summed and back-propagated through the GRU states
            together, then one Adam step runs and the state graph is cut (1 = one-step gradients).
        progress_epsilon: a progress signal above this counts as progress in the training
            target, finite >= 0 (default 0.05 for the SAR window sum; module doc).
    """

    length: Annotated[int, Field(ge=1)] = 16
    dim: Annotated[int, Field(ge=2)] = 128
    top_k: Annotated[int, Field(ge=1)] = 4
    input_dim: Annotated[int, Field(ge=1)] = 512
    lr: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 1e-3
    gru_hidden: Annotated[int, Field(ge=1)] = 128
    # 0 disables write-back
    write_rate: Annotated[float, Field(ge=0, le=1)] = 1.0
    w_usage: Annotated[float, _NONNEGATIVE] = 1.0
    w_recency: Annotated[float, _NONNEGATIVE] = 1.0
    w_redundancy: Annotated[float, _NONNEGATIVE] = 1.0
    bptt_steps: Annotated[int, Field(ge=1)] = 8
    progress_epsilon: Annotated[float, _NONNEGATIVE] = 0.05

    @model_validator(mode="after")
    def _top_k_within_length(self) -> MemoryConfig:
        if self.top_k > self.length:
            raise ValueError(
                f"top_k = {self.top_k} is out of range: must be in [1, length = {self.length}]"
            )
        return self


def sinusoidal_encoding(age: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Transformer sinusoidal encoding of ``age`` (any shape) -> ``age.shape + (dim,)``.

    ``PE[2j] = sin(age / max_period^(2j/dim))``, ``PE[2j+1] = cos(...)``; components in [-1, 1].
    """
    half = (dim + 1) // 2
    freqs = torch.exp(
        -math.log(max_period) * torch.arange(half, dtype=torch.float32, device=age.device) * 2 / dim
    )
    ang = age.to(torch.float32).unsqueeze(-1) * freqs
    pe = torch.stack([torch.sin(ang), torch.cos(ang)], dim=-1).flatten(-2)
    return pe[..., :dim]


class LongHorizonMemory(nn.Module):
    """Per-env memory store with Top-K attention, gated fusion, GRU progress gate (module doc).

    Args:
        n_envs: number of environments (rows of every batched input).
        config: :class:`MemoryConfig` (defaults when None).
        seed: seeds the weight init (local generator; module doc, "Determinism").
        device: torch device of weights and stores.
        threads: torch intra-op threads of the gradient-step worker, int >= 1 or None for
            torch's default (:mod:`~evovla_sb3.rewards.threads`: why 1).
    """

    def __init__(
        self,
        n_envs: int,
        config: MemoryConfig | None = None,
        seed: int = 0,
        device="cpu",
        threads: int | None = REWARD_THREADS,
    ):
        super().__init__()
        self.config = config if config is not None else MemoryConfig()
        if not isinstance(self.config, MemoryConfig):
            raise InvalidConfigError(f"config={config!r} must be a MemoryConfig or None")
        if isinstance(n_envs, bool) or not isinstance(n_envs, numbers.Integral) or n_envs < 1:
            raise InvalidConfigError(f"n_envs={n_envs!r}: must be an int >= 1")
        cfg = self.config
        self.n_envs = int(n_envs)
        d, h = cfg.dim, cfg.gru_hidden
        self.proj = nn.Linear(cfg.input_dim, d)
        self.w_q = nn.Linear(d, d, bias=False)
        self.w_k = nn.Linear(d, d, bias=False)
        self.w_v = nn.Linear(d, d, bias=False)
        self.w_g = nn.Linear(2 * d, 1, bias=False)
        self.gru = nn.GRUCell(2 * d, h)
        self.readout = nn.Linear(h, 1)
        gen = torch.Generator().manual_seed(int(seed))
        with torch.no_grad():  # nn defaults (uniform +-1/sqrt(fan_in)), drawn from ``gen``
            for mod in (self.proj, self.w_q, self.w_k, self.w_v, self.w_g, self.readout):
                bound = 1.0 / math.sqrt(mod.in_features)
                for p in mod.parameters():
                    p.copy_(torch.rand(p.shape, generator=gen) * 2 * bound - bound)
            bound = 1.0 / math.sqrt(h)
            for p in self.gru.parameters():
                p.copy_(torch.rand(p.shape, generator=gen) * 2 * bound - bound)
        n, L = self.n_envs, cfg.length
        self.register_buffer("items", torch.zeros(n, L, d))
        self.register_buffer("valid", torch.zeros(n, L, dtype=torch.bool))
        self.register_buffer("timestamps", torch.zeros(n, L, dtype=torch.long))
        self.register_buffer("uses", torch.zeros(n, L))
        self.register_buffer("t", torch.zeros(n, dtype=torch.long))
        self.register_buffer("gru_state", torch.zeros(n, h))
        self.register_buffer("prev_x", torch.zeros(n, d))
        self.to(device)
        self.optimizer = torch.optim.Adam(self.parameters(), lr=cfg.lr, fused=True)
        self._pending: torch.Tensor | None = None  # readout logits of the last step (with graph)
        self._pending_ok: torch.Tensor | None = None  # envs not reset since that step
        self._state_graph: torch.Tensor | None = None  # GRU state with graph since the last cut
        self._graph_steps = 0  # steps since the last cut
        self._losses: list[torch.Tensor] = []  # un-stepped losses of this BPTT window
        # a closed window's backward pass and Adam step run here, overlapping the env step
        self._worker = worker("lhm-update", threads)
        self._pending_update: Future | None = None
        self._pe_table: torch.Tensor | None = None  # sinusoidal encodings of ages 0, 1, ...

    # ------------------------------------------------------------------ inputs
    def _tensor(self, name: str, x, shape: tuple[int, ...]) -> torch.Tensor:
        if isinstance(x, torch.Tensor):
            t = x.detach().to(device=self.items.device, dtype=torch.float32)
            finite = bool(torch.isfinite(t).all())
        else:  # checked in numpy: a third of the cost of the torch check on small inputs
            a = np.asarray(x, dtype=np.float32)
            finite = bool(np.isfinite(a).all())
            t = torch.from_numpy(a).to(self.items.device)
        if tuple(t.shape) != shape:
            raise MemoryInputError(f"{name} has shape {tuple(t.shape)}; expected {shape}")
        if not finite:
            raise MemoryInputError(f"{name} holds NaN or infinite values; all must be finite")
        return t

    def _mask(self, mask) -> torch.Tensor:
        if mask is None:
            return torch.ones(self.n_envs, dtype=torch.bool, device=self.items.device)
        m = mask.detach() if isinstance(mask, torch.Tensor) else torch.as_tensor(mask)
        if tuple(m.shape) != (self.n_envs,) or m.dtype != torch.bool:
            raise MemoryInputError(
                f"mask has shape {tuple(m.shape)} and dtype {m.dtype}; expected ({self.n_envs},) "
                "bool"
            )
        return m.to(self.items.device)

    # ------------------------------------------------------------------ pieces
    def utility(self) -> torch.Tensor:
        """Eviction utility ``U`` of every slot, ``(n, L)``; +inf on empty slots (module doc)."""
        cfg = self.config
        age = (self.t.unsqueeze(1) - self.timestamps).to(torch.float32)
        usage = self.uses / (age + 1.0)
        recency = torch.exp(-age / cfg.length)
        unit = F.normalize(self.items, dim=-1)
        cos = unit @ unit.transpose(1, 2)
        other = self.valid.unsqueeze(1) & self.valid.unsqueeze(2)
        other &= ~torch.eye(cfg.length, dtype=torch.bool, device=cos.device)
        redundancy = cos.masked_fill(~other, -1.0).amax(dim=-1)
        u = cfg.w_usage * usage + cfg.w_recency * recency - cfg.w_redundancy * redundancy
        return u.masked_fill(~self.valid, math.inf)

    def _insert(self, x: torch.Tensor) -> torch.Tensor:
        """Insert ``x`` (n, d) per env (empty slot first, else lowest utility); return the slots."""
        L = self.config.length
        slot_ids = torch.arange(L, device=x.device)
        first_empty = torch.where(~self.valid, slot_ids, L).amin(dim=1)
        evict = self.utility().argmin(dim=1)
        slot = torch.where(first_empty < L, first_empty, evict)
        rows = torch.arange(self.n_envs, device=x.device)
        self.items[rows, slot] = x
        self.valid[rows, slot] = True
        self.timestamps[rows, slot] = self.t
        self.uses[rows, slot] = 0.0
        return slot

    def _age_encoding(self, age: torch.Tensor) -> torch.Tensor:
        """:func:`sinusoidal_encoding` of ``age`` looked up in a table grown on demand."""
        needed = int(age.max()) + 1
        if self._pe_table is None or len(self._pe_table) < needed:
            size = max(needed, 2 * (0 if self._pe_table is None else len(self._pe_table)), 256)
            ages = torch.arange(size, device=self.items.device)
            self._pe_table = sinusoidal_encoding(ages, self.config.dim)
        return self._pe_table[age]

    # ------------------------------------------------------------------ API
    def step(self, latent, r_base) -> dict:
        """One memory step for every env; see the module doc for every quantity.

        Args:
            latent: ``(n_envs, input_dim)`` env-side latents.
            r_base: ``(n_envs,)`` base progress reward (e.g. POE's ``r_base``).

        Returns:
            dict of detached tensors: ``context`` ``(n, K, d)`` the selected stored items (zeros
            where not valid), ``mask`` ``(n, K)`` bool, ``indices`` ``(n, K)`` their slots (-1
            where not valid), ``weights`` ``(n, K)`` the renormalized ``a~`` (0 where not valid),
            ``gate`` ``(n,)`` the attention gate ``g``, ``progress_gate`` ``(n,)`` the GRU
            readout ``p``, ``r_prog`` ``(n,)`` = ``progress_gate * r_base``, ``fused`` ``(n, d)``
            and ``slot`` ``(n,)`` where ``x`` was inserted.
        """
        self.wait()
        cfg = self.config
        n, d, K = self.n_envs, cfg.dim, cfg.top_k
        lat = self._tensor("latent", latent, (n, cfg.input_dim))
        rb = self._tensor("r_base", r_base, (n,))

        x = F.layer_norm(self.proj(lat), (d,))
        mem = self.items.clone()  # constants for this step's graph (the buffers change below)
        valid = self.valid.clone()
        age = self.t.unsqueeze(1) - self.timestamps
        q = self.w_q(x)
        k = self.w_k(mem + self._age_encoding(age))
        scores = torch.einsum("nd,nld->nl", q, k) / math.sqrt(d)
        scores = scores.masked_fill(~valid, -math.inf)
        any_valid = valid.any(dim=1)
        a = torch.softmax(scores.masked_fill(~any_valid.unsqueeze(1), 0.0), dim=1)
        a = a.masked_fill(~valid, 0.0)
        # valid items first (a > 0 there); a stable sort breaks the ties among the zeros of
        # invalid slots by index, where topk's order is unspecified (it made runs differ)
        idx = torch.sort(a.detach(), dim=1, descending=True, stable=True).indices[:, :K]
        sel_mask = torch.gather(valid, 1, idx)
        a_sel = torch.gather(a, 1, idx) * sel_mask
        w = a_sel / a_sel.sum(dim=1, keepdim=True).clamp_min(1e-12)
        # values of the selected items only (W_v is linear: the same as selecting W_v m_i)
        v_sel = self.w_v(torch.gather(mem, 1, idx.unsqueeze(-1).expand(n, K, d)))
        h = torch.einsum("nk,nkd->nd", w, v_sel)
        g = torch.sigmoid(self.w_g(torch.cat([h, x], dim=-1))).squeeze(-1) * any_valid
        fused = (1 - g).unsqueeze(-1) * x + g.unsqueeze(-1) * h
        if self._state_graph is None or self._graph_steps >= cfg.bptt_steps:
            self._state_graph, self._graph_steps, self._losses = None, 0, []
            prev = self.gru_state.clone()
        else:
            prev = self._state_graph
        first = (self.t == 0).unsqueeze(1)
        delta = torch.where(first, torch.zeros_like(x), x - self.prev_x.clone())
        state = self.gru(torch.cat([fused, delta], dim=-1), prev)
        self._state_graph = state if torch.is_grad_enabled() else None
        self._graph_steps += 1
        logit = self.readout(state).squeeze(-1)
        p = torch.sigmoid(logit).detach()
        self._pending = logit
        self._pending_ok = torch.ones(n, dtype=torch.bool, device=logit.device)

        with torch.no_grad():
            rows = torch.arange(n, device=x.device).unsqueeze(1).expand(n, K)
            beta = cfg.write_rate * w.detach() * sel_mask
            written = F.layer_norm(fused.detach(), (d,))
            old = self.items[rows, idx]
            self.items[rows, idx] = torch.where(
                sel_mask.unsqueeze(-1),
                (1 - beta).unsqueeze(-1) * old + beta.unsqueeze(-1) * written.unsqueeze(1),
                old,
            )
            self.uses[rows, idx] += sel_mask.to(self.uses.dtype)
            slot = self._insert(x.detach())
            self.gru_state.copy_(state.detach())
            self.prev_x.copy_(x.detach())
            self.t += 1
        context = torch.gather(mem, 1, idx.unsqueeze(-1).expand(n, K, d)) * sel_mask.unsqueeze(-1)
        return {
            "context": context,
            "mask": sel_mask,
            "indices": torch.where(sel_mask, idx, torch.full_like(idx, -1)),
            "weights": w.detach(),
            "gate": g.detach(),
            "progress_gate": p,
            "r_prog": p * rb,
            "fused": fused.detach(),
            "slot": slot,
        }

    def learn(self, progress) -> float:
        """BCE of the last step's readout logit against ``1[progress > epsilon]``; its value.

        ``progress``: the progress signal of the last :meth:`step`'s frame (the SAR window sum
        ending there; see the module doc), ``(n_envs,)``.

        The loss joins the current truncated-BPTT window; once the window holds ``bptt_steps``
        steps, their mean is back-propagated (through the GRU states of the window), one Adam
        step runs and the GRU state graph is cut. Envs reset since the last :meth:`step` are
        left out; NaN (and nothing stored) when there is no pending step or every env was reset.
        Consumes the pending step.
        """
        y = self._tensor("progress", progress, (self.n_envs,))
        if self._pending is None or not bool(self._pending_ok.any()):
            self._pending = self._pending_ok = None
            return math.nan
        ok = self._pending_ok
        loss = F.binary_cross_entropy_with_logits(
            self._pending[ok], (y[ok] > self.config.progress_epsilon).to(y.dtype)
        )
        self._pending = self._pending_ok = None
        self._losses.append(loss)
        if self._graph_steps >= self.config.bptt_steps:
            window = torch.stack(self._losses).mean()
            self._pending_update = self._worker.submit(self._descend, window)
            self._state_graph, self._graph_steps, self._losses = None, 0, []
        return float(loss.detach())

    def _descend(self, loss: torch.Tensor) -> None:
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()

    def wait(self) -> None:
        """Finish the Adam step a closed BPTT window started (it overlaps the env step)."""
        if self._pending_update is not None:
            pending, self._pending_update = self._pending_update, None
            pending.result()

    def reset(self, mask=None) -> None:
        """Clear the stores, timestamps, counts, step counters and GRU states of envs in ``mask``.

        ``mask``: ``(n_envs,)`` bool, or None for every env.
        """
        self.wait()
        m = self._mask(mask)
        with torch.no_grad():
            self.items[m] = 0.0
            self.valid[m] = False
            self.timestamps[m] = 0
            self.uses[m] = 0.0
            self.t[m] = 0
            self.gru_state[m] = 0.0
            self.prev_x[m] = 0.0
        if self._pending_ok is not None:
            self._pending_ok = self._pending_ok & ~m
        if self._state_graph is not None:  # out of place: the window's graph stays intact
            self._state_graph = self._state_graph * (~m).unsqueeze(1).to(self._state_graph.dtype)

    def state_dict(self, *args, **kwargs) -> dict:  # noqa: D102 - documented below
        """Config, weights and buffers (stores, GRU states) and the optimizer.

        The pending step and the open truncated-BPTT window of :meth:`learn` (graphs) are not
        saved: a restored instance starts a new window. Checkpoint right after the ``learn`` that
        closes a window (every ``bptt_steps`` steps) to continue bit-identically; elsewhere the
        next step is still identical, the later optimizer steps fall at other times.
        Holds only tensors, numbers, strings and dicts (``torch.load(weights_only=True)`` works).
        """
        self.wait()
        return {
            "config": self.config.to_dict(),
            "n_envs": self.n_envs,
            "module": copy.deepcopy(super().state_dict(*args, **kwargs)),
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
        }

    def load_state_dict(self, state: dict, strict: bool = True, assign: bool = False):
        """Restore :meth:`state_dict` output; config and ``n_envs`` must match this instance's."""
        self.wait()
        if state.get("config") != self.config.to_dict() or state.get("n_envs") != self.n_envs:
            raise InvalidConfigError(
                f"checkpoint LHM config {state.get('config')} with n_envs={state.get('n_envs')} "
                f"differs from this instance's {self.config.to_dict()} with n_envs={self.n_envs}: "
                "build LongHorizonMemory(state['n_envs'], MemoryConfig(**state['config']))"
            )
        result = super().load_state_dict(state["module"], strict=strict, assign=assign)
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
        self._pending = self._pending_ok = None
        self._state_graph, self._graph_steps, self._losses = None, 0, []
        return result
