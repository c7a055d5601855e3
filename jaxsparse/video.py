"""Video input: decode a video file into uint8 frames for `jaxsparse.reconstruct` (needs `av`, extra `[video]`).

`load_video(path, stride, max_frames)` keeps every `stride`-th frame (upstream demos and π³ take a
video with a frame interval) and returns `[S, H, W, 3]` uint8 RGB plus one name per frame
(`<stem>_<index>.png`, the index of the frame in the video), which `reconstruct` accepts as an array.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from jaxsparse.images import ImageInputError, check_decode_budget

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
# Without --max-frames, a video that yields more frames than this is refused (memory and attention
# cost grow with the frame count); pass a larger stride or an explicit max_frames.
DEFAULT_FRAME_CAP = 300


class VideoInputError(ValueError):
    """A video input that cannot be used: missing, undecodable, no video stream, bad stride/cap."""


def is_video(path: str | os.PathLike) -> bool:
    """Whether `path` names a video file by its suffix (one of `VIDEO_SUFFIXES`)."""
    return Path(path).suffix.lower() in VIDEO_SUFFIXES


def load_video(path: str | os.PathLike, stride: int = 1, max_frames: int | None = None,
               frame_cap: int = DEFAULT_FRAME_CAP) -> tuple[np.ndarray, list[str]]:
    """Decode every `stride`-th frame of a video: (frames uint8 `[S, H, W, 3]` RGB, names).

    max_frames: keep at most this many frames (the first ones after striding); None: all, but a
    video that yields more than `frame_cap` frames is refused with a message naming the options.
    names: `<stem>_<index:06d>.png` with the frame's index in the video.
    Raises `VideoInputError` (a ValueError) for a missing or undecodable file, a file without a
    video stream, a bad stride or max_frames, or a video that yields no frame.
    """
    path = Path(path)
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise VideoInputError(f"stride: expected a positive integer (keep every stride-th frame), got {stride!r}")
    if max_frames is not None and (isinstance(max_frames, bool) or not isinstance(max_frames, (int, np.integer))
                                   or max_frames < 1):
        raise VideoInputError(f"max_frames: expected a positive integer or None, got {max_frames!r}")
    if not path.is_file():
        raise VideoInputError(f"video: {str(path)!r} does not exist or is not a file")
    try:
        import av
    except ImportError as error:
        raise ImportError("video input needs PyAV: pip install 'jaxsparse[video]'") from error

    frames: list[np.ndarray] = []
    indices: list[int] = []
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise VideoInputError(f"video: {str(path)!r} has no video stream")
            stream = container.streams.video[0]
            width, height = stream.codec_context.width, stream.codec_context.height
            kept = -(-int(stream.frames or 0) // stride) if stream.frames else None  # from the header, if it says
            limit = min(c for c in (kept, max_frames, None if max_frames else frame_cap + 1) if c is not None)
            try:
                check_decode_budget([(width, height)] * max(limit, 1), f"video {str(path)!r}")
            except ImageInputError as error:
                raise VideoInputError(str(error)) from None
            for index, frame in enumerate(container.decode(stream)):
                if index % stride:
                    continue
                if max_frames is not None and len(frames) >= max_frames:
                    break
                if max_frames is None and len(frames) >= frame_cap:
                    raise VideoInputError(
                        f"video: {str(path)!r} yields more than {frame_cap} frames at stride {stride}; pass a "
                        f"larger stride (--stride) or an explicit cap (--max-frames N, max_frames=N)"
                    )
                frames.append(frame.to_ndarray(format="rgb24"))
                indices.append(index)
    except VideoInputError:
        raise
    except (av.error.FFmpegError, OSError, ValueError) as error:
        raise VideoInputError(f"video: cannot decode {str(path)!r} ({error})") from error
    if not frames:
        raise VideoInputError(f"video: {str(path)!r} contains no decodable frame")
    stem = path.stem.replace(" ", "_")
    return np.stack(frames), [f"{stem}_{index:06d}.png" for index in indices]
