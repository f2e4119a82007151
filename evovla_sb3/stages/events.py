"""Physical events in a demonstration, from proprio, actions and object poses only.

The offline discovery segments each demonstration where something physical happens:

* ``arrive``: the TCP comes to rest (or turns sharply after slowing down) at the end of a move;
* ``closed``: the fingers stop after closing by at least 5 mm;
* ``squeezed``: the fingers are driven well past the opening where they stopped (a firm grip:
  the servo's force is proportional to that depth);
* ``opened``: the fingers stop after opening by at least 5 mm;
* ``end``: the demonstration ends (the task is done) while something is still moving.

Each event also records what the gripper is doing with which object, so that stages can be
described in words. Nothing here reads the evaluation-only ground truth, an expert state index or
a simulator contact: only the arrays a training loader sees (``proprio``, ``state``, actions).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from evovla_sb3.data.demos import Demo

FINGER_STROKE_SUM = 0.08  # m, opening commanded by gripper action +1 (the public action scale)
MOVING_SPEED = 0.0015  # m per step: faster than this, the TCP is moving
MOVING_TURN = 0.01  # rad per step: turning faster than this, the TCP is moving
MIN_MOVE = 0.008  # m of path (or 0.1 rad of turning) for a move to count
SHARP_TURN_DEG = 30.0  # a direction change this sharp between two steps ends a move
VALLEY = 0.4  # a speed this fraction of the move's peak, then doubling, ends a move
GRIP_CHANGE = 0.005  # m: an opening change at least this large is a closing/opening
GRIP_STILL = 0.0005  # m per step: the fingers are at rest below this
SQUEEZE_FRACTION = 0.85  # of min(closed opening, MAX_SQUEEZE): depth that marks a firm grip
MAX_SQUEEZE = 0.024  # m
HELD_TRAVEL = 0.02  # m: a support that moves this far while held was the grasped object


@dataclass(frozen=True)
class Event:
    """A physical event that ends a stage.

    Args:
        step: index of the action after which it holds (0-based).
        kind: ``arrive``, ``closed``, ``squeezed``, ``opened`` or ``end``.
        motion: for moves, ``up``, ``down`` or ``across`` (dominant direction), else ``""``.
        holding: whether an object is held (squeezed and not yet released) when it happens.
        obj: the object the event concerns (held, or the next one to be grasped).
        support: for moves that end holding an object, the object under it, if any.
        short: for moves, True if the move was shorter than 2.5 cm (a small correction).
        height: m, the TCP's height above ``obj``'s origin once the event holds (None without
            an object).
        offset: m, the TCP's distance from ``obj``'s origin in xy once the event holds.
        opening: m, the finger opening once the event holds.
    """

    step: int
    kind: str
    motion: str = ""
    holding: bool = False
    obj: str | None = None
    support: str | None = None
    short: bool = False
    height: float | None = None
    offset: float | None = None
    opening: float | None = None

    @property
    def label(self) -> str:
        """A short label used to align events across demonstrations (no geometry: the same
        stage can be reached from different directions in different demonstrations)."""
        return f"{self.kind}-held" if self.kind == "arrive" and self.holding else self.kind


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of True as inclusive (start, end) index pairs."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1, strict=True))


def _split_at_valleys(rate: np.ndarray, runs: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Split runs where ``rate`` falls below ``VALLEY`` of the run's peak so far and then at
    least doubles: two motions in a row with a near-stop between them."""
    out = []
    for start, end in runs:
        cut = start
        for i in range(start + 1, end + 1):
            if rate[i - 1] < VALLEY * rate[cut:i].max() and rate[i] > 2 * rate[i - 1]:
                if i - 1 > cut:
                    out.append((cut, i - 1))
                    cut = i
        out.append((cut, end))
    return out


def _turn_angles(quat: np.ndarray) -> np.ndarray:
    dots = np.abs(np.sum(quat[1:] * quat[:-1], axis=1)).clip(0.0, 1.0)
    return 2.0 * np.arccos(dots)


def _move_ends(tcp: np.ndarray, quat: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) action indices of each move of the TCP."""
    step = np.diff(tcp, axis=0)
    speed = np.linalg.norm(step, axis=1)
    turn = _turn_angles(quat)
    moves = []
    for start, end in _runs((speed > MOVING_SPEED) | (turn > MOVING_TURN)):
        cut = start
        for i in range(start + 1, end + 1):
            a, b = step[i - 1], step[i]
            corner = False
            if min(speed[i - 1], speed[i]) > 2 * MOVING_SPEED:  # the straight path turns
                corner = a @ b / (speed[i - 1] * speed[i]) < np.cos(np.deg2rad(SHARP_TURN_DEG))
            if corner:
                moves.append((cut, i - 1))
                cut = i
        moves.append((cut, end))
    # and where the arm slowed to a near stop and sped up again (a pause in passing)
    moves = _split_at_valleys(speed, moves)
    return [
        (s, e)
        for s, e in moves
        if speed[s : e + 1].sum() >= MIN_MOVE or turn[s : e + 1].sum() >= 0.1
    ]


def _direction(delta: np.ndarray) -> str:
    if abs(delta[2]) > 0.7 * np.linalg.norm(delta[:2]) + 1e-9:
        return "up" if delta[2] > 0 else "down"
    return "across"


def _gripper_events(
    opening: np.ndarray, command: np.ndarray, at_rest: np.ndarray
) -> list[tuple[int, str]]:
    """(step, kind) of closed / opened / squeezed events; only with the arm at rest (fingers
    shaped on the way to an object are a pre-shape, not a grasp or a release)."""
    delta = np.diff(opening)
    events = []
    for kind, mask in (("closed", delta < -GRIP_STILL), ("opened", delta > GRIP_STILL)):
        for start, end in _split_at_valleys(np.abs(delta), _runs(mask)):
            if abs(opening[end + 1] - opening[start]) >= GRIP_CHANGE and at_rest[end]:
                events.append((int(end), kind))
    events.sort()
    out = []
    for k, (step, kind) in enumerate(events):
        out.append((step, kind))
        if kind != "closed":
            continue
        closed = opening[step + 1]
        stop = events[k + 1][0] if k + 1 < len(events) else len(command)
        depth = opening[step + 2 : stop + 1] - command[step + 1 : stop]
        firm = np.flatnonzero(depth > SQUEEZE_FRACTION * min(closed, MAX_SQUEEZE))
        if firm.size:
            out.append((int(step + 1 + firm[0]), "squeezed"))
    return sorted(out)


def detect_events(demo: Demo, object_names: tuple[str, ...]) -> list[Event]:
    """The physical events of one demonstration, in time order, the last one at its end."""
    proprio, state = demo.observations["proprio"], demo.observations["state"]
    tcp, opening, quat = proprio[:, 7:10], proprio[:, 6], proprio[:, 10:14]
    objects = state.reshape(len(state), -1, 7)[:, :, :3]
    command = (demo.actions[:, 6].astype(np.float64) + 1.0) * 0.5 * FINGER_STROKE_SUM
    raw: list[tuple[int, str, tuple[int, int] | None]] = [
        (e, "arrive", (s, e)) for s, e in _move_ends(tcp, quat)
    ]
    speed = np.linalg.norm(np.diff(tcp, axis=0), axis=1)
    at_rest = (speed < MOVING_SPEED) & (_turn_angles(quat) < MOVING_TURN)
    raw += [(step, kind, None) for step, kind in _gripper_events(opening, command, at_rest)]
    raw.sort(key=lambda r: r[0])

    def nearest(step: int) -> int:
        return int(np.argmin(np.linalg.norm(objects[step + 1] - tcp[step + 1], axis=1)))

    grasps = [step for step, kind, _ in raw if kind == "closed"]
    releases = [step for step, kind, _ in raw if kind == "opened"]

    def grasped(step: int) -> int:
        # The nearest object origin is not always the one in the pads: a jujube lying in a cup
        # is nearer a handle grasp than the cup's origin. When the nearest object rests on
        # another one and that support travels with the gripper until the release, the
        # support is what was grasped (a cube picked off a stack leaves its support behind).
        obj = nearest(step)
        support = _support_below(objects[step + 1], obj)
        if support is None:
            return obj
        end = next((r for r in releases if r > step), len(tcp) - 2)
        travel = np.linalg.norm(objects[end + 1, support] - objects[step + 1, support])
        return support if travel > HELD_TRAVEL else obj

    events, holding, held = [], False, None
    for step, kind, span in raw:
        if kind == "squeezed":
            holding, held = True, grasped(step)
        elif kind == "opened":
            holding = False
        upcoming = next((g for g in grasps if g >= step), None)
        if holding:
            obj = held
        elif kind in ("opened",) and held is not None:
            obj = held
        else:
            obj = grasped(upcoming) if upcoming is not None else held
        motion, support, short = "", None, False
        if span is not None:
            s, e = span
            delta = tcp[e + 1] - tcp[s]
            motion, short = _direction(delta), bool(np.linalg.norm(delta) < 0.025)
            if holding and obj is not None:
                support = _support_below(objects[e + 1], obj)
        events.append(
            Event(
                int(step),
                kind,
                motion,
                holding,
                None if obj is None else object_names[obj],
                None if support is None else object_names[support],
                short,
                **_geometry(tcp[step + 1], objects[step + 1], opening[step + 1], obj),
            )
        )
    last = len(demo.actions) - 1
    if not events or events[-1].step < last - 1:
        obj = object_names.index(events[-1].obj) if events and events[-1].obj else None
        events.append(
            Event(
                last,
                "end",
                obj=events[-1].obj if events else None,
                **_geometry(tcp[last + 1], objects[last + 1], opening[last + 1], obj),
            )
        )
    else:
        events[-1] = replace(events[-1], step=last)
    return _dedupe(events)


def _geometry(tcp: np.ndarray, objects: np.ndarray, opening: float, obj: int | None) -> dict:
    """Where the gripper is relative to ``obj`` (Event's ``height``/``offset``/``opening``)."""
    out = {"opening": float(opening)}
    if obj is not None:
        out["height"] = float(tcp[2] - objects[obj, 2])
        out["offset"] = float(np.linalg.norm(tcp[:2] - objects[obj, :2]))
    return out


def _support_below(positions: np.ndarray, held: int) -> int | None:
    """Index of the object closest under the held one in xy (within 3 cm), if any."""
    xy = np.linalg.norm(positions[:, :2] - positions[held, :2], axis=1)
    below = (positions[:, 2] < positions[held, 2] - 0.005) & (xy < 0.03)
    below[held] = False
    if not below.any():
        return None
    candidates = np.flatnonzero(below)
    return int(candidates[np.argmax(positions[candidates, 2])])


def _dedupe(events: list[Event]) -> list[Event]:
    """Keep one event per step (gripper events win over arrivals at the same step)."""
    out: list[Event] = []
    for event in events:
        if out and out[-1].step >= event.step:
            if event.kind != "arrive":
                out[-1] = event
            continue
        out.append(event)
    return out


def stage_ends(events: list[Event]) -> list[int]:
    """The inclusive last step of each stage: one stage ends at each event."""
    return [e.step for e in events]
