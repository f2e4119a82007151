"""Statistics of evaluations: binomial intervals, the paired sign test, steps to a target SR.

Shared by the checkpoint evaluation, the training report and the study aggregate (which is why
they live here and not in one of them).
"""

from __future__ import annotations

import math

__all__ = ["SR_TARGET", "paired_sign_test", "sample_efficiency", "sign_test_p", "wilson"]

#: the paper's sample-efficiency threshold: steps until the success rate reaches 50%
SR_TARGET = 0.5


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95% for z = 1.96); (0, 1) when n = 0.

    >>> [round(v, 3) for v in wilson(5, 10)]
    [0.237, 0.763]
    """
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def paired_sign_test(before: list[bool], after: list[bool]) -> dict:
    """Two policies' outcomes on the same episodes (same seeds, same order): episodes gained
    and lost, and the exact two-sided sign test (McNemar's exact test) of "no change".

    Only discordant episodes count: closed-loop outcomes are chaotic per episode, so a paired
    count is what tells a real change from the ~+-7 points two equally good policies differ
    by on 50 seeds.

    >>> paired_sign_test([0, 0, 1, 0], [1, 1, 1, 0])
    {'episodes': 4, 'gained': 2, 'lost': 0, 'p_value': 0.5}
    """
    if len(before) != len(after):
        raise ValueError(f"paired outcomes need equal lengths, got {len(before)} and {len(after)}")
    gained = sum(1 for b, a in zip(before, after, strict=True) if a and not b)
    lost = sum(1 for b, a in zip(before, after, strict=True) if b and not a)
    return {"episodes": len(before), "gained": gained, "lost": lost,
            "p_value": sign_test_p(gained, lost)}  # fmt: skip


def sign_test_p(gained: int, lost: int) -> float:
    """Exact two-sided sign test p value of ``gained`` vs ``lost`` discordant outcomes.

    >>> sign_test_p(7, 1)
    0.0703125
    """
    n, k = gained + lost, min(gained, lost)
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n) if n else 1.0


def sample_efficiency(evals: list[dict], total_steps: int, target: float = SR_TARGET) -> dict:
    """Steps to ``target`` SR: the first periodic evaluation at or above it, else censored.

    >>> sample_efficiency([{"step": 0, "success_rate": 0.2}, {"step": 512, "success_rate": 0.6}],
    ...                   1024)["steps"]
    512
    >>> sample_efficiency([{"step": 0, "success_rate": 0.2}], 1024)["text"]
    'not reached by 1024'
    """
    for e in sorted(evals, key=lambda e: e["step"]):
        if e["success_rate"] >= target:
            return {
                "target_sr": target,
                "reached": True,
                "steps": int(e["step"]),
                "text": f"{int(e['step'])} steps",
            }
    return {
        "target_sr": target,
        "reached": False,
        "steps": None,
        "censored_at": int(total_steps),
        "text": f"not reached by {int(total_steps)}",
    }
