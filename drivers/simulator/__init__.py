"""A simulated Intel RealSense D415: warehouse scenes, a fast depth renderer and the D415's noise.

Used for the commissioning demo (``palletd run`` with ``source.kind =
"simulator"``), CI and accuracy evaluation, so it is a product part, not a test
helper: frames carry exact ground truth (``Frame.ground_truth``) in the format
``groundtruth.jsonl`` stores.

Layers, each usable alone:

- :mod:`.scene` — boxes and pallets in a ground frame (:class:`Scene`);
- :mod:`.render` — :func:`render_depth_mm`, the noise-free z-depth;
- :mod:`.noise` — :func:`apply_d415_noise`, float mm → uint16 as the D415 delivers;
- :mod:`.scenarios` — the named scenarios and their ground truth;
- :class:`SimulatedD415` — all of it as a :class:`~drivers.base.DepthSource`.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from appliance.geometry import Intrinsics, Mount, d415_intrinsics
from drivers.base import DepthSource, Frame, SourceError, StopKind
from drivers.folder import FolderWriter
from drivers.simulator.noise import apply_d415_noise, depth_rms_mm, quantise, shadow_band_px
from drivers.simulator.render import render_depth_mm
from drivers.simulator.scenarios import SEQUENCES, ScenarioPlayer, Shot, ground_truth
from drivers.simulator.scene import PlacedPallet, Scene, SceneBox

__all__ = [
    "SEQUENCES", "PlacedPallet", "Scene", "SceneBox", "SimulatedD415", "apply_d415_noise", "depth_rms_mm",
    "render_depth_mm", "shadow_band_px", "write_recording",
]

DEPTH_SCALE_M = 0.001


class SimulatedD415(DepthSource):
    """Frames of a named scenario as a D415 at ``width``×``height`` would deliver them.

    Frame ``i`` is a pure function of (scenario, seed, i, resolution, fps,
    noise), so runs are reproducible and a recording can be regenerated.
    ``n_frames=None`` streams without end; ``realtime=True`` paces frames at
    ``fps`` (for ``palletd run``), otherwise they come as fast as they render.
    ``noise=False`` gives the exact render quantised to 1 mm (no noise,
    shadows, dropouts or flying pixels) for checks of geometry alone.
    """

    def __init__(self, scenario: str = "floor", seed: int = 0, width: int = 848, height: int = 480,
                 n_frames: int | None = None, fps: float = 30.0, noise: bool = True, realtime: bool = False) -> None:
        super().__init__()
        if n_frames is not None and n_frames < 0:
            raise SourceError(f"simulator: n_frames must be >= 0, got {n_frames}")
        if not fps > 0:
            raise SourceError(f"simulator: fps must be > 0, got {fps}")
        try:
            self._intr = d415_intrinsics(width, height)
            self._player = ScenarioPlayer(scenario, seed, self._intr, fps)
        except ValueError as exc:
            raise SourceError(f"simulator: {exc}") from None
        self.scenario, self.seed, self.n_frames, self.fps = scenario, int(seed), n_frames, float(fps)
        self.noise, self.realtime = noise, realtime
        self.name = f"simulator {scenario} seed {seed}"
        self._index = 0
        self._opened = False                 # read() opens a fresh source itself, never a closed one
        self._t0 = 0.0
        self._cache: tuple[tuple, np.ndarray] | None = None
        self._mount: Mount = self._player.shot(0).mount

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intr

    @property
    def mount(self) -> Mount:
        """The mount of the frame read last (single-shot scenarios draw one per frame; each Frame has its own)."""
        return self._mount

    def open(self) -> None:
        self._index = 0
        self._opened = True
        self.stop_reason = None
        self._t0 = time.monotonic()

    def render(self, shot: Shot) -> np.ndarray:
        """Noise-free depth of a shot, reusing the last render while the camera and scene stand still."""
        if self._cache is not None and self._cache[0] == shot.key:
            return self._cache[1]
        depth = render_depth_mm(shot.scene, self._intr, shot.mount)
        self._cache = (shot.key, depth)
        return depth

    def frame(self, index: int) -> Frame:
        """Frame ``index`` of this stream (also usable out of order)."""
        shot = self._player.shot(index)
        depth = self.render(shot)
        if self.noise:
            raw = apply_d415_noise(depth, self._intr, self._player.noise_rng(index))
        else:
            raw = quantise(depth, self._intr.fx)
        t_ms = index * 1000.0 / self.fps
        gt = ground_truth(shot, self._intr, self.scenario, t_ms)
        return Frame(depth=raw, depth_scale_m=DEPTH_SCALE_M, intrinsics=self._intr, timestamp_ms=t_ms,
                     frame_number=index, mount=shot.mount, ground_truth=gt,
                     odometry=self._player.odometry(index))

    def read(self) -> Frame | None:
        if not self._opened and self.stop_reason is None:
            self.open()
        if self.stop_reason is not None:
            return None
        if self.n_frames is not None and self._index >= self.n_frames:
            self._stop(StopKind.END_OF_STREAM, f"{self.name}: end of simulation ({self.n_frames} frames)")
            return None
        if self.realtime:
            wait = self._t0 + self._index / self.fps - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        frame = self.frame(self._index)
        self._mount = frame.mount or self._mount
        self._index += 1
        return frame

    def close(self) -> None:
        super().close()


def write_recording(scenario: str, frames: int, seed: int, out_dir: str | Path, width: int = 848, height: int = 480,
                    noise: bool = True, fps: float = 30.0) -> int:
    """Simulate ``frames`` frames into a recording folder (camera.json, depth/NNNNNN.png, groundtruth.jsonl).

    camera.json carries frame 0's mount; frames of single-shot scenarios each
    have their own, which the ground truth of every frame records.
    Returns the number of frames written.
    """
    src = SimulatedD415(scenario, seed, width, height, n_frames=frames, fps=fps, noise=noise)
    writer: FolderWriter | None = None
    with src:
        try:
            for frame in src:
                if writer is None:
                    writer = FolderWriter(out_dir, src.intrinsics, DEPTH_SCALE_M, mount=frame.mount, fps=fps)
                writer.write(frame)
        finally:
            if writer is not None:
                writer.close()
    return writer.count if writer is not None else 0
