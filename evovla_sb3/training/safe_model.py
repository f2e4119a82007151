"""SB3 model files that load without unpickling: the pickled attributes rebuilt from JSON.

SB3 saves a model as a zip: ``data`` (JSON, with every attribute that is not plain JSON
cloudpickled, base64, under ``":serialized:"``) and ``*.pth`` state dicts (which SB3 2.9 loads
with ``torch.load(weights_only=True)``). :func:`save_model` writes that zip with no pickle left:
each serialized attribute is replaced in ``data`` by a marker, and described in plain JSON
(:func:`encode_attribute`: spaces, schedules, classes of an allowlist, deques, small arrays)
that the bundle keeps in ``bundle.json``. :func:`load_model` hands the decoded attributes to
SB3 as ``custom_objects``, so ``cloudpickle.loads`` never runs; a ``data`` that still holds a
pickled entry is refused (:class:`UnsafeFileError`) unless the caller trusts the file.
"""

from __future__ import annotations

import collections
import json
import math
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from evovla_sb3.errors import EvoVLAError
from evovla_sb3.fileio import atomic_write

__all__ = [
    "DamagedModelError",
    "UnsafeFileError",
    "check_model_file",
    "decode_attribute",
    "encode_attribute",
    "load_model",
    "pickled_entries",
    "save_model",
    "weights_only_load",
]

MARKER = ":evovla_json:"  # the value that replaces a pickled entry in the zip's data
# rebuilt as None: the episodes in progress restart on load (DESIGN section 10)
_EPISODE_STATE = ("_last_obs", "_last_original_obs", "_last_episode_starts")


class UnsafeFileError(EvoVLAError, ValueError):
    """A file that only loads by unpickling objects (which runs code the file names)."""


class DamagedModelError(EvoVLAError, ValueError):
    """A model file, or the JSON of its attributes, that is broken or does not fit the other."""


#: what SB3 (and torch under it) raises on a model zip and attributes that do not fit each other
#: (a space of another shape than the weights, a schedule that is not one, a truncated entry)
_LOAD_ERRORS = (
    AttributeError, IndexError, KeyError, OverflowError, RuntimeError, TypeError, ValueError,
    zipfile.BadZipFile, EOFError,
)  # fmt: skip


# ------------------------------------------------------------------------------ allowlist
def _safe_classes() -> dict[str, type]:
    """The classes a model file may name (policies and rollout buffers), by module:qualname."""
    from stable_baselines3.common import buffers, policies

    from evovla_sb3.algos import buffers as dual_buffers
    from evovla_sb3.policies.evovla_policy import EvoVLAPolicy

    classes = (
        EvoVLAPolicy,
        policies.ActorCriticPolicy,
        policies.ActorCriticCnnPolicy,
        policies.MultiInputActorCriticPolicy,
        buffers.RolloutBuffer,
        buffers.DictRolloutBuffer,
        dual_buffers.DualRolloutBuffer,
        dual_buffers.DictDualRolloutBuffer,
    )
    return {_class_name(c): c for c in classes}


def _class_name(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


# ------------------------------------------------------------------------------ numbers
def _number(x) -> Any:
    """A JSON number, or "inf" / "-inf" / "nan" (strict JSON has no non-finite numbers)."""
    x = x.item() if isinstance(x, np.generic) else x
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return x


def _numbers(a: np.ndarray) -> Any:
    """``a`` as one number when all entries are equal, else nested lists."""
    flat = a.reshape(-1)
    if flat.size and np.all((flat == flat[0]) | (np.isnan(flat) & np.isnan(flat[0]))):
        return _number(flat[0])
    return _plain(a.tolist())


def _array(value, shape, dtype) -> np.ndarray:
    def num(v):
        return [num(x) for x in v] if isinstance(v, list) else float(v) if isinstance(v, str) else v

    arr = np.asarray(num(value), dtype=dtype)
    return np.broadcast_to(arr, shape).copy() if arr.shape != tuple(shape) else arr


def _plain(value) -> Any:
    """Plain JSON of numbers, strings, lists and dicts (numpy scalars included)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (np.generic, int, float, bool, str)) or value is None:
        return _number(value)
    raise TypeError(f"{type(value).__name__} is not plain JSON")


# ------------------------------------------------------------------------------ encoders
def encode_space(space) -> dict:
    """A gymnasium space (Box, Discrete, MultiBinary, MultiDiscrete, Dict) as plain JSON."""
    from gymnasium import spaces

    if isinstance(space, spaces.Dict):
        return {"type": "Dict", "spaces": {k: encode_space(s) for k, s in space.spaces.items()}}
    if isinstance(space, spaces.Box):
        return {
            "type": "Box",
            "shape": list(space.shape),
            "dtype": str(space.dtype),
            "low": _numbers(space.low),
            "high": _numbers(space.high),
        }
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, spaces.MultiBinary):
        n = space.n
        return {"type": "MultiBinary", "n": int(n) if np.isscalar(n) else [int(v) for v in n]}
    if isinstance(space, spaces.MultiDiscrete):
        return {
            "type": "MultiDiscrete",
            "nvec": space.nvec.tolist(),
            "dtype": str(space.dtype),
            "start": space.start.tolist(),
        }
    raise TypeError(f"space {type(space).__name__} has no JSON form")


def decode_space(d: dict):
    """Inverse of :func:`encode_space`."""
    from gymnasium import spaces

    kind = d["type"]
    if kind == "Dict":
        return spaces.Dict({k: decode_space(s) for k, s in d["spaces"].items()})
    if kind == "Box":
        shape, dtype = tuple(d["shape"]), np.dtype(d["dtype"])
        low, high = _array(d["low"], shape, dtype), _array(d["high"], shape, dtype)
        return spaces.Box(low=low, high=high, shape=shape, dtype=dtype)
    if kind == "Discrete":
        return spaces.Discrete(int(d["n"]), start=int(d.get("start", 0)))
    if kind == "MultiBinary":
        return spaces.MultiBinary(d["n"])
    if kind == "MultiDiscrete":
        return spaces.MultiDiscrete(
            np.asarray(d["nvec"]), dtype=d["dtype"], start=np.asarray(d["start"])
        )
    raise ValueError(f"space type {kind!r} is not one of Box, Discrete, MultiBinary, Dict")


def _encode_schedule(value) -> dict:
    from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule, LinearSchedule

    inner = value.value_schedule if isinstance(value, FloatSchedule) else value
    if isinstance(inner, ConstantSchedule):
        return {"kind": "schedule", "type": "constant", "value": float(inner.val)}
    if isinstance(inner, LinearSchedule):
        return {"kind": "schedule", "type": "linear", "start": float(inner.start),
                "end": float(inner.end), "end_fraction": float(inner.end_fraction)}  # fmt: skip
    raise TypeError(f"schedule {type(inner).__name__} has no JSON form (constant or linear)")


def _is_schedule(value) -> bool:
    from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule, LinearSchedule

    return isinstance(value, (FloatSchedule, ConstantSchedule, LinearSchedule))


def encode_attribute(key: str, value) -> dict:
    """The JSON description of a model attribute SB3 would pickle; TypeError if none."""
    from gymnasium import spaces

    if key in _EPISODE_STATE:
        return {"kind": "none"}
    if isinstance(value, type):
        name = _class_name(value)
        if name not in _safe_classes():
            raise TypeError(f"class {name} is not one a bundle may name")
        return {"kind": "class", "name": name}
    if isinstance(value, spaces.Space):
        return {"kind": "space", "space": encode_space(value)}
    if _is_schedule(value):
        return _encode_schedule(value)
    if isinstance(value, collections.deque):
        return {"kind": "deque", "maxlen": value.maxlen, "items": _plain(list(value))}
    if isinstance(value, np.ndarray) and value.size <= 4096:
        return {"kind": "array", "dtype": str(value.dtype), "shape": list(value.shape),
                "data": _plain(value.tolist())}  # fmt: skip
    raise TypeError(f"{type(value).__name__} has no JSON form")


def decode_attribute(d: dict) -> Any:
    """Inverse of :func:`encode_attribute` (classes only from the allowlist)."""
    if not isinstance(d, dict):
        raise ValueError(f"an attribute must be an object, got {type(d).__name__}")
    kind = d.get("kind")
    if kind == "none":
        return None
    if kind == "class":
        classes = _safe_classes()
        if d["name"] not in classes:
            raise ValueError(f"class {d['name']!r} is not one a bundle may name")
        return classes[d["name"]]
    if kind == "space":
        return decode_space(d["space"])
    if kind == "schedule":
        from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule, LinearSchedule

        if d["type"] == "constant":
            return FloatSchedule(ConstantSchedule(float(d["value"])))
        return FloatSchedule(
            LinearSchedule(float(d["start"]), float(d["end"]), float(d["end_fraction"]))
        )
    if kind == "deque":
        return collections.deque(d["items"], maxlen=d["maxlen"])
    if kind == "array":
        return np.asarray(d["data"], dtype=d["dtype"]).reshape(d["shape"])
    raise ValueError(f"attribute kind {kind!r} is unknown")


# ------------------------------------------------------------------------------ files
def _zip_data(zip_path: str | Path) -> dict:
    """The JSON ``data`` entry of an SB3 zip (its attributes; pickled ones as base64)."""
    with zipfile.ZipFile(zip_path) as archive:
        return json.loads(archive.read("data").decode())


def _entries_with(data: dict, key: str) -> list[str]:
    return [k for k, v in data.items() if isinstance(v, dict) and key in v]


def pickled_entries(zip_path: str | Path) -> list[str]:
    """The ``data`` keys of an SB3 zip that SB3 would unpickle (``":serialized:"``)."""
    return _entries_with(_zip_data(zip_path), ":serialized:")


def save_model(model, path: str | Path) -> dict:
    """``model.save(path)`` with no pickled entry left; returns the attributes' JSON.

    Raises:
        TypeError: an attribute SB3 pickles has no JSON form here (see :func:`encode_attribute`).
    """
    path = Path(path)
    model.save(path)
    with zipfile.ZipFile(path) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(entries["data"].decode())
    objects = {}
    for key, value in data.items():
        if isinstance(value, dict) and ":serialized:" in value:
            try:
                objects[key] = encode_attribute(key, getattr(model, key))
            except TypeError as err:
                raise TypeError(f"model attribute {key!r}: {err}") from err
            data[key] = {MARKER: "bundle.json model_objects"}
    entries["data"] = json.dumps(data, indent=4).encode()

    def write(tmp: Path) -> None:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as archive:
            for name, blob in entries.items():
                archive.writestr(name, blob)

    atomic_write(path, write)
    return objects


def _refusal(file: Path, what: str, fix: str) -> UnsafeFileError:
    return UnsafeFileError(
        f"{file}: {what}; loading it would run code the file names: refused. {fix}"
    )


def weights_only_load(source, trust_pickle: bool = False, fix: str = "", name: str = ""):
    """``torch.load(source, weights_only=True)`` (a path or a file object; ``name`` labels the
    latter); with ``trust_pickle`` a file that needs more is loaded by unpickling (the caller
    warns). :class:`UnsafeFileError` names the file."""
    import torch

    label = Path(name or source)
    try:
        return torch.load(source, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        if trust_pickle:
            if hasattr(source, "seek"):
                source.seek(0)
            return torch.load(source, map_location="cpu", weights_only=False)
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(err))
        what = f"it holds pickled objects ({found.group(1) if found else 'not tensors only'})"
        raise _refusal(label, what, fix) from None


def check_model_file(path: str | Path, fix: str = "") -> None:
    """Refuse (:class:`UnsafeFileError`) an SB3 zip whose data holds pickled objects or whose
    state dicts are not tensors only; nothing in it is unpickled."""
    import io

    path = Path(path)
    pickled = pickled_entries(path)
    if pickled:
        shown = ", ".join(pickled[:4]) + (", ..." if len(pickled) > 4 else "")
        raise _refusal(path, f"its data holds pickled objects ({shown})", fix)
    with zipfile.ZipFile(path) as archive:
        for entry in archive.namelist():
            if entry.endswith(".pth"):
                try:
                    weights_only_load(io.BytesIO(archive.read(entry)), name=f"{path}/{entry}")
                except UnsafeFileError:
                    raise _refusal(path, f"its {entry} holds pickled objects", fix) from None


def load_model(
    cls,
    path: str | Path,
    objects: dict | None,
    env=None,
    device: str = "cpu",
    trust_pickle: bool = False,
    fix: str = "",
):
    """``cls.load(path)`` with ``objects`` (from :func:`save_model`) as custom_objects.

    Refuses (:class:`UnsafeFileError`) a ``data`` entry that still holds pickled objects,
    unless ``trust_pickle`` (then SB3 unpickles what ``objects`` does not replace)."""
    path = Path(path)
    data = _zip_data(path)
    if _entries_with(data, ":serialized:") and not trust_pickle:
        check_model_file(path, fix)  # raises, naming the entries
    if not isinstance(objects, dict | None):
        raise DamagedModelError(f"{path}: its model_objects must be an object of attributes")
    try:
        custom = {k: decode_attribute(v) for k, v in (objects or {}).items()}
    except _LOAD_ERRORS as err:
        raise DamagedModelError(f"{path}: its model_objects are damaged ({err})") from err
    missing = [k for k in _entries_with(data, MARKER) if k not in custom]
    if missing:
        raise DamagedModelError(f"{path}: model_objects lacks {', '.join(missing)}")
    try:
        return cls.load(path, env=env, device=device, custom_objects=custom)
    except pickle.UnpicklingError:
        raise _refusal(path, "a state dict in it holds pickled objects", fix) from None
    except _LOAD_ERRORS as err:  # SB3 checks little of what it loads: many types, one meaning
        raise DamagedModelError(
            f"{path}: does not load with its model_objects ({type(err).__name__}: {str(err)[:200]})"
        ) from err
