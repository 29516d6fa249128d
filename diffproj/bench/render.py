"""``diffproj render``: film one highway-env episode with the planner's trajectories drawn in.

Each planning step gives one frame: highway-env's own picture of the road at that moment
(before the command is applied), with a subsample of the candidate batch (thin, faded), the
chosen trajectory (bold) and a label (planner, step, time, ego speed) drawn over it. The
trajectories are the planner's 15 s plans in world coordinates, so they run off the right
edge of the 180 m wide picture at speed.

GIF frames are kept in memory as palette images (one byte per pixel: 270 kB per 900 x 300
frame); MP4 frames are streamed to an ``ffmpeg`` process as they are made.
"""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from ..io import atomic_write_bytes

CANDIDATE_COLOUR = (255, 190, 60, 110)  # RGBA: faded orange
CHOSEN_COLOUR = (255, 40, 255, 255)  # bright magenta (highway-env draws crashed cars red)
CHOSEN_OUTLINE = (0, 0, 0, 160)
LABEL_BACKGROUND = (0, 0, 0, 150)
LABEL_COLOUR = (255, 255, 255, 255)


def find_ffmpeg() -> str | None:
    """Path of an ffmpeg executable (matplotlib's ``animation.ffmpeg_path``, PATH, or
    imageio-ffmpeg's bundled binary), or None."""
    import matplotlib

    found = shutil.which(str(matplotlib.rcParams["animation.ffmpeg_path"])) or shutil.which("ffmpeg")
    if found:
        return found
    try:
        import imageio_ffmpeg
    except ImportError:
        return None
    try:
        return imageio_ffmpeg.get_ffmpeg_exe()
    except RuntimeError:
        return None


def _font(size: int = 14):
    try:
        return ImageFont.load_default(size=size)
    except (ImportError, TypeError, OSError):  # Pillow without FreeType: the bitmap font
        return ImageFont.load_default()


def _subsample(candidates: np.ndarray | None, max_candidates: int) -> np.ndarray | None:
    if candidates is None or max_candidates <= 0:
        return None
    candidates = np.asarray(candidates, dtype=np.float64)
    if candidates.ndim != 2 or candidates.shape[0] == 0:
        return None
    if candidates.shape[0] > max_candidates:  # evenly spread over the batch, deterministic
        idx = np.unique(np.linspace(0, candidates.shape[0] - 1, max_candidates).round().astype(int))
        candidates = candidates[idx]
    return candidates


class _Annotator:
    """Turns (env, observed, plan) into an annotated RGB frame."""

    def __init__(self, planner, sim, max_candidates: int) -> None:
        self.label_name = getattr(planner, "name", type(planner).__name__)
        self.basis_config = planner.config.basis
        self.sim = sim
        self.max_candidates = int(max_candidates)
        self.font = _font()
        self.step = 0

    def _pixels(self, surface, rel: np.ndarray, origin_world: np.ndarray) -> np.ndarray:
        """(..., num, 2) ego-relative metres -> pixel coordinates (as ``WorldSurface.pos2pix``)."""
        world = rel + origin_world
        return np.trunc((world - np.asarray(surface.origin, dtype=np.float64)) * float(surface.scaling))

    def __call__(self, env, observed, plan, command=None) -> Image.Image:
        from ..planner import positions

        frame = env.render()  # the state the plan was made for (on_step runs before env.step)
        base = env.unwrapped
        base.enable_auto_render = False  # highway-env would re-render (and discard) mid-step frames
        surface = base.viewer.sim_surface
        image = Image.fromarray(np.asarray(frame, dtype=np.uint8)).convert("RGBA")
        overlay = Image.new("RGBA", image.size, (0, 0, 0, 0))
        draw = ImageDraw.Draw(overlay)
        ego = np.asarray(observed.ego_position, dtype=np.float64)
        if plan is not None:
            candidates = _subsample(plan.candidates, self.max_candidates)
            if candidates is not None:
                pix = self._pixels(surface, np.asarray(positions(candidates, self.basis_config), np.float64), ego)
                for line in pix:
                    if np.all(np.isfinite(line)):
                        draw.line([tuple(p) for p in line.tolist()], fill=CANDIDATE_COLOUR, width=1)
        image = Image.alpha_composite(image, overlay)
        draw = ImageDraw.Draw(image)
        if plan is not None:
            chosen = self._pixels(surface, np.asarray(positions(np.asarray(plan.xi, np.float64), self.basis_config),
                                                      np.float64), ego)
            if np.all(np.isfinite(chosen)):
                points = [tuple(p) for p in chosen.tolist()]
                draw.line(points, fill=CHOSEN_OUTLINE, width=5, joint="curve")
                draw.line(points, fill=CHOSEN_COLOUR, width=3, joint="curve")
        speed = float(base.vehicle.speed)
        text = (f"{self.label_name}  step {self.step + 1}/{self.sim.steps}  t={self.step * self.sim.dt:.1f} s  "
                f"v={speed:.1f} m/s")
        if plan is None and command is not None:
            text += "  braking straight (fallback)"
        box = draw.textbbox((6, 4), text, font=self.font)
        label = Image.new("RGBA", image.size, (0, 0, 0, 0))
        ImageDraw.Draw(label).rectangle((box[0] - 4, box[1] - 3, box[2] + 4, box[3] + 3), fill=LABEL_BACKGROUND)
        image = Image.alpha_composite(image, label)
        ImageDraw.Draw(image).text((6, 4), text, font=self.font, fill=LABEL_COLOUR)
        self.step += 1
        return image.convert("RGB")


class _Mp4Sink:
    """Raw RGB frames piped to ffmpeg, written to a temporary file renamed on success."""

    def __init__(self, ffmpeg: str, out_path: Path, fps: float) -> None:
        self.ffmpeg, self.out_path, self.fps = ffmpeg, out_path, fps
        self.proc: subprocess.Popen | None = None
        self.tmp: str | None = None
        self.size: tuple[int, int] | None = None
        self.log = None  # ffmpeg's stderr: a file, so that a chatty ffmpeg can never block on a full pipe

    def add(self, image: Image.Image) -> None:
        if self.proc is None:
            self.size = image.size
            self.out_path.parent.mkdir(parents=True, exist_ok=True)
            fd, self.tmp = tempfile.mkstemp(prefix=f".{self.out_path.name}.", suffix=".mp4", dir=self.out_path.parent)
            os.close(fd)
            w, h = image.size
            self.log = tempfile.TemporaryFile()  # noqa: SIM115 (closed in _close)
            self.proc = subprocess.Popen(
                [self.ffmpeg, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
                 "-s", f"{w}x{h}", "-r", f"{self.fps:g}", "-i", "pipe:0",
                 "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-c:v", "libx264", "-pix_fmt", "yuv420p",
                 "-movflags", "+faststart", self.tmp],
                stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=self.log)
        if image.size != self.size:
            image = image.resize(self.size)
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write(image.tobytes())
        except BrokenPipeError:
            self.proc.wait()
            self.log.seek(0)
            err = self.log.read().decode(errors="replace").strip()
            raise RuntimeError(f"ffmpeg stopped while writing {self.out_path}: {err or 'no message'}") from None

    def finish(self) -> None:
        if self.proc is None:
            raise RuntimeError("no frames to write")
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        if self.proc.wait() != 0:
            self.log.seek(0)
            err = self.log.read().decode(errors="replace").strip()
            raise RuntimeError(f"ffmpeg failed writing {self.out_path}: {err or 'no message'}")
        os.chmod(self.tmp, 0o644)
        os.replace(self.tmp, self.out_path)
        self.tmp = None
        self._close()

    def abort(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if self.tmp and os.path.exists(self.tmp):
            os.unlink(self.tmp)
        self._close()

    def _close(self) -> None:
        if self.proc is not None and self.proc.stdin is not None and not self.proc.stdin.closed:
            try:
                self.proc.stdin.close()
            except BrokenPipeError:
                pass
        if self.log is not None:
            self.log.close()
            self.log = None


def render_episode(planner, sim, seed: int, out_path: str | Path, *, fps: float | None = None,
                   max_candidates: int = 100) -> dict[str, Any]:
    """Run one episode with rendering and write it, annotated, to ``out_path`` (.gif or .mp4).

    ``fps`` defaults to ``sim.policy_frequency`` (real time: one frame per planning step);
    at most ``max_candidates`` of the sampled batch are drawn. Returns the episode record
    (as ``run_episode``) plus ``frames`` and ``path``.
    """
    from ..sim.episode import run_episode

    out_path = Path(out_path)
    kind = out_path.suffix.lower()
    if kind not in (".gif", ".mp4"):
        raise ValueError(f"cannot write {out_path}: the file name must end in .gif or .mp4")
    fps = float(sim.policy_frequency if fps is None else fps)
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps!r}")
    if isinstance(max_candidates, bool) or int(max_candidates) != max_candidates or max_candidates < 0:
        raise ValueError(f"max_candidates must be an integer >= 0, got {max_candidates!r}")
    if sim.steps < 1:
        raise ValueError(f"the episode has no planning steps (duration {sim.duration} s at "
                         f"{sim.policy_frequency} Hz): nothing to render")
    sink = None
    if kind == ".mp4":
        ffmpeg = find_ffmpeg()
        if ffmpeg is None:
            raise RuntimeError(f"cannot write {out_path}: MP4 needs ffmpeg, which was not found "
                               "(install ffmpeg, e.g. `apt-get install ffmpeg` or `pip install imageio-ffmpeg`, "
                               "or write a .gif instead)")
        sink = _Mp4Sink(ffmpeg, out_path, fps)
    annotate = _Annotator(planner, sim, int(max_candidates))
    frames: list[Image.Image] = []

    def on_step(env, observed, plan, command) -> None:
        image = annotate(env, observed, plan, command)
        if sink is not None:
            sink.add(image)
        else:  # palette image: a third of the RGB memory; GIF stores palettes anyway
            frames.append(image.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE))

    try:
        record = run_episode(planner, sim, seed, on_step=on_step, render=True)
        if sink is not None:
            sink.finish()
    except BaseException:
        if sink is not None:
            sink.abort()
        raise
    count = annotate.step
    if sink is None:
        buf = io.BytesIO()
        frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:],
                       duration=max(10, round(1000.0 / fps)), loop=0, optimize=False)
        frames.clear()
        atomic_write_bytes(out_path, buf.getvalue())
    return {**record, "frames": count, "path": str(out_path)}
