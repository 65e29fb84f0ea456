"""MP4 video for LeRobot datasets through PyAV: an appending encoder and a timestamp decoder.

A LeRobot v3.0 video file holds many episodes one after another; an episode's frame at
``timestamp`` (seconds from its start) is the file's frame at ``from_timestamp + timestamp``.
"""
from __future__ import annotations

import dataclasses
import fractions
import pathlib
from typing import Optional

import numpy as np


class VideoDecodeError(ValueError):
    """A video that cannot be opened or decoded, or lacks a frame asked for (the message says which)."""


@dataclasses.dataclass(frozen=True)
class VideoOptions:
    """How camera frames are encoded.

    The default (H.264 in 4:4:4 at crf 0, an all-but-lossless stream: decoded RGB within about
    2/255 of the input) keeps a LeRobot export training like the lossless RLDS one. For files a
    browser plays (the LeRobot dataset visualizer) use ``pix_fmt='yuv420p'`` (even image sizes)
    and a crf of 18-30; LeRobot's own default is ``codec='libsvtav1', pix_fmt='yuv420p', crf=30``.
    ``gop``: frames between keyframes (LeRobot's 2: fast random access).
    """

    codec: str = "libx264"
    pix_fmt: str = "yuv444p"
    crf: Optional[int] = 0
    gop: int = 2
    preset: Optional[str] = None

    def codec_options(self) -> dict:
        out = {"g": str(int(self.gop))}
        if self.crf is not None:
            out["crf"] = str(int(self.crf))
        if self.preset:
            out["preset"] = str(self.preset)
        return out


class VideoFileWriter:
    """One mp4 file; ``append`` adds an episode's frames after the ones already written.

    frames: u8[T, H, W, 3] RGB at ``fps``; frame ``i`` of the file is at ``i / fps`` seconds.
    """

    def __init__(self, path, fps: int, hw: tuple, options: VideoOptions = VideoOptions()):
        import av

        self.path = pathlib.Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.fps = int(fps)
        self.hw = (int(hw[0]), int(hw[1]))
        self.frames = 0
        self._container = av.open(str(self.path), "w")
        try:
            self._stream = self._container.add_stream(options.codec, rate=self.fps, options=options.codec_options())
            self._stream.height, self._stream.width = self.hw
            self._stream.pix_fmt = options.pix_fmt
        except Exception:
            self._container.close()
            raise
        self._time_base = fractions.Fraction(1, self.fps)

    def append(self, frames: np.ndarray) -> tuple:
        """Encodes frames u8[T, H, W, 3]; returns the episode's (from_timestamp, to_timestamp)."""
        import av

        frames = np.asarray(frames)
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[1:] != (*self.hw, 3):
            raise ValueError(f"{self.path}: frames must be u8[T, {self.hw[0]}, {self.hw[1]}, 3], "
                             f"got {frames.dtype}{list(frames.shape)}")
        start = self.frames
        for image in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts = self.frames
            frame.time_base = self._time_base
            for packet in self._stream.encode(frame):
                self._container.mux(packet)
            self.frames += 1
        return start / self.fps, self.frames / self.fps

    def size_bytes(self) -> int:
        return self.path.stat().st_size if self.path.exists() else 0

    def close(self) -> None:
        if self._container is None:
            return
        try:
            for packet in self._stream.encode():  # flush the encoder's delayed frames
                self._container.mux(packet)
        finally:
            self._container.close()
            self._container = None


def video_info(path) -> dict:
    """The ``info`` entry LeRobot keeps per video feature in ``meta/info.json`` (its ``get_video_info``)."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        codec = stream.codec_context.codec
        return {"video.height": stream.height, "video.width": stream.width,
                "video.codec": getattr(codec, "canonical_name", codec.name),
                "video.pix_fmt": stream.pix_fmt, "video.is_depth_map": False,
                "video.fps": int(stream.base_rate) if stream.base_rate else None, "video.channels": 3,
                "has_audio": bool(container.streams.audio)}


def decode_frames(path, timestamps: np.ndarray, *, fps: float) -> np.ndarray:
    """The frames of ``path`` nearest to ``timestamps`` f64[T] (seconds) -> u8[T, H, W, 3] RGB.

    Seeks to the keyframe before the first timestamp and decodes forward to the last. A frame
    counts when it lies within a quarter frame period of its timestamp (LeRobot checks 1e-4 s;
    this is looser, never ambiguous). Raises ``VideoDecodeError`` when the file is unreadable or
    a timestamp has no frame.
    """
    import av

    timestamps = np.asarray(timestamps, np.float64)
    tol = 0.25 / float(fps)
    first, last = float(timestamps.min()), float(timestamps.max())
    times, images = [], []
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise VideoDecodeError(f"{path} has no video stream")
            stream = container.streams.video[0]
            if first > tol and stream.time_base:
                container.seek(int((first - tol) / stream.time_base), stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                t = frame.time
                if t is None or t < first - tol:
                    continue
                if t > last + tol:
                    break
                times.append(t)
                images.append(frame.to_ndarray(format="rgb24"))
    except av.error.FFmpegError as error:
        raise VideoDecodeError(f"cannot decode video {path}: {error}") from None
    if not images:
        raise VideoDecodeError(f"video {path} has no frame between {first:.4f} s and {last:.4f} s")
    times = np.asarray(times)
    nearest = np.abs(times[None, :] - timestamps[:, None]).argmin(axis=1)
    off = np.abs(times[nearest] - timestamps)
    if (off > tol).any():
        bad = int(np.argmax(off > tol))
        raise VideoDecodeError(f"video {path} has no frame at {timestamps[bad]:.4f} s "
                               f"(nearest {times[nearest[bad]]:.4f} s; "
                               f"decoded {len(times)} frames in [{times.min():.4f}, {times.max():.4f}] s)")
    return np.stack([images[i] for i in nearest])
