"""Stage recall: how many ground-truth stages a discovered segmentation finds (DESIGN.md 4).

Per demonstration, ground-truth stage segments are matched one-to-one to discovered segments by
the Hungarian assignment on temporal IoU; a pair counts when its IoU is at least 0.5. Counts are
pooled over demonstrations: recall = matched / ground-truth segments, precision = matched /
discovered segments, both fractions in [0, 1]. The same matching gives the map from discovered
to ground-truth stages (the ground-truth stage each discovered one is matched to most often),
which evaluation reuses wherever a discovered stage must be compared with a ground-truth one.

A discovered stage that no ground-truth segment matches (a merged stage spanning several short
ground-truth stages overlaps each by less than the threshold) is mapped by its *end* instead: to
the ground-truth stage whose last step is nearest its own (within ``END_TOLERANCE`` steps), by
vote over demonstrations. Completing it means completing the last ground-truth stage it covers,
so this is the stage a completion check must read. ``end_mapped`` lists those stages.

This module is evaluation code: it is the one place besides evaluation that reads ground truth.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

IOU_THRESHOLD = 0.5
END_TOLERANCE = 8  # steps between a discovered and a ground-truth stage end for an end match

Segment = tuple[int, int]  # inclusive (first step, last step)


def segments_from_ends(ends: list[int]) -> list[Segment]:
    """Inclusive segments of consecutive stages from their last steps."""
    out, previous = [], -1
    for end in ends:
        out.append((previous + 1, int(end)))
        previous = int(end)
    return out


def temporal_iou(a: Segment, b: Segment) -> float:
    """Intersection over union of two inclusive step intervals."""
    inter = max(0, min(a[1], b[1]) - max(a[0], b[0]) + 1)
    union = (a[1] - a[0] + 1) + (b[1] - b[0] + 1) - inter
    return inter / union if union > 0 else 0.0


def match_segments(
    gt: list[Segment], discovered: list[Segment], threshold: float = IOU_THRESHOLD
) -> list[tuple[int, int, float]]:
    """One-to-one (gt index, discovered index, IoU) pairs with IoU >= ``threshold``."""
    if not gt or not discovered:
        return []
    iou = np.array([[temporal_iou(g, d) for d in discovered] for g in gt])
    rows, cols = linear_sum_assignment(-iou)
    return [
        (int(r), int(c), float(iou[r, c]))
        for r, c in zip(rows, cols, strict=True)
        if iou[r, c] >= threshold
    ]


@dataclass
class RecallResult:
    """Pooled recall and precision, with the discovered -> ground-truth stage map."""

    recall: float
    precision: float
    matched: int
    gt_segments: int
    discovered_segments: int
    num_gt_stages: int
    num_discovered_stages: int
    stage_map: dict[int, int] = field(default_factory=dict)
    end_mapped: list[int] = field(default_factory=list)
    unmatched_gt: dict[str, int] = field(default_factory=dict)
    demos: int = 0

    def to_json(self) -> dict:
        return {
            "recall": self.recall,
            "precision": self.precision,
            "matched": self.matched,
            "gt_segments": self.gt_segments,
            "discovered_segments": self.discovered_segments,
            "num_gt_stages": self.num_gt_stages,
            "num_discovered_stages": self.num_discovered_stages,
            "demos": self.demos,
            "stage_map": {str(k): v for k, v in sorted(self.stage_map.items())},
            "end_mapped": list(self.end_mapped),
            "unmatched_gt": self.unmatched_gt,
        }


def nearest_end(gt_ends: list[int | None], end: int, tolerance: int = END_TOLERANCE) -> int | None:
    """Index of the ground-truth stage whose last step is nearest ``end`` (the earlier one on a
    tie), or None when none lies within ``tolerance`` steps."""
    best = None
    for g, e in enumerate(gt_ends):
        if e is not None and abs(e - end) <= tolerance:
            if best is None or abs(e - end) < abs(gt_ends[best] - end):
                best = g
    return best


def stage_recall(
    gt_ends: list[list[int | None]],
    discovered_ends: list[list[int] | None],
    gt_names: list[str],
    num_discovered_stages: int,
    threshold: float = IOU_THRESHOLD,
) -> RecallResult:
    """Recall/precision of discovered segmentations against ground truth, pooled over demos.

    Args:
        gt_ends: per demo, the last step of each ground-truth stage (None: never completed;
            such stages have no segment).
        discovered_ends: per demo, the last step of each discovered stage; None when the
            discovery could not segment that demo (all its ground-truth segments count as
            missed).
        gt_names: ground-truth stage names (for the report of unmatched stages).
        num_discovered_stages: K of the dictionary.
        threshold: IoU a matched pair needs.
    """
    matched = n_gt = n_disc = 0
    votes: dict[int, Counter] = {}
    end_votes: dict[int, Counter] = {}
    unmatched: Counter = Counter()
    for gt, disc in zip(gt_ends, discovered_ends, strict=True):
        done = [(k, e) for k, e in enumerate(gt) if e is not None]
        gt_segs = segments_from_ends([e for _, e in done])
        disc_segs = segments_from_ends(disc) if disc is not None else []
        pairs = match_segments(gt_segs, disc_segs, threshold)
        matched += len(pairs)
        n_gt += len(gt_segs)
        n_disc += len(disc_segs)
        hit = {g for g, _, _ in pairs}
        for g, d, _ in pairs:
            votes.setdefault(d, Counter())[done[g][0]] += 1
        for d, end in enumerate(disc or []):
            g = nearest_end(gt, int(end))
            if g is not None:
                end_votes.setdefault(d, Counter())[g] += 1
        for g, (k, _) in enumerate(done):
            if g not in hit:
                unmatched[gt_names[k]] += 1
    return RecallResult(
        recall=matched / n_gt if n_gt else 0.0,
        precision=matched / n_disc if n_disc else 0.0,
        matched=matched,
        gt_segments=n_gt,
        discovered_segments=n_disc,
        num_gt_stages=len(gt_names),
        num_discovered_stages=num_discovered_stages,
        stage_map={d: c.most_common(1)[0][0] for d, c in sorted(votes.items())}
        | {d: c.most_common(1)[0][0] for d, c in end_votes.items() if d not in votes},
        end_mapped=sorted(d for d in end_votes if d not in votes),
        unmatched_gt=dict(unmatched.most_common()),
        demos=len(gt_ends),
    )
