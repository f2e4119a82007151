"""SAR math: contrastive stage scores, EMA, r_stage, stage gating, resets and checkpoints.

Expected values are computed by hand in the comments, not by re-running the implementation.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from evovla_sb3.errors import EvoVLAError, InvalidConfigError
from evovla_sb3.rewards.sar import (
    SARConfig,
    ScoreShapeError,
    StageCountMismatchError,
    StageTracker,
    stage_scores,
)

# ----------------------------------------------------------------------------- stage_scores


def test_stage_score_tau_divides():
    # margin = s+ - max(s-, s_h) = 0.30 - max(0.20, 0.25) = 0.05; 0.05 / tau(0.05) = 1
    # sigmoid(1) = 1 / (1 + e^-1) = 1 / 1.367879 = 0.731059
    u = stage_scores(np.array([[[0.30, 0.20, 0.25]]]), tau=0.05)
    assert u.shape == (1, 1) and u.dtype == np.float64
    assert u[0, 0] == pytest.approx(0.7310585786, abs=1e-9)
    # The official bug (tau multiplies) would give sigmoid(0.0025) = 0.500625.
    assert abs(u[0, 0] - 0.500625) > 0.2


def test_stage_score_batched_and_hard_negative_ablation():
    sim = np.array(
        [
            [[0.30, 0.20, 0.25], [0.30, 0.28, 0.10]],
            [[0.20, 0.30, 0.10], [0.50, 0.50, 0.50]],
        ]
    )
    u = stage_scores(sim)
    # env 0 stage 1: margin 0.30 - 0.28 = 0.02 -> 0.4 -> sigmoid(0.4) = 0.598688
    # env 1 stage 0: margin 0.20 - 0.30 = -0.10 -> -2 -> sigmoid(-2) = 0.119203
    # env 1 stage 1: margin 0 -> 0.5
    expected = np.array([[0.7310585786, 0.5986876601], [0.1192029220, 0.5]])
    np.testing.assert_allclose(u, expected, atol=1e-9)
    # Ablation: only s- competes. env 0 stage 0: 0.30 - 0.20 = 0.10 -> 2 -> 0.880797
    u_ab = stage_scores(sim, use_hard_negatives=False)
    assert u_ab[0, 0] == pytest.approx(0.8807970780, abs=1e-9)
    # where s- >= s_h the ablation changes nothing
    assert u_ab[0, 1] == pytest.approx(u[0, 1])
    assert u_ab[1, 0] == pytest.approx(u[1, 0])
    # SARConfig.scores forwards tau and the ablation switch: tau 0.1 -> sigmoid(0.5) = 0.622459
    cfg = SARConfig(tau=0.1, use_hard_negatives=True)
    assert cfg.scores(sim)[0, 0] == pytest.approx(0.6224593312, abs=1e-9)


def test_stage_score_extreme_margins_are_stable():
    # margin +-2 / 0.05 = +-40: no overflow warnings, values in [0, 1]
    u = stage_scores(np.array([[[1.0, -1.0, -1.0], [-1.0, 1.0, 1.0]]]))
    assert u[0, 0] == pytest.approx(1.0) and u[0, 1] == pytest.approx(0.0, abs=1e-15)
    assert np.all((u >= 0) & (u <= 1))


@pytest.mark.parametrize("shape", [(2, 3), (2, 3, 2), (1, 2, 3, 3)])
def test_stage_score_shape_errors(shape):
    with pytest.raises(ScoreShapeError, match=r"\(n_envs, num_stages, 3\)"):
        stage_scores(np.zeros(shape))


def test_stage_score_non_finite_and_tau_errors():
    with pytest.raises(ScoreShapeError, match="NaN"):
        stage_scores(np.array([[[np.nan, 0.0, 0.0]]]))
    for tau in (0.0, -0.05, math.nan, math.inf, True, "0.05"):
        with pytest.raises(InvalidConfigError, match="tau") as info:
            stage_scores(np.zeros((1, 1, 3)), tau=tau)
        assert isinstance(info.value, EvoVLAError) and isinstance(info.value, ValueError)


# ----------------------------------------------------------------------------- SARConfig


def test_config_defaults_match_paper():
    cfg = SARConfig()
    assert (cfg.tau, cfg.alpha, cfg.window, cfg.gate_threshold, cfg.theta) == (
        0.05,
        0.05,
        8,
        0.15,
        0.7,
    )
    assert cfg.smoothing is True and cfg.use_hard_negatives is True


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"tau": 0.0}, "tau"),
        ({"alpha": 0.0}, "alpha"),
        ({"alpha": 1.5}, "alpha"),
        ({"alpha": "0.05"}, "alpha"),
        ({"window": 0}, "window"),
        ({"window": 2.5}, "window"),
        ({"window": True}, "window"),
        ({"gate_threshold": 1.0}, "gate_threshold"),
        ({"gate_threshold": -0.1}, "gate_threshold"),
        ({"theta": 1.0}, "theta"),
        ({"theta": math.nan}, "theta"),
        ({"smoothing": "no"}, "smoothing"),
        ({"use_hard_negatives": 1}, "use_hard_negatives"),
        ({"lookahead": -1}, "lookahead"),
        ({"lookahead": 1.5}, "lookahead"),
    ],
)
def test_config_validation(kwargs, field):
    with pytest.raises(InvalidConfigError, match=field):
        SARConfig(**kwargs)


# ----------------------------------------------------------------------------- EMA, r_stage


def test_ema_and_r_stage_by_hand():
    tracker = StageTracker(1, 2, SARConfig(alpha=0.5))
    seq = [[0.8, 0.4], [0.6, 0.0], [1.0, 0.2]]
    # u_bar = 0.5 * u_bar + 0.5 * u, from 0:
    # t1: [0.4, 0.2]      r_stage = 0.4 - 0.0 = 0.4
    # t2: [0.5, 0.1]      r_stage = 0.5 - 0.4 = 0.1
    # t3: [0.75, 0.15]    r_stage = 0.75 - 0.5 = 0.25
    exp_ubar = [[0.4, 0.2], [0.5, 0.1], [0.75, 0.15]]
    exp_r = [0.4, 0.1, 0.25]
    for u, ub, r in zip(seq, exp_ubar, exp_r, strict=True):
        out = tracker.step(np.array([u]))
        np.testing.assert_allclose(tracker.u_bar[0], ub, atol=1e-12)
        assert out["r_stage"][0] == pytest.approx(r, abs=1e-12)
        assert out["u_kappa"][0] == u[0]
        assert out["kappa"][0] == 0 and not out["advanced"][0]  # window (8) not yet full
    # window sum over the 3 steps = u_bar(3) - u_bar(0) = 0.75 = 0.4 + 0.1 + 0.25
    assert tracker.window_sum()[0] == pytest.approx(0.75)


def test_no_smoothing_ablation():
    tracker = StageTracker(1, 1, SARConfig(smoothing=False))
    # u_bar = u: r_stage = 0.8 - 0, 0.6 - 0.8, 1.0 - 0.6
    rs = [tracker.step(np.array([[u]]))["r_stage"][0] for u in (0.8, 0.6, 1.0)]
    np.testing.assert_allclose(rs, [0.8, -0.2, 0.4], atol=1e-12)


# ----------------------------------------------------------------------------- gating


def _run(tracker: StageTracker, rows) -> list[dict]:
    return [tracker.step(np.asarray(r, dtype=np.float64)) for r in rows]


def test_gate_fires_exactly_when_window_sum_crosses_threshold():
    # Stage 0 scored 0 for 20 steps (u_bar stays exactly 0), then jumps to 0.8.
    # j steps after the jump: u_bar(j) = 0.8 * (1 - 0.95^j), window sum = u_bar(j) - 0.
    # j=4: 0.8 * (1 - 0.814506) = 0.148395 <= 0.15 -> no
    # j=5: 0.8 * (1 - 0.773781) = 0.180975 >  0.15 and u = 0.8 > 0.7 -> advance
    tracker = StageTracker(1, 3)
    outs = _run(tracker, [[[0.0, 0.0, 0.0]]] * 20 + [[[0.8, 0.0, 0.0]]] * 5)
    assert not any(o["advanced"][0] for o in outs[:24])
    assert outs[24]["advanced"][0] and outs[24]["kappa"][0] == 1
    assert outs[24]["kappa_scored"][0] == 0  # r_stage at the advance step is stage 0's
    assert outs[24]["r_stage"][0] == pytest.approx(0.8 * 0.05 * 0.95**4, abs=1e-12)
    # right before: window sum 0.148395
    assert outs[23]["kappa"][0] == 0


def test_gate_needs_high_raw_score():
    # Same jump, to 0.5: window sum at j=8 is 0.5 * (1 - 0.663420) = 0.168 > 0.15, but
    # u = 0.5 <= theta = 0.7, so the stage never passes.
    tracker = StageTracker(1, 2)
    outs = _run(tracker, [[[0.0, 0.0]]] * 20 + [[[0.5, 0.0]]] * 100)
    assert not any(o["advanced"][0] for o in outs)
    # theta is strict: alpha = 1 (u_bar = u), window 2, threshold 0.15:
    # t2: sum 0.6 - 0 but u 0.6; t3: sum 0.7 - 0.5 = 0.2 but u = 0.7 not > 0.7;
    # t4: sum 0.8 - 0.6 = 0.2 and u = 0.8 -> advance at t4
    tracker = StageTracker(1, 2, SARConfig(alpha=1.0, window=2))
    outs = _run(tracker, [[[0.5, 0.0]], [[0.6, 0.0]], [[0.7, 0.0]], [[0.8, 0.0]]])
    assert [bool(o["advanced"][0]) for o in outs] == [False, False, False, True]


def test_constant_high_score_passes_warmup_stages_then_stalls():
    # u = 0.9 for every stage from t=1: u_bar(t) = 0.9 * (1 - 0.95^t) for all stages, so the
    # window sum of any stage at t >= 8 is 0.9 * 0.95^(t-8) * (1 - 0.95^8) = 0.302922 * 0.95^(t-8)
    # > 0.15 while 0.95^(t-8) > 0.49518, i.e. t - 8 <= 13: one stage per step for t = 8..21,
    # then never again (the full-window rule keeps t < 8 out: at t=4 the sum 0.167 would pass).
    tracker = StageTracker(1, 20, SARConfig(lookahead=0))
    outs = _run(tracker, [[[0.9] * 20]] * 300)
    fired = [t + 1 for t, o in enumerate(outs) if o["advanced"][0]]
    assert fired == list(range(8, 22))
    assert tracker.kappa[0] == 14
    # with the default lookahead 1 the next stage fires too: two stages per step, 20 by t = 17
    tracker = StageTracker(1, 20)
    outs = _run(tracker, [[[0.9] * 20]] * 300)
    assert [t + 1 for t, o in enumerate(outs) if o["advanced"][0]] == list(range(8, 18))
    assert tracker.kappa[0] == 19 and tracker.finished[0]


def test_lookahead_passes_a_stage_the_scorer_missed():
    # alpha = 1, window 2. Stage 0 rises to 0.6 at t=2 (window sum 0.6 > 0.15) but never clears
    # theta = 0.7, so the strict gate (lookahead 0) waits on it for good. Stage 1 scores 0.9 from
    # t=3: its own window sum u_1(3) - u_1(1) = 0.9 > 0.15 and u_1 > theta, and the stage it
    # skips has risen, so with lookahead 1 the tracker passes stages 0 and 1 (kappa 0 -> 2).
    rows = [[[0.0, 0.0, 0.0]], [[0.6, 0.0, 0.0]]] + [[[0.6, 0.9, 0.0]]] * 3
    strict = StageTracker(1, 3, SARConfig(alpha=1.0, window=2, lookahead=0))
    assert not any(o["advanced"][0] for o in _run(strict, rows)) and strict.kappa[0] == 0
    tracker = StageTracker(1, 3, SARConfig(alpha=1.0, window=2))
    outs = _run(tracker, rows)
    assert [bool(o["advanced"][0]) for o in outs] == [False, False, True, False, False]
    assert outs[2]["kappa_scored"][0] == 0 and tracker.kappa[0] == 2
    # r_stage stays that of the stage active when scored (stage 0 at t=3: 0.6 - 0.6)
    assert outs[2]["r_stage"][0] == pytest.approx(0.0)
    # a stage whose score never rose is not skipped: random motion spiking the next stage's
    # score does not pass it
    flat = StageTracker(1, 3, SARConfig(alpha=1.0, window=2))
    spikes = [[[0.1, 0.0, 0.0]]] * 2 + [[[0.1, 0.9, 0.0]]] * 3
    assert not any(o["advanced"][0] for o in _run(flat, spikes))
    # two stages ahead is out of reach of lookahead 1
    far = StageTracker(1, 3, SARConfig(alpha=1.0, window=2))
    assert not any(o["advanced"][0] for o in _run(far, rows[:2] + [[[0.6, 0.0, 0.9]]] * 3))


def test_constant_low_and_settled_oscillating_scores_never_advance():
    tracker = StageTracker(2, 3)
    # env 0: constant 0.3 (window sums 0.3 * 0.336580 = 0.101 at most, and u < theta)
    # env 1: 0.5 for 200 steps (EMA settles at 0.5 - 0.5 * 0.95^200 ~ 0.49998, u < theta),
    #        then 0.95 / 0.05 alternating: over 8 (even) steps the EMA returns to about where it
    #        was (|window sum| < 0.05) although u = 0.95 > theta every other step.
    rows = []
    for t in range(400):
        high = 0.5 if t < 200 else (0.95 if t % 2 == 0 else 0.05)
        rows.append([[0.3] * 3, [high] * 3])
    outs = _run(tracker, rows)
    assert not any(o["advanced"].any() for o in outs)
    assert tracker.kappa.tolist() == [0, 0]
    assert np.all(np.abs([o["r_stage"][1] for o in outs[200:]]) < 0.05)


def test_expert_like_staircase_advances_through_every_stage():
    # Stage k's score rises from 0.05 to 0.95 at t = 30k + 11 and stays high (completed).
    # Its u_bar is 0.05 * ... ~ settled at 0.05 before; after the jump of 0.9:
    # j=3: 0.9 * (1 - 0.857375) = 0.128 (+ the 0.05 plateau cancels in the difference) -> no
    # j=4: 0.9 * (1 - 0.814506) = 0.166946 > 0.15 -> advance at t = 30k + 14.
    # (The plateau is not exactly settled for the first stages; the margins are > 0.01.)
    K = 4
    tracker = StageTracker(1, K)
    fired = []
    for t in range(1, 30 * K + 20):
        u = np.array([[0.95 if t >= 30 * k + 11 else 0.05 for k in range(K)]])
        if tracker.step(u)["advanced"][0]:
            fired.append(t)
    # the last stage (3) stays active; its completion is reported once, as `finished`
    assert fired == [14, 44, 74, 104]
    assert tracker.kappa[0] == K - 1 and tracker.finished[0]
    assert not tracker.step(np.full((1, K), 0.95))["advanced"][0]  # only once
    tracker.reset()
    assert not tracker.finished[0]


def test_a_stage_completed_while_waiting_passes_right_after_its_predecessor():
    # alpha = 1 (u_bar = u), window 2. Stage 0 scores 0.9 from t=1, stage 1 from t=2.
    # t=2: stage 0's sum u(2) - u(0) = 0.9 > 0.15, u = 0.9 -> advance (full window at t=2).
    # t=3: stage 1's own history: u_1(3) - u_1(1) = 0.9 - 0 -> advance at once (catch-up), where
    # a window restarted at the advance would have seen no rise and stalled.
    tracker = StageTracker(1, 3, SARConfig(alpha=1.0, window=2, lookahead=0))
    outs = _run(tracker, [[[0.9, 0.0, 0.0]], [[0.9, 0.9, 0.0]], [[0.9, 0.9, 0.0]]])
    assert [bool(o["advanced"][0]) for o in outs] == [False, True, True]
    assert outs[2]["kappa_scored"][0] == 1 and tracker.kappa[0] == 2
    # window 3, stage 1 high from t=3: stage 0 passes at t=3; min_dwell = 1 passes stage 1 at
    # t=4 (u_1(4) - u_1(1) = 0.9), min_dwell = 2 one step later (t=5: u_1(5) - u_1(2) = 0.9)
    rows = [[[0.9, 0.0, 0.0]]] * 2 + [[[0.9, 0.9, 0.0]]] * 3
    for dwell, expected in (
        (1, [False, False, True, True, False]),
        (2, [False, False, True, False, True]),
    ):
        tracker = StageTracker(1, 3, SARConfig(alpha=1.0, window=3, min_dwell=dwell, lookahead=0))
        assert [bool(o["advanced"][0]) for o in _run(tracker, rows)] == expected


def test_a_level_score_without_a_rise_does_not_pass():
    # alpha = 1, window 2: stage 1 at 0.9 from the start never rises inside a window once the
    # window is full, so after stage 0 passes at t=2 it stays (sum 0.9 - 0.9 = 0).
    tracker = StageTracker(1, 3, SARConfig(alpha=1.0, window=2))
    outs = _run(tracker, [[[0.9, 0.9, 0.0]]] * 4)
    assert [bool(o["advanced"][0]) for o in outs] == [False, True, False, False]
    assert tracker.window_sum()[0] == pytest.approx(0.0)


def test_single_stage_finishes_once_and_kappa_stays():
    # the warm-up passes a constant 0.99 at step 8 (window sum 0.99 * (1 - 0.95**8) = 0.336)
    tracker = StageTracker(1, 1)
    outs = _run(tracker, [[[0.99]]] * 50)
    fired = [t for t, o in enumerate(outs, start=1) if o["advanced"][0]]
    assert fired == [8] and tracker.kappa[0] == 0 and tracker.finished[0]


# ----------------------------------------------------------------------------- reset, errors


def test_reset_one_env_leaves_others_untouched():
    rng = np.random.default_rng(0)
    a, b = StageTracker(3, 4), StageTracker(3, 4)
    seq = rng.uniform(0.6, 1.0, size=(30, 3, 4))
    for u in seq[:20]:
        a.step(u)
        b.step(u)
    before = a.state_dict()
    a.reset(np.array([False, True, False]))
    assert a.kappa[1] == 0 and np.all(a.u_bar[1] == 0) and a.count[1] == 0
    for name, arr in a.state_dict().items():
        np.testing.assert_array_equal(arr[[0, 2]], before[name][[0, 2]])
    for u in seq[20:]:
        oa, ob = a.step(u), b.step(u)
        for key in ("r_stage", "kappa", "advanced"):
            np.testing.assert_array_equal(oa[key][[0, 2]], ob[key][[0, 2]])
    a.reset()
    assert a.kappa.tolist() == [0, 0, 0] and not a.u_bar.any()


def test_reset_mask_validation():
    tracker = StageTracker(2, 2)
    with pytest.raises(ScoreShapeError, match="mask"):
        tracker.reset(np.array([1, 0]))
    with pytest.raises(ScoreShapeError, match="mask"):
        tracker.reset(np.array([True, False, True]))


def test_step_shape_errors():
    tracker = StageTracker(2, 3)
    with pytest.raises(StageCountMismatchError, match=r"4 stages.*built for 3") as info:
        tracker.step(np.full((2, 4), 0.5))
    assert "dictionary" in str(info.value)
    assert isinstance(info.value, EvoVLAError) and isinstance(info.value, ValueError)
    with pytest.raises(ScoreShapeError, match="n_envs=2"):
        tracker.step(np.full((3, 3), 0.5))
    with pytest.raises(ScoreShapeError, match="shape"):
        tracker.step(np.full(3, 0.5))
    with pytest.raises(ScoreShapeError, match=r"\[0, 1\]"):
        tracker.step(np.full((2, 3), 1.5))
    with pytest.raises(ScoreShapeError, match=r"\[0, 1\]"):
        tracker.step(np.array([[0.5, np.nan, 0.5], [0.5, 0.5, 0.5]]))
    for n, k in ((0, 3), (2, 0), (2.0, 3)):
        with pytest.raises(InvalidConfigError):
            StageTracker(n, k)


# ----------------------------------------------------------------------------- checkpoints


def test_state_dict_round_trip():
    rng = np.random.default_rng(1)
    cfg = SARConfig(alpha=0.2, window=4)
    a = StageTracker(2, 5, cfg)
    seq = np.concatenate(
        [np.linspace(0.0, 1.0, 25)[:, None, None] * np.ones((1, 2, 5)), rng.random((25, 2, 5))]
    )
    for u in seq[:25]:
        a.step(u)
    state = a.state_dict()
    assert all(isinstance(v, np.ndarray) for v in state.values())
    b = StageTracker(2, 5, SARConfig(alpha=0.2, window=4))
    b.load_state_dict(state)
    state["u_bar"][:] = -1.0  # the tracker keeps copies
    assert not np.any(b.u_bar == -1.0)
    for u in seq[25:]:
        oa, ob = a.step(u), b.step(u)
        for key in oa:
            np.testing.assert_array_equal(oa[key], ob[key])
    with pytest.raises(StageCountMismatchError, match="5 stages"):
        StageTracker(2, 3, cfg).load_state_dict(a.state_dict())
    with pytest.raises(ScoreShapeError, match="hist"):
        StageTracker(2, 5, SARConfig(window=8)).load_state_dict(a.state_dict())
    with pytest.raises(ScoreShapeError, match="lacks"):
        b.load_state_dict({"kappa": np.zeros(2, dtype=np.int64)})
