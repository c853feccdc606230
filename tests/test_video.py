"""Video input: files, image folders, stride/start/end/max, and clear errors."""

import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from framework.data.video import VideoSource, read_frames
from framework.core.errors import ConfigError, InputError

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _write_video(path: Path, n: int, size=(48, 32)) -> None:
    """Each frame is a flat grey level 10*i, so decoded frames identify themselves."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, size)
    assert writer.isOpened()
    for i in range(n):
        writer.write(np.full((size[1], size[0], 3), 10 * i, np.uint8))
    writer.release()


def _level(frame) -> int:
    return int(round(frame.image.mean() / 10))


def test_video_file_stride_start_end(tmp_path):
    path = tmp_path / "clip.avi"
    _write_video(path, 12)
    src = VideoSource(path, stride=3, start=1, end=11)
    frames = list(src)
    assert [f.index for f in frames] == [1, 4, 7, 10]
    assert [_level(f) for f in frames] == [1, 4, 7, 10]
    assert src.expected_frames == 4
    assert frames[0].image.dtype == np.uint8 and frames[0].image.shape == (32, 48, 3)
    assert frames[1].time_s == pytest.approx(0.4)
    assert len(read_frames(path, max_frames=5)) == 5


def test_image_folder_is_sorted_and_rgb(tmp_path):
    for i in (2, 0, 1):
        img = np.zeros((8, 8, 3), np.uint8)
        img[..., 2] = 100 + i  # BGR red channel
        cv2.imwrite(str(tmp_path / f"{i:03d}.png"), img)
    (tmp_path / "notes.txt").write_text("not an image")
    frames = read_frames(tmp_path)
    assert [f.index for f in frames] == [0, 1, 2]
    assert [int(f.image[0, 0, 0]) for f in frames] == [100, 101, 102]  # R first after BGR->RGB
    assert len(read_frames(tmp_path / "001.png")) == 1


def test_errors_name_the_source(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        VideoSource(tmp_path / "missing.mp4")
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"not a video at all")
    with pytest.raises(InputError, match="broken.mp4"):
        list(VideoSource(bad))
    with pytest.raises(InputError, match="no images"):
        VideoSource(tmp_path)
    (tmp_path / "x.txt").write_text("x")
    with pytest.raises(InputError, match="unknown file type"):
        VideoSource(tmp_path / "x.txt")
    with pytest.raises(ConfigError, match="stride"):
        VideoSource(tmp_path / "x.txt", stride=0)
    with pytest.raises(ConfigError, match="empty"):
        VideoSource("")


def test_zero_frames_after_start_fails(tmp_path):
    path = tmp_path / "short.avi"
    _write_video(path, 3)
    with pytest.raises(InputError, match="yielded no frames"):
        list(VideoSource(path, start=5))


def test_camera_that_cannot_open():
    with pytest.raises(InputError, match="camera 97"):
        VideoSource(97)


@pytest.mark.skipif(not (DATA / "single_face.mp4").exists(),
                    reason=f"real test clips not found in {DATA}")
def test_real_clip_reads_every_frame():
    src = VideoSource(DATA / "single_face.mp4", progress=True)
    frames = list(src)
    assert len(frames) == src.expected_frames == 72
    assert frames[0].image.shape == (360, 640, 3)
    assert src.fps == pytest.approx(30.0)


def test_a_video_that_ends_early_warns_with_both_counts(tmp_path):
    """A truncated file that still opens: its header announces 24 frames, 10 decode."""
    whole, cut = tmp_path / "whole.avi", tmp_path / "cut.avi"
    _write_video(whole, 24)
    data = whole.read_bytes()
    cut.write_bytes(data[:int(len(data) * 0.7)])
    with pytest.warns(UserWarning, match=r"cut.avi ended early: read (\d+) of the 24 frames"):
        frames = read_frames(cut)
    assert 0 < len(frames) < 24
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(read_frames(whole)) == 24
        assert len(read_frames(cut, max_frames=len(frames))) == len(frames)  # asked for no more


@pytest.mark.parametrize("layout", ["pipe", "pipe in a folder"])
def test_a_named_pipe_is_refused_not_waited_on(tmp_path, layout):
    """Issue 21.4: a FIFO as data.source / stream.source (or among a folder's images) hung the
    reader in open(); it is refused before it is opened."""
    import os
    import threading

    folder = tmp_path / "frames"
    folder.mkdir()
    fifo = folder / "clip.mp4" if layout == "pipe" else folder / "00001.png"
    os.mkfifo(fifo)
    source = fifo if layout == "pipe" else folder
    outcome = []

    def read():
        try:
            read_frames(source)
        except Exception as err:
            outcome.append(err)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    reader.join(timeout=20)
    if reader.is_alive():  # let the blocked open() return, then fail
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        pytest.fail(f"reading {source} hangs on the named pipe")
    assert len(outcome) == 1 and isinstance(outcome[0], InputError), outcome
    assert f"{fifo} is not a regular file" in str(outcome[0])
