"""Episode videos: the camera frame with the current subgoal, the recent window and the keyframe buffer."""

from __future__ import annotations

import bisect
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from robosteer.rollout.episode import EpisodeResult

THUMB = 60
PAD = 4
PANEL_W = 4 * (THUMB + PAD) + PAD
_BG = (30, 32, 38)
_FG = (230, 230, 230)
_DIM = (150, 150, 160)
_KEY = (250, 200, 60)


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow without FreeType
        return ImageFont.load_default()


def _thumb(img: np.ndarray) -> Image.Image:
    return Image.fromarray(img).resize((THUMB, THUMB), Image.BILINEAR)


def _grid(draw: ImageDraw.ImageDraw, canvas: Image.Image, x0: int, y0: int, title: str, frames: list, font) -> int:
    draw.text((x0, y0), title, fill=_DIM, font=font)
    y0 += 16
    for k in range(8):
        x = x0 + (k % 4) * (THUMB + PAD)
        y = y0 + (k // 4) * (THUMB + PAD)
        if k < len(frames):
            canvas.paste(_thumb(frames[k].image), (x, y))
            if frames[k].key:
                draw.rectangle([x - 1, y - 1, x + THUMB, y + THUMB], outline=_KEY, width=2)
            draw.text((x + 2, y + 1), str(k + 1), fill=_FG, font=font)
        else:
            draw.rectangle([x, y, x + THUMB - 1, y + THUMB - 1], outline=(60, 62, 70))
    return y0 + 2 * (THUMB + PAD)


def episode_frames(result: EpisodeResult, instruction: str = "") -> list[Image.Image]:
    """One annotated picture per recorded control step of a kept episode."""
    if result.video is None or result.frames is None:
        raise ValueError("episode was run without keep_frames=True")
    font, small = _font(13), _font(11)
    calls = result.calls
    starts = [c.t for c in calls]
    h = 256 + 96
    out = []
    for fr in result.video:
        k = bisect.bisect_right(starts, fr.t) - 1
        call = calls[k] if k >= 0 else None
        canvas = Image.new("RGB", (256 + PANEL_W, max(h, 2 * (16 + 2 * (THUMB + PAD)) + 8)), _BG)
        canvas.paste(Image.fromarray(fr.image), (0, 0))
        d = ImageDraw.Draw(canvas)
        y = 260
        d.text((4, y), f"{result.task}  seed {result.seed}  t={fr.t}" + ("  [video]" if fr.video else ""),
               fill=_FG, font=font)
        y += 18
        if call is not None:
            who = "oracle" if call.driver == "oracle" else "planner"
            d.text((4, y), f"{who}: {call.subgoal or '(no subgoal)'}", fill=_FG if call.valid else (240, 90, 90),
                   font=small)
            y += 15
        if fr.t >= result.steps:
            d.text((4, y), f"-> {result.status} ({result.reason}), progress {result.progress:.2f}",
                   fill=_KEY if result.success else (240, 120, 120), font=small)
        win = [result.frames[i] for i in (call.window if call else []) if i in result.frames]
        buf = [result.frames[i] for i in (call.keyframes if call else []) if i in result.frames]
        yy = _grid(d, canvas, 256 + PAD, 2, "recent window (gold: oracle keyframe)", win, small)
        _grid(d, canvas, 256 + PAD, yy + 4, "keyframe buffer", buf, small)
        out.append(canvas)
    return out


def write_gif(result: EpisodeResult, path: str | Path, fps: int = 20, hold_end: int = 20) -> Path:
    """An animated episode; the format follows the suffix: ``.gif``, or ``.webp`` (lossy, a tenth of the size,
    what the study reports use)."""
    pics = episode_frames(result)
    pics += [pics[-1]] * hold_end
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    extra = {"quality": 60, "method": 4} if path.suffix.lower() == ".webp" else {"optimize": False}
    pics[0].save(path, save_all=True, append_images=pics[1:], duration=int(1000 / fps), loop=0, **extra)
    return path
