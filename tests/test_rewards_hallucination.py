"""Hallucination Rate: hand-counted batches, the undefined case, masks and validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evovla_sb3.errors import EvoVLAError, InvalidConfigError
from evovla_sb3.rewards.hallucination import HallucinationMeter, HRResult
from evovla_sb3.rewards.sar import ScoreShapeError

T, F = True, False


def test_hand_counted_batch():
    meter = HallucinationMeter()  # theta = 0.7, strict
    steps = [
        # above: 0.9, 0.8, 0.75 = 3; not completed among them: 0.8 = 1
        ([0.9, 0.8, 0.1, 0.75], [T, F, F, T]),
        # above: 0.71, 0.95 = 2 (0.7 is not > 0.7); hallucinated: 0
        ([0.71, 0.7, 0.95, 0.2], [T, F, T, F]),
        # above: 4; hallucinated: envs 0 and 3 = 2
        ([0.99, 0.99, 0.99, 0.99], [F, T, T, F]),
        # above: 1; hallucinated: 0
        ([0.85, 0.0, 0.0, 0.0], [T, F, F, F]),
    ]
    for u, c in steps:
        meter.update(np.array(u), np.array(c))
    # above = 3 + 2 + 4 + 1 = 10, hallucinated = 1 + 0 + 2 + 0 = 3, HR = 3 / 10
    res = meter.result()
    assert res == HRResult(hr=pytest.approx(0.3), above=10, hallucinated=3, steps=16)


def test_undefined_is_nan_with_zero_count():
    meter = HallucinationMeter()
    assert math.isnan(meter.result().hr) and meter.result().above == 0
    meter.update(np.array([0.7, 0.2, 0.0]), np.array([F, F, F]))
    res = meter.result()
    assert math.isnan(res.hr) and (res.above, res.hallucinated, res.steps) == (0, 0, 3)


def test_accumulates_over_episodes_and_resets():
    meter = HallucinationMeter(theta=0.5)
    meter.update(np.array([0.6, 0.4]), np.array([F, F]))  # above 1, hallucinated 1
    meter.update(np.array([0.6, 0.6]), np.array([T, T]))  # above 2, hallucinated 0
    res = meter.result()
    assert (res.hr, res.above, res.hallucinated, res.steps) == (pytest.approx(1 / 3), 3, 1, 4)
    meter.reset()
    assert meter.result().steps == 0 and math.isnan(meter.result().hr)


def test_mask_and_integer_flags():
    meter = HallucinationMeter()
    # env 1 is masked out (finished episode): only env 0 (above, not completed) counts
    meter.update(np.array([0.9, 0.9]), np.array([0, 0]), mask=np.array([T, F]))
    assert meter.result() == HRResult(hr=1.0, above=1, hallucinated=1, steps=1)


@pytest.mark.parametrize("theta", [1.0, -0.1, math.nan, True, "0.7"])
def test_theta_validation(theta):
    with pytest.raises(InvalidConfigError, match="theta") as info:
        HallucinationMeter(theta=theta)
    assert isinstance(info.value, EvoVLAError) and isinstance(info.value, ValueError)


def test_input_validation():
    meter = HallucinationMeter()
    with pytest.raises(ScoreShapeError, match="u_active"):
        meter.update(np.full((2, 3), 0.5), np.array([T, F]))
    with pytest.raises(ScoreShapeError, match="completed"):
        meter.update(np.array([0.5, 0.9]), np.array([T, F, T]))
    with pytest.raises(ScoreShapeError, match="completed"):
        meter.update(np.array([0.5, 0.9]), np.array([0.3, 1.0]))
    with pytest.raises(ScoreShapeError, match=r"\[0, 1\]"):
        meter.update(np.array([0.5, np.nan]), np.array([T, F]))
    assert meter.result().steps == 0  # rejected updates count nothing
