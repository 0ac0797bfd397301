"""Watching episodes: frames from the task's own renderer, captioned, to a GIF or MP4.

MPE draws through mpe2's ``rgb_array`` mode (pygame, off screen), MaMuJoCo through
MuJoCo's offscreen renderer (headless through EGL: ``MUJOCO_GL=egl`` with Mesa's EGL,
``make render-deps`` installs it where it is missing). A GIF needs only Pillow (with
matplotlib); an MP4 needs the ``[render]`` extra (imageio with imageio-ffmpeg, whose
ffmpeg ships inside the wheel). Each frame carries the step and the return so far, and
an episode gives one frame per step plus the first.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from plcql_ray.core.config import ConfigError

FORMATS = (".gif", ".mp4", ".png")  # .png: a strip of a few frames (a picture for a page)
STRIP_FRAMES, STRIP_HEIGHT = 5, 280


class NotRenderable(ConfigError):
    """The task has no renderer (said in one line)."""


def check_target(path: str | Path) -> Path:
    """The output file's format is one we write, and what it needs is installed (before
    any episode is played)."""
    path = Path(path)
    if path.suffix.lower() not in FORMATS:
        raise ConfigError(
            f"--render {path}: unknown format {path.suffix or '(none)'!r}; "
            f"expected one of {', '.join(FORMATS)}"
        )
    if path.suffix.lower() == ".mp4":
        import importlib.util

        if (
            importlib.util.find_spec("imageio") is None
            or importlib.util.find_spec("imageio_ffmpeg") is None
        ):
            raise ConfigError(
                f"--render {path}: an MP4 needs imageio and imageio-ffmpeg "
                "(pip install 'plcql_ray[render]'); a .gif needs nothing more"
            )
    if path.parent and not path.parent.exists():
        raise ConfigError(f"--render {path}: no such directory {path.parent}")
    return path


def render_env(task):
    """The task's environment in ``rgb_array`` mode, or NotRenderable."""
    try:
        env = task.make_env(render_mode="rgb_array")
    except TypeError:
        env = None
    if env is None:
        raise NotRenderable(
            f"task {task.spec.task_id}: cannot render (its environment has no rgb_array renderer)"
        )
    return env


def caption(frame: np.ndarray, text: str) -> np.ndarray:
    """``text`` in a dark band at the top left of the frame (the frame keeps its size)."""
    from PIL import Image, ImageDraw, ImageFont

    img = Image.fromarray(np.ascontiguousarray(frame[..., :3]).astype(np.uint8))
    draw = ImageDraw.Draw(img)
    size = max(12, img.height // 32)
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        font = ImageFont.load_default()
    box = draw.textbbox((6, 4), text, font=font)
    draw.rectangle((0, 0, box[2] + 6, box[3] + 4), fill=(0, 0, 0))
    draw.text((6, 4), text, fill=(255, 255, 255), font=font)
    return np.asarray(img)


def play(
    task, act: Callable, episodes: int, seed: int, label: str = "", max_steps: int | None = None
) -> tuple[list[np.ndarray], list[float]]:
    """Frames of ``episodes`` episodes from ``seed`` (the first reset seeded, as
    evaluation does, so they are the evaluation's first episodes), each captioned with
    ``label``, the episode, the step and the return so far; and each episode's return
    (of the steps played). ``act(obs (n, O), legal)`` gives the learners' padded
    actions; ``max_steps`` ends each recorded episode early."""
    from plcql_ray.behaviour.store import shipped_opponent
    from plcql_ray.envs.rollout import TaskEnv

    env = render_env(task)
    opponent = shipped_opponent(task) if task.opponent_ids else None
    tenv = TaskEnv(task, opponent=opponent, env=env)
    frames: list[np.ndarray] = []
    returns: list[float] = []
    try:
        for e in range(episodes):
            tenv.reset(seed=seed if e == 0 else None)
            ret, t = 0.0, 0
            head = f"{label}episode {e + 1}/{episodes}  " if episodes > 1 else label
            frames.append(caption(_frame(env), f"{head}step 0  return 0.00"))
            while True:
                step = tenv.step(act(tenv.observe(), tenv.legal()))
                t += 1
                ret += float(step.team_reward)
                frames.append(caption(_frame(env), f"{head}step {t}  return {ret:.2f}"))
                if step.done or (max_steps is not None and t >= max_steps):
                    break
            returns.append(ret)
    finally:
        tenv.close()
    return frames, returns


def _frame(env) -> np.ndarray:
    f = env.render()
    if f is None:
        raise NotRenderable("the environment rendered no frame (rgb_array mode)")
    return np.asarray(f)


def write(frames: list[np.ndarray], path: str | Path, fps: int = 10) -> Path:
    """A GIF (Pillow) or MP4 (imageio-ffmpeg) of the frames, or a PNG strip of
    ``STRIP_FRAMES`` evenly spaced ones, written atomically."""
    path = check_target(path)
    tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
    try:
        if path.suffix.lower() == ".png":
            from PIL import Image

            pick = np.linspace(0, len(frames) - 1, min(STRIP_FRAMES, len(frames)))
            imgs = [Image.fromarray(frames[int(round(i))]) for i in pick]
            imgs = [
                im.resize((round(im.width * STRIP_HEIGHT / im.height), STRIP_HEIGHT), Image.LANCZOS)
                for im in imgs
            ]
            strip = Image.new(
                "RGB",
                (sum(im.width for im in imgs) + 4 * (len(imgs) - 1), STRIP_HEIGHT),
                (90, 90, 90),
            )
            x = 0
            for im in imgs:
                strip.paste(im, (x, 0))
                x += im.width + 4
            strip.save(tmp, format="PNG", optimize=True)
        elif path.suffix.lower() == ".gif":
            from PIL import Image

            imgs = [Image.fromarray(f) for f in frames]
            imgs[0].save(
                tmp,
                save_all=True,
                append_images=imgs[1:],
                loop=0,
                duration=max(1, round(1000 / fps)),
                optimize=False,
            )
        else:
            import imageio.v2 as imageio

            with imageio.get_writer(
                tmp,
                fps=fps,
                codec="libx264",
                quality=7,
                macro_block_size=1,
                ffmpeg_log_level="error",
            ) as w:
                for f in frames:
                    w.append_data(f)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def replay_dataset(path: str, episode: int) -> tuple[list[np.ndarray], float]:
    """Frames of the dataset's episode ``episode`` (0-based, in collection order),
    replayed in the task's environment: the episodes before it are stepped with their
    logged actions from the collection's seed, so the environment reaches the same
    start, then the episode is played with its logged actions and drawn. Works for
    datasets that ``data collect``/``build`` made with these environment versions; each
    replayed observation is checked against the data's, and a mismatch is said in one
    line."""
    from plcql_ray.behaviour.store import shipped_opponent
    from plcql_ray.data.reader import load_arrays, load_card
    from plcql_ray.envs import get_task, is_registered
    from plcql_ray.envs.rollout import TaskEnv

    card = load_card(path)
    if not is_registered(card.task):
        raise NotRenderable(f"{path}: task {card.task!r} is not a registered environment")
    if card.seed is None:
        raise NotRenderable(
            f"{path}: the card records no collection seed (a converted "
            "dataset): its episodes cannot be replayed in the environment"
        )
    if not 0 <= episode < card.episodes:
        raise ConfigError(f"--episode {episode}: the dataset has episodes 0..{card.episodes - 1}")
    cols = load_arrays(path, ["episode_id", "obs", "actions", "reward"])
    ids = cols["episode_id"]
    order = np.unique(ids)  # collection order
    task = get_task(card.task)
    env = render_env(task)
    tenv = TaskEnv(task, opponent=shipped_opponent(task) if task.opponent_ids else None, env=env)
    frames: list[np.ndarray] = []
    ret = 0.0
    try:
        for e in range(episode + 1):
            rows = np.flatnonzero(ids == order[e])
            tenv.reset(seed=card.seed if e == 0 else None)
            label = f"{card.task} {card.quality}  episode {episode}  "
            if e == episode:
                frames.append(caption(_frame(env), f"{label}step 0  return 0.00"))
            for t, r in enumerate(rows):
                if e == episode and not np.allclose(
                    tenv.observe(), cols["obs"][r], atol=1e-4, rtol=1e-4
                ):
                    raise NotRenderable(
                        f"{path}: episode {episode} does not replay (the environment's "
                        f"observation differs from the data's at step {t}); the data was not "
                        "collected with these environment versions and seed"
                    )
                tenv.step(cols["actions"][r])
                if e == episode:
                    ret += float(cols["reward"][r])
                    frames.append(caption(_frame(env), f"{label}step {t + 1}  return {ret:.2f}"))
    finally:
        tenv.close()
    return frames, ret
