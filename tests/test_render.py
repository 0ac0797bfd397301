"""Frames from each environment family's renderer, captioned, written as GIF/MP4/PNG."""

from __future__ import annotations

import numpy as np
import pytest

from plcql_ray import render
from plcql_ray.core.config import ConfigError
from plcql_ray.envs import get_task


def _first_legal(obs, legal):
    return np.array([np.flatnonzero(lg)[0] for lg in legal])


def test_smax_draws_its_units_one_frame_per_step():
    pytest.importorskip("jaxmarl")
    calls = []

    def act(obs, legal):
        calls.append(1)
        return _first_legal(obs, legal)

    frames, returns = render.play(get_task("smax/2s3z"), act, 1, seed=0, max_steps=12)
    assert 1 < len(calls) <= 12
    assert len(frames) == len(calls) + 1 and frames[0].shape == (480, 480, 3)
    assert frames[0].dtype == np.uint8
    # allies blue and enemies red are drawn
    px = frames[0].reshape(-1, 3).astype(int)
    assert ((px[:, 2] > 150) & (px[:, 0] < 80)).any() and ((px[:, 0] > 150) & (px[:, 2] < 80)).any()
    assert not np.array_equal(frames[0][40:], frames[-1][40:])  # the units moved


def test_caption_keeps_the_frame_size_and_marks_it():
    f = np.full((100, 120, 3), 200, np.uint8)
    c = render.caption(f, "step 3  return 1.50")
    assert c.shape == f.shape and (c[:10, :20] < 100).any() and (c[60:] == 200).all()


def test_a_task_without_a_renderer_says_so():
    with pytest.raises(render.NotRenderable, match=r"^task toy/par-coverage: cannot render"):
        render.render_env(get_task("toy/par-coverage"))


@pytest.mark.parametrize(
    "name, expected",
    [
        ("x.avi", "unknown format '.avi'"),
        ("x", r"unknown format '\(none\)'"),
        ("nodir/x.gif", "no such directory"),
    ],
)
def test_render_targets_are_checked_first(name, expected, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=expected):
        render.check_target(name)


def test_gif_png_and_mp4_are_written_whole(tmp_path):
    from PIL import Image

    frames = [np.full((64, 48, 3), 10 * i, np.uint8) for i in range(7)]
    render.write(frames, tmp_path / "a.gif")
    with Image.open(tmp_path / "a.gif") as im:
        assert (im.n_frames, im.size) == (7, (48, 64))
    render.write(frames, tmp_path / "a.png")
    with Image.open(tmp_path / "a.png") as im:
        assert im.height == render.STRIP_HEIGHT and im.width > 4 * render.STRIP_HEIGHT * 0.75
    pytest.importorskip("imageio_ffmpeg")
    import imageio.v3 as iio

    render.write(frames, tmp_path / "a.mp4")
    assert iio.imread(tmp_path / "a.mp4").shape == (7, 64, 48, 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif", "a.mp4", "a.png"]
