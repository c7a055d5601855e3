"""Video input: decoding with a stride and a frame cap, and specific errors for bad videos."""

from __future__ import annotations

import numpy as np
import pytest

from jaxsparse import video

av = pytest.importorskip("av", reason="PyAV (test / video extra) decodes and, here, writes the test video")


def _write_video(path, frames: int = 12, height: int = 48, width: int = 64) -> None:
    """Frame k is a flat grey of level 20 k (so a decoded frame tells its index)."""
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        context = stream.codec_context
        context.width, context.height, context.pix_fmt = width, height, "yuv420p"
        for k in range(frames):
            image = np.full((height, width, 3), 20 * k, np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(image, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "walk around.mp4"
    _write_video(path)
    return path


def test_video_stride_and_max_frames(clip):
    frames, names = video.load_video(clip, stride=3)
    assert frames.shape == (4, 48, 64, 3) and frames.dtype == np.uint8
    assert names == ["walk_around_000000.png", "walk_around_000003.png", "walk_around_000006.png",
                     "walk_around_000009.png"]
    np.testing.assert_allclose(frames.reshape(4, -1).mean(axis=1), [0, 60, 120, 180], atol=3)
    frames, names = video.load_video(clip, stride=2, max_frames=2)
    assert names == ["walk_around_000000.png", "walk_around_000002.png"] and len(frames) == 2
    assert len(video.load_video(clip)[0]) == 12
    assert video.is_video(clip) and video.is_video("A.MOV") and not video.is_video("a.png")


def test_video_frame_cap_message(clip):
    with pytest.raises(video.VideoInputError, match=r"more than 5 frames at stride 1; pass a larger stride "
                                                    r"\(--stride\) or an explicit cap \(--max-frames"):
        video.load_video(clip, frame_cap=5)
    assert len(video.load_video(clip, max_frames=8, frame_cap=5)[0]) == 8  # an explicit cap wins


def test_video_refuses_what_would_not_decode_in_memory(clip, monkeypatch):
    from jaxsparse import images, resources

    frame = 64 * 48 * images.DECODED_BYTES_PER_PIXEL
    monkeypatch.setattr(resources, "host_available_bytes", lambda: int(1.5 * frame))  # 0.9 x: one frame, not two
    with pytest.raises(video.VideoInputError, match=r"video .*: decoding \d+ frames \(up to 64x48\) needs about"):
        video.load_video(clip)
    assert len(video.load_video(clip, max_frames=1)[0]) == 1


def test_video_bad_inputs(tmp_path):
    with pytest.raises(video.VideoInputError, match="does not exist"):
        video.load_video(tmp_path / "missing.mp4")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"definitely not a video" * 50)
    with pytest.raises(video.VideoInputError, match="video: cannot decode"):
        video.load_video(junk)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(video.VideoInputError, match="stride: expected a positive integer"):
            video.load_video(junk, stride=bad)
    with pytest.raises(video.VideoInputError, match="max_frames: expected a positive integer"):
        video.load_video(junk, max_frames=0)
    audio = tmp_path / "tone.wav"
    with av.open(str(audio), "w") as container:
        stream = container.add_stream("pcm_s16le", rate=8000)
        frame = av.AudioFrame.from_ndarray(np.zeros((1, 800), np.int16), format="s16", layout="mono")
        frame.sample_rate = 8000
        for packet in stream.encode(frame):
            container.mux(packet)
    with pytest.raises(video.VideoInputError, match="has no video stream"):
        video.load_video(audio)
