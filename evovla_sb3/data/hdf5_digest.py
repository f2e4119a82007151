"""Per-episode digests of a Minari HDF5 file; also a script that prints them as one JSON line.

A Minari dataset keeps every episode in one HDF5 file, as the group ``episode_<i>`` (its
attributes ``id``, ``seed``, ``total_steps`` and its datasets: observations, actions, rewards,
flags, infos). :func:`episode_digests` hashes, per episode, every attribute and every dataset's
name, dtype, shape and stored values (an image's JPEG bytes as stored, not the decoded pixels),
in sorted order: what a loader reads of that episode and nothing else, so a digest changes when
the episode's data does and names the episode that is corrupted.

A corrupted HDF5 file can crash the process that opens it, so a folder whose file no longer
matches its checksum has its episodes checked in a child process running this file as a script
(:func:`evovla_sb3.data.checksums.episode_digests_isolated`): it imports nothing of the
package (the child runs this file by its path, with neither its folder nor the working
directory on ``sys.path``), only h5py and numpy, and prints ``{"episodes": {"0": "<sha256>",
...}, "errors": {"3": "..."}, "error": null}``; ``error`` is set when the file cannot be opened
at all.
"""

from __future__ import annotations

import hashlib
import json
import re
import sys

EPISODE = re.compile(r"episode_(\d+)")


def _put(digest, data: bytes) -> None:
    """Length-prefixed, so no two different sequences of items hash alike."""
    digest.update(len(data).to_bytes(8, "little"))
    digest.update(data)


def _put_value(digest, value) -> None:
    import numpy as np

    if isinstance(value, str):
        _put(digest, b"s" + value.encode("utf-8", "surrogatepass"))
    elif isinstance(value, bytes):
        _put(digest, b"b" + value)
    else:
        array = np.asarray(value)
        if array.dtype == object:
            _put(digest, b"o" + repr(array.shape).encode())
            for item in array.ravel():
                _put_value(digest, item)
            return
        _put(digest, b"a" + array.dtype.str.encode() + repr(array.shape).encode())
        _put(digest, np.ascontiguousarray(array).tobytes())


def _put_node(digest, node) -> None:
    import h5py

    for key in sorted(node.attrs):
        _put(digest, b"@" + key.encode())
        _put_value(digest, node.attrs[key])
    if isinstance(node, h5py.Dataset):
        _put(digest, b"=" + node.dtype.str.encode() + repr(node.shape).encode())
        _put_value(digest, node[()])
        return
    for name in sorted(node):
        _put(digest, b"/" + name.encode())
        _put_node(digest, node[name])
    _put(digest, b".")


def describe_error(err: Exception) -> str:
    """One line: the exception's type and message, whitespace collapsed, at most 300 chars."""
    return " ".join(f"{type(err).__name__}: {err}".split())[:300]


def episode_digest(group) -> str:
    """SHA-256 (hex) of one episode group of an open h5py file."""
    digest = hashlib.sha256()
    _put_node(digest, group)
    return digest.hexdigest()


def episode_digests(path: str) -> dict:
    """Per-episode digests of the Minari HDF5 file ``path``: ``{"episodes": {index: digest},
    "errors": {index: message}, "error": message or None}`` (``error``: the file does not open
    or list its episodes; an episode whose data cannot be read is in ``errors``)."""
    import h5py

    out: dict = {"episodes": {}, "errors": {}, "error": None}
    try:
        file = h5py.File(path, "r")
    except Exception as err:  # any reader failure is a finding, not a crash
        out["error"] = describe_error(err)
        return out
    with file:
        try:
            names = [n for n in file if EPISODE.fullmatch(n)]
        except Exception as err:
            out["error"] = describe_error(err)
            return out
        for name in sorted(names, key=lambda n: int(EPISODE.fullmatch(n).group(1))):
            index = str(int(EPISODE.fullmatch(name).group(1)))
            try:
                out["episodes"][index] = episode_digest(file[name])
            except Exception as err:
                out["errors"][index] = describe_error(err)
    return out


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python hdf5_digest.py FILE", file=sys.stderr)
        return 2
    print(json.dumps(episode_digests(argv[0])))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
