"""MP4 recording of episodes: one file per camera, frames from the env's renderers."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import numpy as np

from evovla_sb3.fileio import atomic_write

CAMERAS = ("third_person", "wrist")


class EpisodeRecorder:
    """Collects both camera views each step and writes ``<stem>_<camera>.mp4`` on :meth:`save`.

    Args:
        out_dir: folder for the videos (created if missing).
        size: frame height and width (px); 16-aligned sizes avoid ffmpeg resizing.
        fps: playback rate; 20 matches the control rate.
    """

    def __init__(self, out_dir: str | Path, size: tuple[int, int] = (256, 256), fps: int = 20):
        self.out_dir, self.size, self.fps = Path(out_dir), size, fps
        self.frames: dict[str, list[np.ndarray]] = {c: [] for c in CAMERAS}

    def capture(self, env) -> None:
        """Render both cameras of one of our envs (any wrapper stack) at :attr:`size`."""
        base = env.unwrapped
        self.add({camera: base.render_camera(camera, self.size) for camera in CAMERAS})

    def add(self, frames: dict[str, np.ndarray]) -> None:
        """Append one frame per camera (``third_person``, ``wrist``), each ``(H, W, 3)`` uint8."""
        for camera in CAMERAS:
            self.frames[camera].append(np.asarray(frames[camera]))

    def clear(self) -> None:
        """Drop the frames collected so far."""
        for frames in self.frames.values():
            frames.clear()

    def save(self, stem: str) -> list[Path]:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        paths = []
        for camera, frames in self.frames.items():
            path = self.out_dir / f"{stem}_{camera}.mp4"
            # atomic: a kill while it is written leaves no truncated MP4 under its name
            atomic_write(
                path,
                lambda tmp, frames=frames: imageio.mimwrite(
                    tmp, frames, fps=self.fps, macro_block_size=16
                ),
                suffix=".mp4",
            )
            paths.append(path)
            frames.clear()
        return paths
