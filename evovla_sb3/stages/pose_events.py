"""Stage discovery for any env: physical events from the recorded poses, no task knowledge.

The built-in tasks' detector (:mod:`evovla_sb3.stages.events`) reads their proprio layout and
finger servo; an env of yours gives only what its :class:`~evovla_sb3.integrations.adapter.
EnvAdapter` declares: the end effector's pose, each object's pose and, optionally, the gripper's
opening. From those, per demonstration (:class:`~evovla_sb3.data.env_demos.EnvDemo`):

* ``arrive``: the end effector comes to rest after a move of at least 5 cm while no object moves,
  right before a contact (the end of an approach; other stops are a controller's, not the
  task's);
* ``touch``: an object starts to move (the end effector, or what it holds, reached it);
* ``rest``: a moved object comes to rest at least 2 cm from where it started moving;
* ``closed`` / ``opened``: the gripper's opening falls / rises by 5 mm or more (with a gripper);
* ``end``: the demonstration ends (the task is done).

The stage list, the alignment of every demonstration to it and the merging of stages that read
the same are :func:`evovla_sb3.stages.offline.dictionary_from_events`, shared with the tasks.
Wording is geometric and contact-based (QC's appearance filter holds): distances in whole
centimetres, objects by their declared names.

Example::

    from evovla_sb3.data.env_demos import load_env_demos
    from evovla_sb3.stages.pose_events import discover_env
    dictionary = discover_env(load_env_demos("demos/pusher"), "EvoVLA/SparsePusher-v0",
                              "push the cylinder onto the goal", ("object", "goal"))
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from evovla_sb3.stages.dictionary import StageDictionary, Triplet
from evovla_sb3.stages.events import Event, _move_ends, _runs
from evovla_sb3.stages.offline import _name, dictionary_from_events, segment_events

__all__ = ["detect_pose_events", "discover_env", "segment_env"]

OBJECT_MOVING = 0.002  # m per step: an object faster than this is moving
OBJECT_GAP = 2  # steps: a moving object's pauses this short are one motion
MIN_DISPLACEMENT = 0.02  # m: a motion that moves an object less than this is a nudge
ARRIVE_PATH = 0.05  # m of end-effector path for a move to end in an ``arrive``
GRIP_CHANGE = 0.005  # m: an opening change this large is a closing / opening
ON = 0.05  # m (xy): an object this close to another one's origin is "on" it
MIN_GAP = 6  # steps: QC's shortest stage; events closer than this to the next are dropped


def _object_runs(speed: np.ndarray) -> list[tuple[int, int]]:
    """Motions of one object: runs of moving steps, joined over pauses <= OBJECT_GAP."""
    runs: list[tuple[int, int]] = []
    for start, end in _runs(speed > OBJECT_MOVING):
        if runs and start - runs[-1][1] - 1 <= OBJECT_GAP:
            runs[-1] = (runs[-1][0], end)
        else:
            runs.append((start, end))
    return runs


def _nearest(pos: np.ndarray, objects: dict[str, np.ndarray], step: int, skip=()) -> str:
    names = [n for n in objects if n not in skip]
    dist = [np.linalg.norm(objects[n][step, :2] - pos[:2]) for n in names]
    return names[int(np.argmin(dist))]


def detect_pose_events(
    ee: np.ndarray,
    objects: dict[str, np.ndarray],
    gripper: np.ndarray | None = None,
) -> list[Event]:
    """The physical events of one demonstration, in time order, the last one at its end.

    Args:
        ee: ``(T + 1, 7)`` end-effector poses (position first).
        objects: name -> ``(T + 1, 7)`` poses of every declared object.
        gripper: ``(T + 1,)`` finger opening in m, or None.

    ``Event.obj`` is the object concerned, ``support`` the object a resting one lies on (within
    :data:`ON` in xy), ``offset`` the end effector's (or the object's) xy distance to it in m.
    """
    tcp = np.asarray(ee, np.float64)[:, :3]
    last = len(tcp) - 2  # index of the last action
    pos = {n: np.asarray(p, np.float64)[:, :3] for n, p in objects.items()}
    moving = np.zeros(last + 1, bool)
    raw: list[Event] = []
    for name, p in pos.items():
        speed = np.linalg.norm(np.diff(p, axis=0), axis=1)
        for start, end in _object_runs(speed):
            if np.linalg.norm(p[end + 1] - p[start]) < MIN_DISPLACEMENT:
                continue
            moving[start : end + 1] = True
            raw.append(Event(int(start), "touch", obj=name))
            if end < last:
                other = _nearest(p[end + 1], pos, end + 1, skip=(name,)) if len(pos) > 1 else None
                gap = np.linalg.norm(p[end + 1, :2] - pos[other][end + 1, :2]) if other else None
                on = other if gap is not None and gap < ON else None
                raw.append(Event(int(end), "rest", obj=name, support=on, offset=gap))
    flat = np.tile([1.0, 0.0, 0.0, 0.0], (len(tcp), 1))  # translation only: any wrist convention
    speed = np.linalg.norm(np.diff(tcp, axis=0), axis=1)
    for start, end in _move_ends(tcp, flat):
        if speed[start : end + 1].sum() >= ARRIVE_PATH and not moving[start : end + 1].any():
            obj = _nearest(tcp[end + 1], pos, end + 1)
            gap = float(np.linalg.norm(tcp[end + 1, :2] - pos[obj][end + 1, :2]))
            raw.append(Event(int(end), "arrive", obj=obj, offset=gap))
    if gripper is not None:
        opening = np.asarray(gripper, np.float64)
        delta = np.diff(opening)
        for kind, mask in (("closed", delta < -1e-4), ("opened", delta > 1e-4)):
            for start, end in _runs(mask):
                if abs(opening[end + 1] - opening[start]) >= GRIP_CHANGE:
                    raw.append(Event(int(end), kind, obj=_nearest(tcp[end + 1], pos, end + 1)))
    raw = _approach_ends(sorted((e for e in raw if e.step < last), key=_step))
    # the demonstration ends with the object it moved most where the task wants it
    final = max(pos, key=lambda n: float(np.linalg.norm(pos[n][-1] - pos[n][0])))
    gap = np.linalg.norm(pos[final][-1, :2] - tcp[-1, :2])
    return _spaced([*raw, Event(last, "end", obj=final, offset=float(gap))])


def _step(event: Event) -> int:
    return event.step


def _approach_ends(events: list[Event]) -> list[Event]:
    """Only one ``arrive`` before each contact (``touch`` or ``closed``): the last stop at least
    :data:`MIN_GAP` steps before it, the end of the approach. Other stops (a controller's pauses
    on the way, re-alignments while pushing, a stop just above the contact) differ between
    demonstrations and would give each its own stage list."""
    out: list[Event] = []
    pending: list[Event] = []  # arrives since the last contact
    for event in events:
        if event.kind == "arrive":
            pending.append(event)
            continue
        if event.kind in ("touch", "closed"):
            early = [a for a in pending if event.step - a.step >= MIN_GAP]
            if early:
                out.append(early[-1])
        pending = []
        out.append(event)
    return out


def _spaced(events: list[Event]) -> list[Event]:
    """Drop each event less than :data:`MIN_GAP` steps before the next one kept (walking back
    from the end, which stays): every stage then lasts QC's minimum in every demonstration."""
    kept = [events[-1]]
    for event in reversed(events[:-1]):
        if kept[-1].step - event.step >= MIN_GAP:
            kept.append(event)
    return kept[::-1]


def _cm(metres: float | None) -> int:
    return int(round((metres or 0.0) * 100))


def describe_pose_event(event: Event) -> Triplet:
    """The triplet of the stage ``event`` ends (positive, negative, hard negative)."""
    o = _name(event.obj)
    if event.kind == "arrive":
        return Triplet(
            f"end effector at rest {_cm(event.offset)} cm from {o}; {o} where it started",
            f"end effector pressing on {o}; {o} pushed away from where it started",
            f"end effector at rest more than {_cm(event.offset) + 5} cm from {o}; "
            f"{o} where it started",
        )
    if event.kind == "touch":
        return Triplet(
            f"end effector in contact with {o}; {o} starting to move",
            f"end effector far from {o}; {o} still where it started",
            f"end effector close to {o} without contact; {o} still where it started",
        )
    if event.kind == "rest":
        where = (
            f"on {_name(event.support)}"
            if event.support
            else f"{_cm(event.offset)} cm from the nearest object"
        )
        return Triplet(
            f"{o} moved and at rest {where}",
            f"{o} still where it started",
            f"{o} moved but still sliding, not yet {where}",
        )
    if event.kind in ("closed", "opened"):
        state, other = ("closed", "open") if event.kind == "closed" else ("open", "closed")
        return Triplet(
            f"gripper fingers {state} beside {o}",
            f"gripper fingers {other} far from {o}",
            f"gripper fingers {other} beside {o}",
        )
    return Triplet(  # end
        f"{o} at its final place; end effector {_cm(event.offset)} cm from {o}",
        f"{o} where it started; end effector away from {o}",
        f"{o} short of its final place; end effector {_cm(event.offset)} cm from {o}",
    )


def _events_of(demo) -> list[Event]:
    objects = {k: v for k, v in demo.poses.items() if k != "ee"}
    return detect_pose_events(demo.poses["ee"], objects, demo.gripper)


def discover_env(
    demos: Sequence, task_name: str, task_description: str, objects: Sequence[str] | None = None
) -> StageDictionary:
    """Discover a stage dictionary from demonstrations of any env (no ground truth, no network).

    Args:
        demos: :func:`evovla_sb3.data.env_demos.load_env_demos` output; those that never
            succeed are left out (unless none succeeds).
        task_name: written into the dictionary (the env id).
        task_description: the instruction (the adapter's).
        objects: the objects whose poses count (default: every recorded one).
    """
    if not demos:
        raise ValueError("discover_env needs at least one demonstration")
    if objects is not None:
        missing = [o for o in objects if o not in demos[0].poses]
        if missing:
            raise ValueError(f"the demonstrations record no poses of {missing}")
    # a demonstration that never succeeds does not end where the task does: its last stage
    # would teach the wrong "done"
    demos = [d for d in demos if d.success.any()] or list(demos)
    events = [_events_of(d) for d in demos]

    def describe_all(exemplar: list[Event]) -> list[Triplet]:
        return [describe_pose_event(e) for e in exemplar]

    return dictionary_from_events(
        events, [d.index for d in demos], describe_all, task_name, task_description
    )


def segment_env(demo, reference: Sequence[str]) -> list[int] | None:
    """Stage ends of one env demonstration in a discovered dictionary's ``events``."""
    return segment_events(_events_of(demo), reference)
