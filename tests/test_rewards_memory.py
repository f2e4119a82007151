"""Long-Horizon Memory: shapes, masks, eviction, reset, write-back, gating, training, state."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from evovla_sb3.errors import EvoVLAError, InvalidConfigError
from evovla_sb3.rewards.memory import LongHorizonMemory, MemoryConfig, MemoryInputError

# one torch thread for this module only (set at import it would hold for the whole session)
pytestmark = pytest.mark.usefixtures("one_torch_thread")

D_IN = 16


def _mem(n=3, seed=0, **kw) -> LongHorizonMemory:
    kw.setdefault("input_dim", D_IN)
    return LongHorizonMemory(n, MemoryConfig(**kw), seed=seed)


def _lat(n, seed):
    return torch.randn(n, D_IN, generator=torch.Generator().manual_seed(seed))


def test_shapes_and_mask_growth():
    mem = _mem(n=3)
    for t in range(8):
        out = mem.step(_lat(3, t), torch.ones(3))
        assert out["context"].shape == (3, 4, 128)
        assert out["mask"].shape == (3, 4) and out["mask"].dtype == torch.bool
        for key in ("gate", "progress_gate", "r_prog"):
            assert out[key].shape == (3,)
        # attention runs before insertion: step t sees t stored items
        assert out["mask"].sum(dim=1).tolist() == [min(t, 4)] * 3
        assert torch.all(out["context"][~out["mask"]] == 0)
        assert torch.all((out["gate"] >= 0) & (out["gate"] <= 1))
    assert int(mem.valid.sum(dim=1)[0]) == 8


def test_topk_weights_sum_to_one_and_writeback_only_selected():
    mem = _mem(n=2, length=8, top_k=2)
    for t in range(5):
        mem.step(_lat(2, t), torch.zeros(2))
    before = mem.items.clone()
    valid_before = mem.valid.clone()
    out = mem.step(_lat(2, 99), torch.zeros(2))
    assert torch.allclose(out["weights"].sum(dim=1), torch.ones(2))
    for e in range(2):
        sel = set(out["indices"][e].tolist())
        for i in range(8):
            if not valid_before[e, i]:
                continue
            changed = not torch.equal(before[e, i], mem.items[e, i])
            assert changed == (i in sel), (e, i)
        # the new latent went to an empty slot
        assert not valid_before[e, int(out["slot"][e])]


def test_eviction_removes_redundant_item_not_averaging():
    mem = _mem(n=1, length=4, top_k=1, write_rate=0.0)
    g = torch.Generator().manual_seed(3)
    items = torch.randn(4, 128, generator=g)
    items[2] = items[1]  # duplicate: redundancy 1 for slots 1 and 2
    with torch.no_grad():
        mem.items[0] = items
        mem.valid[0] = True
        mem.timestamps[0] = torch.tensor([0, 0, 0, 0])
        mem.t[0] = 4
    util = mem.utility()[0]
    assert int(util.argmin()) in (1, 2)
    out = mem.step(_lat(1, 5), torch.zeros(1))
    slot = int(out["slot"][0])
    assert slot in (1, 2)  # a duplicate goes first (the selected one gains usage first)
    assert torch.equal(mem.items[0, 3 - slot], items[1])  # its twin stays
    assert int(mem.valid.sum()) == 4
    kept = [i for i in range(4) if i != slot]
    assert torch.equal(mem.items[0, kept], items[kept])  # the others untouched (write_rate 0)
    new = mem.items[0, slot]
    assert not torch.allclose(new, (items[1] + new) / 2)
    assert torch.allclose(new.norm(), torch.tensor(128.0).sqrt(), atol=1e-3)  # LN(P latent)


def test_reset_one_env_leaves_others():
    mem = _mem(n=3)
    for t in range(5):
        mem.step(_lat(3, t), torch.ones(3))
    snap = {k: v.clone() for k, v in mem.state_dict()["module"].items()}
    mem.reset(torch.tensor([False, True, False]))
    assert not mem.valid[1].any() and int(mem.t[1]) == 0
    assert torch.all(mem.gru_state[1] == 0) and torch.all(mem.items[1] == 0)
    for name in ("items", "valid", "timestamps", "uses", "t", "gru_state"):
        assert torch.equal(getattr(mem, name)[[0, 2]], snap[name][[0, 2]]), name
    out = mem.step(_lat(3, 9), torch.ones(3))
    assert out["mask"].sum(dim=1).tolist() == [4, 0, 4]
    with pytest.raises(MemoryInputError):
        mem.reset(torch.tensor([1, 0, 1]))


def test_r_prog_is_progress_gate_times_r_base_without_gradient():
    mem = _mem(n=4)
    r_base = torch.tensor([0.5, -1.0, 0.0, 2.0], requires_grad=True)
    for t in range(3):
        out = mem.step(_lat(4, t), r_base)
    assert torch.equal(out["r_prog"], out["progress_gate"] * r_base.detach())
    for key in ("r_prog", "progress_gate", "gate", "context"):
        assert not out[key].requires_grad, key
    assert r_base.grad is None


def _episode(n, kinds, gen, steps=16):
    """Latents and next-step r_stage for kinds 0 steady, 1 oscillating +-, 2 oscillating 0."""
    x0 = torch.randn(n, D_IN, generator=gen)
    direction = F.normalize(torch.randn(n, D_IN, generator=gen), dim=1)
    other = x0 + 3.0 * F.normalize(torch.randn(n, D_IN, generator=gen), dim=1)
    steady = (kinds == 0).unsqueeze(1)
    out = []
    for t in range(steps):
        pos = torch.where(steady, x0 + 0.3 * t * direction, x0 if t % 2 == 0 else other)
        lat = pos + 0.02 * torch.randn(n, D_IN, generator=gen)
        sign = 1.0 if t % 2 == 0 else -1.0
        r = torch.where(kinds == 0, 0.03, torch.where(kinds == 1, 0.03 * sign, 0.0))
        out.append((lat, r))
    return out


def test_gate_learns_lower_on_oscillation_than_on_steady_progress():
    n = 32
    # constructed next-step signals of 0.03 (steady) or alternating: progress above 0.001
    mem = _mem(n=n, lr=3e-3, bptt_steps=4, progress_epsilon=1e-3)
    gen = torch.Generator().manual_seed(1)
    for _ in range(40):  # 640 steps, mixed batches
        mem.reset()
        for lat, r in _episode(n, torch.randint(0, 3, (n,), generator=gen), gen):
            mem.step(lat, torch.ones(n))
            mem.learn(r)
    kinds = torch.tensor([0] * 16 + [1] * 8 + [2] * 8)
    mem.reset()
    gates = []
    for lat, _ in _episode(n, kinds, torch.Generator().manual_seed(123)):
        gates.append(mem.step(lat, torch.ones(n))["progress_gate"])
    p = torch.stack(gates)[4:]  # after a short warm-up of history
    steady, osc, fail = p[:, :16].mean(), p[:, 16:24].mean(), p[:, 24:].mean()
    print(f"progress gate: steady {steady:.3f} oscillating {osc:.3f} failing {fail:.3f}")
    assert steady > 0.8
    assert osc < 0.45 and fail < 0.45
    assert steady - max(osc, fail) > 0.4


def test_learn_without_pending_step_is_nan():
    mem = _mem(n=2)
    assert mem.learn(torch.ones(2)) != mem.learn(torch.ones(2))  # NaN
    mem.step(_lat(2, 0), torch.ones(2))
    mem.reset()
    assert torch.isnan(torch.tensor(mem.learn(torch.ones(2))))


def test_state_dict_round_trip_reproduces_next_step():
    a = _mem(n=3, seed=5, bptt_steps=2)
    for t in range(8):  # checkpoint at a BPTT window boundary (see state_dict)
        a.step(_lat(3, t), torch.ones(3))
        a.learn(torch.tensor([0.1, -0.1, 0.0]))
    state = a.state_dict()
    b = _mem(n=3, seed=77, bptt_steps=2)
    b.load_state_dict(state)
    for t in range(3):
        oa, ob = a.step(_lat(3, 50 + t), torch.ones(3)), b.step(_lat(3, 50 + t), torch.ones(3))
        for key in oa:
            assert torch.equal(oa[key], ob[key]), key
        a.learn(torch.ones(3))
        b.learn(torch.ones(3))
    with pytest.raises(InvalidConfigError):
        _mem(n=3, length=8).load_state_dict(state)


def test_same_seed_same_weights():
    a, b = _mem(seed=3), _mem(seed=3)
    for (k, va), vb in zip(
        a.state_dict()["module"].items(), b.state_dict()["module"].values(), strict=True
    ):
        assert torch.equal(va, vb), k
    assert not torch.equal(a.proj.weight, _mem(seed=4).proj.weight)


@pytest.mark.parametrize(
    "kw",
    [
        {"length": 0},
        {"dim": 1},
        {"top_k": 0},
        {"top_k": 17},
        {"input_dim": 0},
        {"lr": 0.0},
        {"lr": float("nan")},
        {"gru_hidden": 0},
        {"write_rate": 1.5},
        {"w_usage": -1.0},
        {"w_recency": float("inf")},
        {"w_redundancy": True},
        {"bptt_steps": 0},
        {"length": 2.0},
    ],
)
def test_config_validation(kw):
    with pytest.raises(InvalidConfigError) as err:
        MemoryConfig(**kw)
    assert isinstance(err.value, EvoVLAError) and isinstance(err.value, ValueError)


def test_input_validation():
    mem = _mem(n=2)
    with pytest.raises(MemoryInputError):
        mem.step(torch.zeros(3, D_IN), torch.zeros(2))
    with pytest.raises(MemoryInputError):
        mem.step(torch.full((2, D_IN), float("nan")), torch.zeros(2))
    with pytest.raises(InvalidConfigError):
        LongHorizonMemory(0, MemoryConfig(input_dim=D_IN))


def test_items_stay_bounded_over_long_repeated_selection():
    # a long episode of near-identical latents selects the same items again and again; with
    # write-back of LN(x~) the store keeps the scale of LayerNorm-ed latents (|m| ~ sqrt(d))
    mem = _mem(n=1, length=8, top_k=4)
    with torch.no_grad():
        mem.w_v.weight.mul_(20.0)  # a large value gain: the raw write-back would blow up
    lat = _lat(1, 0)
    for _ in range(600):
        out = mem.step(lat + 0.01 * torch.randn_like(lat), torch.zeros(1))
    assert torch.isfinite(mem.items).all() and torch.isfinite(out["progress_gate"]).all()
    assert float(mem.items.norm(dim=-1).max()) <= 1.01 * mem.config.dim**0.5
