"""Pose-Based Object Exploration (paper section 3, "POE"): world models and curiosity rewards.

``z`` is the 6-D gripper-to-object pose of :func:`evovla_sb3.rewards.pose.relative_pose`
(translation m, axis-angle rad); ``a`` the 7-D env action in [-1, 1].

* :class:`ForwardModel` ``f(z_t, a_t) -> z_hat_{t+1}`` predicts the **delta**: ``z_hat = z_t +
  delta_scale * mlp([z_t, a_t])``, last layer zero-initialized (untrained model = "nothing
  moves"). Per-step changes are <= 0.02 m / 0.1 rad (section 3 controller), so predicting them in
  units of ``delta_scale`` keeps targets O(0.1-1) instead of regressing 1e-3 offsets on top of
  0.1-sized absolute poses.
* :class:`InverseModel` ``g(z_t, z_{t+1}) -> a_hat_t``; it receives the same 12 numbers but
  re-expresses them internally as ``[z_t, (z_{t+1} - z_t) / delta_scale]`` for the same reason.
* :class:`PoseCuriosity` owns both, one Adam over both (stepped every ``update_every``-th
  :meth:`PoseCuriosity.step`) and a replay of recent transitions; it returns ``r_cur`` and
  ``r_base`` per env.

Rewards (per env ``i``), with the prediction made *before* the update on this step:

* raw ``r_cur_raw = eta / 2 * ||sg(z_hat) - z_{t+1}||^2`` (paper eq., physical units: ~1e-4 and
  falling as the model learns, against r_stage ~0.05 per step).
* normalized ``r_cur = eta * target_scale * e / rms(e)`` with ``e = ||sg(z_hat) - z_{t+1}||^2 / 2``
  and ``rms(e)`` the running root-mean-square of every ``e`` seen so far, this step's included
  (RND-style: divided, not centred, by an all-history scale). ``rms`` is the standard deviation
  about zero of this non-negative quantity; unlike the centred std it needs no prior (SB3's
  ``RunningMeanStd`` prior var = 1 swamps raw values whose variance is ~1e-8) and is never 0 after
  the first nonzero error, so a 1-env first step gives exactly ``eta * target_scale``. ``eta``
  would cancel inside the ratio, so it multiplies outside. A fresh model gives ~0.05 per step
  (r_stage's scale); because the scale is all-history, ``r_cur`` then decays as the model learns,
  which is the point of curiosity. ``normalize_reward=False`` returns the raw value.
* ``L_F`` is the forward training loss (MSE over a replay batch and the 6 components, in units of
  ``delta_scale``: ``mean(((z_{t+1} - z_t) / delta_scale - mlp)^2)``, measured on the batch before
  each gradient step, averaged over ``updates_per_step``). ``L_F_bar`` is its EMA with weight
  ``loss_ema`` (initialized to the first loss), ``r_base = ReLU(L_F_bar(t-1) - L_F_bar(t))``, the
  same scalar for every env (0 on the first step and whenever no update runs).

Update schedule: the models train on every ``update_every``-th call of :meth:`PoseCuriosity.step`
(the first call included), ``updates_per_step`` gradient steps each time. The paper updates its
world models once per PPO epoch; a wrapper sees no epochs, so it trains on a fixed cadence of
env steps instead. Every 4th step (the default) with 128-transition batches draws each
transition ~4 times at 8 envs; each update costs ~5 ms of a 2-core CPU (its batch loss and
backward pass), which every step would add to every env step.

Overlap: each update's batch loss is computed in :meth:`PoseCuriosity.step` (so ``L_F`` and
``r_base`` are exact), and its backward pass and Adam step run in a worker thread, started by
:meth:`~PoseCuriosity.launch` once the caller has finished the step's other reward work (so it
overlaps the env step, not the memory's step); the next :meth:`~PoseCuriosity.step` (or
``state_dict``) launches it if nobody did and waits for it first.
Every operation runs in the same order as a serial update, so results are identical; only the
wall time of the gradient step is hidden (torch releases the GIL). Read the models' weights
after :meth:`PoseCuriosity.wait`.

There is no per-env state (the models and statistics are shared; the previous pose is the
wrapper's business), so :meth:`PoseCuriosity.reset` only validates its mask.

Determinism: weights are initialized from ``torch.Generator`` seeded with ``seed`` (the global
torch RNG is untouched) and replay batches are drawn from ``np.random.default_rng(seed)``; nothing
else is random, so the same seed and inputs give bit-identical outputs on one device.
"""

from __future__ import annotations

import copy
import math
from concurrent.futures import Future
from typing import Annotated

import numpy as np
import torch
from pydantic import Field
from torch import nn

from evovla_sb3.errors import InvalidConfigError
from evovla_sb3.rewards.pose import InvalidPoseError
from evovla_sb3.rewards.threads import REWARD_THREADS, worker
from evovla_sb3.settings import Settings

Z_DIM = 6
A_DIM = 7


def _mlp(n_in: int, n_out: int, width: int, generator: torch.Generator | None) -> nn.Sequential:
    """Linear + LayerNorm + ReLU, twice, then Linear; ``generator`` seeds the init."""
    layers = nn.Sequential(
        nn.Linear(n_in, width),
        nn.LayerNorm(width),
        nn.ReLU(),
        nn.Linear(width, width),
        nn.LayerNorm(width),
        nn.ReLU(),
        nn.Linear(width, n_out),
    )
    if generator is not None:  # same scheme as nn.Linear.reset_parameters, seeded locally
        for m in layers:
            if isinstance(m, nn.Linear):
                bound = 1.0 / math.sqrt(m.in_features)
                with torch.no_grad():
                    m.weight.uniform_(-bound, bound, generator=generator)
                    m.bias.uniform_(-bound, bound, generator=generator)
    return layers


class _WorldModel(nn.Module):
    """Shared constructor of the two world models: an MLP over pose (and action) vectors."""

    def __init__(
        self,
        n_in: int,
        n_out: int,
        width: int,
        delta_scale: float,
        generator: torch.Generator | None,
    ):
        super().__init__()
        self.delta_scale = float(delta_scale)
        self.net = _mlp(n_in, n_out, width, generator)


class ForwardModel(_WorldModel):
    """``f(z_t, a_t) = z_t + delta_scale * mlp([z_t, a_t])``: 13 -> width -> width -> 6."""

    def __init__(
        self,
        width: int = 256,
        delta_scale: float = 0.05,
        z_dim: int = Z_DIM,
        a_dim: int = A_DIM,
        generator: torch.Generator | None = None,
    ):
        super().__init__(z_dim + a_dim, z_dim, width, delta_scale, generator)
        with torch.no_grad():  # untrained prediction: no change
            self.net[-1].weight.zero_()
            self.net[-1].bias.zero_()

    def delta(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Predicted ``(z_{t+1} - z_t) / delta_scale``, shape ``(n, 6)``."""
        return self.net(torch.cat([z, a], dim=-1))

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Predicted ``z_{t+1}``, shape ``(n, 6)``."""
        return z + self.delta_scale * self.delta(z, a)


class InverseModel(_WorldModel):
    """``g(z_t, z_{t+1}) -> a_t``: 12 -> width -> width -> 7 (input re-expressed, see module)."""

    def __init__(
        self,
        width: int = 256,
        delta_scale: float = 0.05,
        z_dim: int = Z_DIM,
        a_dim: int = A_DIM,
        generator: torch.Generator | None = None,
    ):
        super().__init__(2 * z_dim, a_dim, width, delta_scale, generator)

    def forward(self, z: torch.Tensor, z_next: torch.Tensor) -> torch.Tensor:
        """Predicted action ``(n, 7)``."""
        return self.net(torch.cat([z, (z_next - z) / self.delta_scale], dim=-1))


_POSITIVE = Field(gt=0, allow_inf_nan=False)
_NONNEGATIVE = Field(ge=0, allow_inf_nan=False)


class POEConfig(Settings):
    """POE hyperparameters (paper Table 7 where it gives them); validated on construction.

    Attributes:
        lr: Adam learning rate of the world models (paper: 1e-3).
        width: hidden width of both MLPs (paper: 256).
        eta: curiosity scale in ``r_cur = eta / 2 * ||.||^2`` (paper: 1.0).
        lambda_forward: weight of ``L_F`` in the world-model loss (paper: 1.0).
        lambda_inverse: weight of ``L_I`` (paper: 0.1).
        replay_size: ring-buffer capacity in transitions (recent ones overwrite the oldest).
        batch_size: transitions per gradient step, drawn uniformly with replacement (the paper
            gives none; 128 keeps the one update per VecEnv step a small part of a step).
        updates_per_step: gradient steps each time the models train (0 freezes them).
        update_every: the models train on every ``update_every``-th :meth:`PoseCuriosity.step`
            call, int >= 1 (1: every call; module doc: why 4).
        loss_ema: EMA weight of the smoothed forward loss ``L_F_bar`` in (0, 1].
        delta_scale: unit (m and rad per step) of the models' predicted pose change, > 0.
        normalize_reward: divide ``r_cur`` by the running RMS of the raw errors (module doc).
        target_scale: typical size of the normalized ``r_cur`` (times ``eta``), > 0.
        norm_eps: floor added to the running RMS, > 0.
        action_dim: size of the env's action vector, int >= 1 (7 on our tasks, robosuite's
            OSC_POSE arms and gymnasium's Pusher).
    """

    lr: Annotated[float, _POSITIVE] = 1e-3
    width: Annotated[int, Field(ge=1)] = 256
    eta: Annotated[float, _NONNEGATIVE] = 1.0
    lambda_forward: Annotated[float, _NONNEGATIVE] = 1.0
    lambda_inverse: Annotated[float, _NONNEGATIVE] = 0.1
    replay_size: Annotated[int, Field(ge=1)] = 4096
    batch_size: Annotated[int, Field(ge=1)] = 128
    # 0 freezes the world models
    updates_per_step: Annotated[int, Field(ge=0)] = 1
    update_every: Annotated[int, Field(ge=1)] = 4
    loss_ema: Annotated[float, Field(gt=0, le=1)] = 0.05
    delta_scale: Annotated[float, _POSITIVE] = 0.05
    normalize_reward: bool = True
    target_scale: Annotated[float, _POSITIVE] = 0.1
    norm_eps: Annotated[float, _POSITIVE] = 1e-12
    action_dim: Annotated[int, Field(ge=1)] = A_DIM


class PoseCuriosity:
    """Online forward/inverse world models over relative poses; curiosity and progress rewards.

    Args:
        config: :class:`POEConfig` (defaults when None).
        seed: seeds the weight init and the replay sampling (module doc, "Determinism").
        device: torch device of the models (the replay stays in host memory).
        threads: torch intra-op threads of the gradient-step worker, int >= 1 or None for
            torch's default (:mod:`~evovla_sb3.rewards.threads`: why 1).
    """

    def __init__(
        self,
        config: POEConfig | None = None,
        seed: int = 0,
        device="cpu",
        threads: int | None = REWARD_THREADS,
    ):
        self.config = config if config is not None else POEConfig()
        if not isinstance(self.config, POEConfig):
            raise InvalidConfigError(f"config={config!r} must be a POEConfig or None")
        cfg = self.config
        self.device = torch.device(device)
        gen = torch.Generator().manual_seed(int(seed))
        a_dim = cfg.action_dim
        self.forward_model = ForwardModel(
            cfg.width, cfg.delta_scale, a_dim=a_dim, generator=gen
        ).to(self.device)
        self.inverse_model = InverseModel(
            cfg.width, cfg.delta_scale, a_dim=a_dim, generator=gen
        ).to(self.device)
        self.optimizer = torch.optim.Adam(
            list(self.forward_model.parameters()) + list(self.inverse_model.parameters()),
            lr=cfg.lr,
            # one fused kernel for all parameters: the per-tensor Python loop of the default
            # implementation was a third of the shaping time at 8 envs (bench/shaping_overhead)
            fused=True,
        )
        self.rng = np.random.default_rng(int(seed))
        n = cfg.replay_size
        self._z = np.zeros((n, Z_DIM), np.float32)
        self._a = np.zeros((n, a_dim), np.float32)
        self._z_next = np.zeros((n, Z_DIM), np.float32)
        self._ptr = 0
        self._size = 0
        # running mean of e^2 over all values seen (for the RMS normalization)
        self._sq_mean, self._sq_count = 0.0, 0
        self.loss_forward_bar: float | None = None
        self.num_updates = 0
        self.num_steps = 0  # step calls so far (the update schedule)
        # the backward pass and Adam step of the last update run here, overlapping the env step
        self._worker = worker("poe-update", threads)
        self._pending: Future | None = None
        self._deferred: torch.Tensor | None = None  # a batch loss whose backward is not started

    # ------------------------------------------------------------------ inputs
    @staticmethod
    def _check(name: str, x, width: int, n: int | None) -> np.ndarray:
        if isinstance(x, torch.Tensor):
            x = x.detach().cpu().numpy()
        a = np.asarray(x, dtype=np.float32)
        if a.ndim != 2 or a.shape[1] != width or (n is not None and a.shape[0] != n):
            raise InvalidPoseError(
                f"{name} has shape {a.shape}; expected ({'n_envs' if n is None else n}, {width})"
                " with the same n_envs for z_t, a_t and z_next"
            )
        if not np.all(np.isfinite(a)):
            raise InvalidPoseError(f"{name} holds NaN or infinite values; all must be finite")
        return a

    # ------------------------------------------------------------------ replay
    def _add(self, z: np.ndarray, a: np.ndarray, z_next: np.ndarray) -> None:
        cap = self.config.replay_size
        if len(z) > cap:  # more envs than capacity: keep the last ones
            z, a, z_next = z[-cap:], a[-cap:], z_next[-cap:]
        idx = (self._ptr + np.arange(len(z))) % cap
        self._z[idx], self._a[idx], self._z_next[idx] = z, a, z_next
        self._ptr = int((self._ptr + len(z)) % cap)
        self._size = int(min(self._size + len(z), cap))

    def _update(self) -> tuple[float, float]:
        """``updates_per_step`` Adam steps; mean (pre-step) forward and inverse batch losses."""
        cfg = self.config
        lf_sum = li_sum = 0.0
        for _ in range(cfg.updates_per_step):  # noqa: B007 - the index is used below
            idx = self.rng.integers(0, self._size, cfg.batch_size)
            z, a, zn = (
                torch.from_numpy(buf[idx]).to(self.device)
                for buf in (self._z, self._a, self._z_next)
            )
            target = (zn - z) / cfg.delta_scale
            loss_f = torch.mean((self.forward_model.delta(z, a) - target) ** 2)
            loss_i = torch.mean((self.inverse_model(z, zn) - a) ** 2)
            loss = cfg.lambda_forward * loss_f + cfg.lambda_inverse * loss_i
            lf_sum += float(loss_f.detach())
            li_sum += float(loss_i.detach())
            self.num_updates += 1
            self._deferred = loss
            if _ + 1 < cfg.updates_per_step:
                self.wait()  # the next batch loss needs these weights
        k = cfg.updates_per_step
        return lf_sum / k, li_sum / k

    def _descend(self, loss: torch.Tensor) -> None:
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()

    def launch(self) -> None:
        """Start the last :meth:`step`'s gradient step in the worker thread (see "Overlap").

        Call it right before the env step it should overlap; :meth:`wait` (and so the next
        :meth:`step`) launches it first when nobody did.
        """
        if self._deferred is not None:
            loss, self._deferred = self._deferred, None
            self._pending = self._worker.submit(self._descend, loss)

    def wait(self) -> None:
        """Finish the gradient step of the last :meth:`step` (see "Overlap")."""
        self.launch()
        if self._pending is not None:
            pending, self._pending = self._pending, None
            pending.result()

    def _update_rms(self, x: np.ndarray) -> float:
        """Fold ``x`` into the running mean of squares; return the running RMS."""
        self._sq_count += x.size
        self._sq_mean += (float(np.mean(x**2)) - self._sq_mean) * x.size / self._sq_count
        return math.sqrt(self._sq_mean)

    # ------------------------------------------------------------------ API
    def step(self, z_t, a_t, z_next) -> dict:
        """Score the transitions, store them and train; see the module doc for every quantity.

        Args:
            z_t, z_next: ``(n_envs, 6)`` relative poses before and after the action.
            a_t: ``(n_envs, 7)`` actions.

        Returns:
            dict with ``r_cur`` and ``r_cur_raw`` (``(n_envs,)`` float64), ``r_base``
            (``(n_envs,)``, one value broadcast), ``loss_forward_bar`` (``L_F_bar(t)``),
            ``loss_forward`` and ``loss_inverse`` (this step's batch losses; NaN when no
            update ran), floats.
        """
        cfg = self.config
        self.wait()
        z = self._check("z_t", z_t, Z_DIM, None)
        n = len(z)
        a = self._check("a_t", a_t, cfg.action_dim, n)
        zn = self._check("z_next", z_next, Z_DIM, n)

        with torch.no_grad():
            z_hat = self.forward_model(
                torch.from_numpy(z).to(self.device), torch.from_numpy(a).to(self.device)
            )
        err = np.sum((z_hat.cpu().numpy().astype(np.float64) - zn) ** 2, axis=1)
        r_raw = cfg.eta / 2.0 * err
        if cfg.normalize_reward:
            rms = self._update_rms(err / 2.0) + cfg.norm_eps
            r_cur = cfg.eta * cfg.target_scale * (err / 2.0) / rms
        else:
            r_cur = r_raw.copy()

        self._add(z, a, zn)
        r_base = 0.0
        loss_f = loss_i = math.nan
        train = cfg.updates_per_step > 0 and self.num_steps % cfg.update_every == 0
        self.num_steps += 1
        if train:
            loss_f, loss_i = self._update()
            prev = self.loss_forward_bar
            if prev is None:
                self.loss_forward_bar = loss_f
            else:
                self.loss_forward_bar = (1 - cfg.loss_ema) * prev + cfg.loss_ema * loss_f
                r_base = max(prev - self.loss_forward_bar, 0.0)
        bar = math.nan if self.loss_forward_bar is None else self.loss_forward_bar
        return {
            "r_cur": r_cur,
            "r_cur_raw": r_raw,
            "r_base": np.full(n, r_base),
            "loss_forward_bar": bar,
            "loss_forward": loss_f,
            "loss_inverse": loss_i,
        }

    def reset(self, mask=None) -> None:
        """Episode reset of the envs in ``mask``: POE keeps no per-env state, so a no-op.

        Accepted for the wrapper's uniform reset protocol; ``mask`` must be None or 1-D bool.
        """
        if mask is not None and np.asarray(mask).ndim != 1:
            raise InvalidPoseError(f"mask has shape {np.asarray(mask).shape}; expected (n_envs,)")

    def state_dict(self) -> dict:
        """Everything needed to continue bit-identically: models, optimizer, replay, RNG, stats.

        Holds only tensors, Python numbers, strings and dicts, so ``torch.save`` and
        ``torch.load(weights_only=True)`` round-trip it.
        """
        self.wait()
        return {
            "config": self.config.to_dict(),
            "forward_model": copy.deepcopy(self.forward_model.state_dict()),
            "inverse_model": copy.deepcopy(self.inverse_model.state_dict()),
            "optimizer": copy.deepcopy(self.optimizer.state_dict()),
            "replay": {
                "z": torch.from_numpy(self._z.copy()),
                "a": torch.from_numpy(self._a.copy()),
                "z_next": torch.from_numpy(self._z_next.copy()),
                "ptr": self._ptr,
                "size": self._size,
            },
            "rng": copy.deepcopy(self.rng.bit_generator.state),
            "reward_rms": {"sq_mean": self._sq_mean, "count": self._sq_count},
            "loss_forward_bar": self.loss_forward_bar,
            "num_updates": self.num_updates,
            "num_steps": self.num_steps,
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict` output; the config must match this instance's."""
        self.wait()
        if state.get("config") != self.config.to_dict():
            raise InvalidConfigError(
                f"checkpoint POE config {state.get('config')} differs from this instance's "
                f"{self.config.to_dict()}: build PoseCuriosity(POEConfig(**state['config']))"
            )
        self.forward_model.load_state_dict(state["forward_model"])
        self.inverse_model.load_state_dict(state["inverse_model"])
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
        rep = state["replay"]
        self._z = rep["z"].cpu().numpy().astype(np.float32, copy=True)
        self._a = rep["a"].cpu().numpy().astype(np.float32, copy=True)
        self._z_next = rep["z_next"].cpu().numpy().astype(np.float32, copy=True)
        self._ptr, self._size = int(rep["ptr"]), int(rep["size"])
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = copy.deepcopy(state["rng"])
        rms = state["reward_rms"]
        self._sq_mean, self._sq_count = float(rms["sq_mean"]), int(rms["count"])
        bar = state["loss_forward_bar"]
        self.loss_forward_bar = None if bar is None else float(bar)
        self.num_updates = int(state["num_updates"])
        self.num_steps = int(state.get("num_steps", 0))
