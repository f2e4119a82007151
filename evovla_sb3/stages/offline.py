"""Offline stage discovery: physical events -> one aligned stage list -> geometric/contact triplets.

Deterministic and network-free (the default backend). For each demonstration it finds the
physical events of :mod:`evovla_sb3.stages.events`; the most common event sequence across
demonstrations becomes the stage list (minimal-sufficient: one stage per event that recurs in the
same place), every demonstration is aligned to it by global sequence alignment (extra events
merge into the next stage, a missing one is interpolated), consecutive events that would read
the same become one stage (:func:`merge_repeats`), and each stage gets a triplet whose
hard negative differs from the positive in exactly one clause and whose negative shares none.
Wording is spatial and contact-based, never colour or texture: objects are named by the task's
object names.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from evovla_sb3.data.demos import Demo, sources_fingerprint
from evovla_sb3.stages.dictionary import StageDictionary, Triplet
from evovla_sb3.stages.events import Event, detect_events

MATCH, MISMATCH, GAP = 2.0, -1.0, -1.0  # alignment scores
RUN_SEP = "|"  # joins the event labels of a stage that merged a run of repeated events
CENTRED = 0.01  # m: a TCP this close to an object's origin in xy is "centred over" it


def discovery_fingerprint() -> str:
    """Short hash of the offline discovery's sources (events and wording): a dictionary cached
    by another version of them is rediscovered, not reused."""
    here = Path(__file__).parent
    return sources_fingerprint(here, [here / "events.py", here / "offline.py"])


def _name(obj: str | None) -> str:
    """``cube_b`` -> ``the cube B``: object names as words, short tags as capitals."""
    if obj is None:
        return "the target object"
    words = [w.upper() if len(w) <= 2 else w for w in obj.split("_")]
    return "the " + " ".join(words)


def describe(event: Event, previous: Event | None, following: Event | None) -> Triplet:
    """Triplet for the stage that ``event`` ends, from its kind and context."""
    o = _name(event.obj)
    where = _name(event.support) if event.support else "its goal position"
    kind = event.kind
    if kind == "arrive" and event.holding:
        held = f"{o} held between the pads"
        if event.motion == "up":
            return Triplet(
                f"{held}; {o} lifted more than 5 cm above its start",
                f"fingers open; {o} resting where it started",
                f"{held}; {o} lifted less than 2 cm",
            )
        if event.motion == "across":
            return Triplet(
                f"{held}; {o} directly above {where}",
                f"fingers open; {o} not in the gripper",
                f"{held}; {o} beside {where}, not above it",
            )
        return Triplet(
            f"{held}; {o} resting on {where}",
            f"fingers open; {o} high above any support",
            f"{held}; {o} resting beside {where}",
        )
    if kind == "arrive" and following is not None and following.kind == "closed":
        return Triplet(
            f"fingers open; pads level with {o} on either side; no contact yet",
            f"gripper far from {o}; nothing between the pads",
            f"fingers open; pads above {o}, not level with it; no contact yet",
        )
    if kind in ("arrive", "end") and previous is not None and previous.kind == "opened":
        return Triplet(
            f"fingers open; gripper more than 3 cm above {o}; no contact with {o}",
            f"fingers closed on {o}; gripper touching it",
            f"fingers open; gripper within 1 cm of {o}; no contact with {o}",
        )
    if kind in ("arrive", "end") and event.short:
        return Triplet(
            f"fingers open; gripper centred over {o} within 2 mm; a few cm above it",
            f"fingers closed; gripper far from {o}",
            f"fingers open; gripper off-centre over {o} by 5 mm; a few cm above it",
        )
    if kind in ("arrive", "end"):
        return Triplet(
            f"fingers open; gripper 3 to 10 cm above {o}; no contact",
            "gripper far from every object; fingers closed",
            f"fingers open; gripper beside {o}, not above it; no contact",
        )
    if kind == "closed":
        return Triplet(
            f"fingers closed on {o}; both pads touching it",
            "fingers wide open; nothing between the pads",
            f"fingers closed on {o}; only one pad touching it",
        )
    if kind == "squeezed":
        return Triplet(
            f"pads squeezing {o} with firm force; {o} still on its support",
            f"fingers open; no contact with {o}",
            f"pads touching {o} without force; {o} still on its support",
        )
    # opened
    rest = f"{o} resting on {_name(previous.support) if previous and previous.support else where}"
    return Triplet(
        f"fingers open; no pad touching {o}; {rest}",
        f"fingers closed on {o}; {o} held in the air",
        f"fingers open; a pad still touching {o}; {rest}",
    )


def align(labels: Sequence[str], reference: Sequence[str]) -> list[int | None]:
    """For each reference position, the index of the aligned label (None for a gap).

    Global alignment (Needleman-Wunsch) with match +2, mismatch -1, gap -1.
    """
    n, k = len(labels), len(reference)
    score = np.zeros((n + 1, k + 1))
    score[:, 0] = GAP * np.arange(n + 1)
    score[0, :] = GAP * np.arange(k + 1)
    for i in range(1, n + 1):
        for j in range(1, k + 1):
            diag = score[i - 1, j - 1] + (MATCH if labels[i - 1] == reference[j - 1] else MISMATCH)
            score[i, j] = max(diag, score[i - 1, j] + GAP, score[i, j - 1] + GAP)
    out: list[int | None] = [None] * k
    i, j = n, k
    while i > 0 and j > 0:
        same = MATCH if labels[i - 1] == reference[j - 1] else MISMATCH
        if score[i, j] == score[i - 1, j - 1] + same:
            out[j - 1] = i - 1
            i, j = i - 1, j - 1
        elif score[i, j] == score[i - 1, j] + GAP:
            i -= 1
        else:
            j -= 1
    return out


def aligned_ends(events: list[Event], reference: Sequence[str]) -> list[int] | None:
    """Stage end steps of one demonstration aligned to ``reference``; None if they cannot be
    made strictly increasing (too many missing events)."""
    match = align([e.label for e in events], reference)
    ends: list[float | None] = [events[m].step if m is not None else None for m in match]
    ends[-1] = events[-1].step  # the last stage ends with the demonstration
    known = [(k, e) for k, e in enumerate(ends) if e is not None]
    filled = np.interp(np.arange(len(ends)), [k for k, _ in known], [e for _, e in known])
    out = [int(round(v)) for v in filled]
    if any(b <= a for a, b in zip([-1, *out[:-1]], out, strict=True)):
        return None
    return out


def expand(entries: Sequence[str]) -> tuple[list[str], list[int]]:
    """A dictionary's per-stage event entries -> the event labels and each stage's first one.

    A stage that merged a run of events (:func:`merge_repeats`) carries their labels joined by
    ``RUN_SEP``; alignment needs them all, the stage ends at the first.
    """
    labels, firsts = [], []
    for entry in entries:
        firsts.append(len(labels))
        labels.extend(entry.split(RUN_SEP))
    return labels, firsts


def stage_ends(event_ends: Sequence[int], firsts: Sequence[int]) -> list[int]:
    """Each stage's end out of its events' ends: the first event's; the last stage's is the
    demonstration's end."""
    ends = [int(event_ends[k]) for k in firsts]
    ends[-1] = int(event_ends[-1])
    return ends


def segment(
    demo: Demo, reference: Sequence[str], object_names: tuple[str, ...]
) -> list[int] | None:
    """Segment a demonstration into the stages of a discovered event sequence (a dictionary's
    ``events``)."""
    return segment_events(detect_events(demo, object_names), reference)


def segment_events(events: list[Event], reference: Sequence[str]) -> list[int] | None:
    """Stage ends of one demonstration's detected ``events`` aligned to a dictionary's
    ``events`` (any detector's: the tasks' here, any env's in :mod:`~evovla_sb3.stages.
    pose_events`); None if they cannot be aligned."""
    labels, firsts = expand(reference)
    ends = aligned_ends(events, labels)
    return None if ends is None else stage_ends(ends, firsts)


def measured(event: Event, triplet: Triplet) -> Triplet:
    """``triplet`` restated with the gripper's measured place (or opening), to tell apart
    consecutive stages that the event kinds alone describe the same way.

    An unheld arrival is worded by the TCP's height above its object and whether it is centred
    over it (whole centimetres: two arrivals 1.5 cm or more apart never read the same); an
    opening by how wide the fingers are. Any other event keeps ``triplet``.
    """
    o = _name(event.obj)
    if event.kind in ("arrive", "end") and not event.holding and event.height is not None:
        height = f"gripper {round(event.height * 100)} cm above {o}"
        centred = event.offset is not None and event.offset < CENTRED
        place = (
            f"gripper centred over {o} within 1 cm"
            if centred
            else f"gripper {round(event.offset * 100)} cm to the side of {o}"
        )
        flipped = f"gripper beside {o}, not over it" if centred else f"gripper centred over {o}"
        return Triplet(
            f"fingers open; {height}; {place}",
            "gripper far from every object; fingers closed",
            f"fingers open; {height}; {flipped}",
        )
    if event.kind == "opened" and event.opening is not None:
        # describe() words an opening "fingers open; <contact>; <where>": say how wide
        width = f"fingers opened {round(event.opening * 100)} cm apart"
        return Triplet(
            triplet.positive.replace("fingers open", width, 1),
            triplet.negative,
            triplet.hard_negative.replace("fingers open", width, 1),
        )
    return triplet


def distinguish(described: list[Triplet], events: Sequence[Event]) -> list[Triplet]:
    """Reword each run of consecutive stages that read the same by what was measured in it
    (:func:`measured`), so that a stage is merged (:func:`merge_repeats`) only where even the
    measurements cannot tell it from its neighbour.

    An approach in two moves (above the object, then 15 mm lower to recentre) reads "gripper 3
    to 10 cm above" twice; merged, the two ground-truth stages become one discovered stage.
    """
    out = list(described)
    for run in merge_repeats(described):
        if len(run) > 1:
            for k in run:
                out[k] = measured(events[k], described[k])
    return out


def merge_repeats(triplets: Sequence[Triplet]) -> list[list[int]]:
    """Runs of consecutive events whose stages read the same: ``[[0], [1, 2, 3], [4], ...]``.

    A demonstration's approach can end in several ``arrive`` events with the same description
    ("gripper 3 to 10 cm above the bar A"); as separate stages the tracker could not tell them
    apart, and a policy hovering there would complete all of them. One stage per run, ending at
    its first event: from then on the frames already match its text.
    """
    runs: list[list[int]] = []
    for k, triplet in enumerate(triplets):
        if runs and triplets[runs[-1][0]] == triplet:
            runs[-1].append(k)
        else:
            runs.append([k])
    return runs


def discover_offline(
    demos: Sequence[Demo],
    task_name: str,
    task_description: str,
    object_names: tuple[str, ...],
) -> StageDictionary:
    """Discover a stage dictionary from demonstrations (no ground truth, no network).

    Args:
        demos: training-view demonstrations (:func:`evovla_sb3.data.demos.load_demos`).
        task_name: written into the dictionary.
        task_description: the instruction the demonstrations follow.
        object_names: names of the objects in the order of ``observations["state"]``.
    """
    if not demos:
        raise ValueError("discover_offline needs at least one demonstration")
    events = [detect_events(d, object_names) for d in demos]

    def describe_all(exemplar: list[Event]) -> list[Triplet]:
        described = [
            describe(
                ev,
                exemplar[k - 1] if k else None,
                exemplar[k + 1] if k + 1 < len(exemplar) else None,
            )
            for k, ev in enumerate(exemplar)
        ]
        return distinguish(described, exemplar)

    return dictionary_from_events(
        events, [d.index for d in demos], describe_all, task_name, task_description
    )


def dictionary_from_events(
    events: Sequence[list[Event]],
    indices: Sequence[int],
    describe_all: Callable[[list[Event]], list[Triplet]],
    task_name: str,
    task_description: str,
) -> StageDictionary:
    """The stage dictionary of per-demonstration event lists (any detector's).

    The most common label sequence is the stage list; ``describe_all`` words its exemplar's
    events (one triplet each); consecutive events that read the same become one stage; every
    demonstration that aligns to the list gets its boundaries.
    """
    labels = [tuple(e.label for e in ev) for ev in events]
    reference, _ = Counter(labels).most_common(1)[0]
    exemplar = events[labels.index(reference)]
    described = describe_all(exemplar)
    runs = merge_repeats(described)
    firsts = [run[0] for run in runs]
    boundaries = {}
    for index, ev in zip(indices, events, strict=True):
        ends = aligned_ends(ev, reference)
        if ends is not None:
            boundaries[f"episode_{index:04d}"] = stage_ends(ends, firsts)
    return StageDictionary(
        task_name=task_name,
        task_description=task_description,
        triplets=[described[k] for k in firsts],
        targets=[exemplar[k].obj for k in firsts],
        boundaries=boundaries,
        events=[RUN_SEP.join(reference[k] for k in run) for run in runs],
    )
