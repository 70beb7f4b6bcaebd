"""Pictures of a run log: point-cloud frames to PNG or MP4, metric series to PNG plots.

Frames: every message of a point-cloud topic (``/particles``) drawn from a fixed camera (an
orthographic view chosen by name; the frame limits and the speed colour scale are fixed over
the whole log, so frames line up in a video), particles coloured by speed, back to front, with
the match points of ``/match_points`` (the latest ``foxglove.SceneUpdate`` at or before each
frame) as circles of their diameter.  Videos go through imageio with the ffmpeg binary that
the imageio-ffmpeg package ships.  Plots: one PNG per metric topic (``/metrics/front`` with the
Martin & Moyce reference, ``/control/residuals``, ``/solver/stats``, any other), each numeric
key against simulated time.

matplotlib is used through its object API with the Agg canvas: no window, no global state.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from nodes.schemas import POINTCLOUD_SCHEMA_NAME, SCENEUPDATE_SCHEMA_NAME
from runtime.replay import Log, PointCloud, ReplayError, Spheres

__all__ = ["VIEWS", "render_frames", "write_video", "plot_metrics", "MATCH_POINTS_TOPIC"]

MATCH_POINTS_TOPIC = "/match_points"
WIDTH, HEIGHT, DPI = 960, 720, 100   # multiples of 16: what video encoders want

# name -> (azimuth, elevation) in degrees of the direction from the scene to the camera;
# y is up, azimuth 0 looks from +z (the front), 90 from +x.
VIEWS: dict[str, tuple[float, float]] = {
    "iso": (35.0, 25.0),
    "front": (0.0, 0.0),
    "side": (90.0, 0.0),
    "top": (0.0, 90.0),
}


def _camera(view: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, up, towards-camera) unit vectors for a named view."""
    if view not in VIEWS:
        raise ReplayError(f"unknown view {view!r} (choose from {', '.join(VIEWS)})")
    az, el = (math.radians(a) for a in VIEWS[view])
    e = np.array([math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)])
    world_up = np.array([0.0, 1.0, 0.0]) if abs(e[1]) < 0.999 else np.array([0.0, 0.0, -1.0])
    right = np.cross(world_up, e)
    right /= np.linalg.norm(right)
    up = np.cross(e, right)
    return right, up, e


def _frames(log: Log, topic: str, every: int) -> Iterator[tuple[PointCloud, Spheres | None]]:
    """Point-cloud frames of ``topic`` (every ``every``-th) with the latest match points."""
    topics = [topic] + ([MATCH_POINTS_TOPIC] if MATCH_POINTS_TOPIC in log.topics
                        and MATCH_POINTS_TOPIC != topic else [])
    spheres: Spheres | None = None
    k = 0
    for m in log.messages(topics):
        if isinstance(m, Spheres):
            spheres = m
        elif isinstance(m, PointCloud) and m.topic == topic:
            if k % every == 0:
                yield m, spheres if spheres is None or spheres.time <= m.time + 1e-12 else None
            k += 1


class _Scene:
    """What stays fixed over a log: camera, limits, colour scale, marker size."""

    def __init__(self, log: Log, topic: str, view: str, every: int):
        self.right, self.up, self.toward = _camera(view)
        lo3, hi3 = np.full(3, np.inf), np.full(3, -np.inf)
        vmax, n_frames, spacing = 0.0, 0, None
        for pc, _ in _frames(log, topic, every):
            p = np.asarray(pc.positions, dtype=np.float64)
            if len(p):
                lo3, hi3 = np.minimum(lo3, p.min(0)), np.maximum(hi3, p.max(0))
                if spacing is None:
                    ext = np.maximum(p.max(0) - p.min(0), 1e-9)
                    spacing = float(np.prod(ext[ext > 1e-6]) / len(p)) ** (1.0 / max(1, (ext > 1e-6).sum()))
                if pc.speed is not None:
                    vmax = max(vmax, float(np.percentile(np.asarray(pc.speed), 99.5)))
            n_frames += 1
        if n_frames == 0:
            raise ReplayError(f"{log.path}: no frame to render on {topic}")
        if not np.all(np.isfinite(lo3)):
            lo3, hi3 = np.zeros(3), np.ones(3)
        self.lo3, self.hi3 = lo3, hi3
        self.n_frames = n_frames
        self.vmax = vmax if vmax > 0 else 1.0
        corners = np.array([[x, y, z] for x in (lo3[0], hi3[0]) for y in (lo3[1], hi3[1])
                            for z in (lo3[2], hi3[2])])
        u, v = corners @ self.right, corners @ self.up
        pad = 0.05 * max(u.max() - u.min(), v.max() - v.min(), 1e-9)
        self.ulim = (u.min() - pad, u.max() + pad)
        self.vlim = (v.min() - pad, v.max() + pad)
        self.corners = corners
        self.spacing = spacing or 0.01 * max(hi3 - lo3)

    def project(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return p @ self.right, p @ self.up, p @ self.toward


def _figure():
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(WIDTH / DPI, HEIGHT / DPI), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _draw(scene: _Scene, pc: PointCloud, spheres: Spheres | None, title: str):
    from matplotlib.patches import Circle

    fig = _figure()
    ax = fig.add_axes((0.05, 0.05, 0.78, 0.88))
    cax = fig.add_axes((0.86, 0.15, 0.025, 0.7))
    ax.set_xlim(*scene.ulim)
    ax.set_ylim(*scene.vlim)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xticks([])
    ax.set_yticks([])
    # the bounding box of the whole run, as a wire frame
    c = scene.corners
    for i in range(8):
        for j in range(i + 1, 8):
            if np.count_nonzero(c[i] != c[j]) == 1:
                seg = c[[i, j]]
                ax.plot(seg @ scene.right, seg @ scene.up, color="0.8", lw=0.8, zorder=0)
    p = np.asarray(pc.positions, dtype=np.float64)
    speed = np.asarray(pc.speed, dtype=np.float64) if pc.speed is not None else np.zeros(len(p))
    u, v, depth = scene.project(p)
    order = np.argsort(depth)  # far first
    # marker diameter = 0.7 particle spacing on screen (grains stay visible)
    bbox = ax.get_window_extent()
    px_per_unit = min(bbox.width / (scene.ulim[1] - scene.ulim[0]),
                      bbox.height / (scene.vlim[1] - scene.vlim[0]))
    size_pt = max(0.7 * scene.spacing * px_per_unit * 72.0 / DPI, 0.5)
    sc = ax.scatter(u[order], v[order], c=speed[order], cmap="viridis", vmin=0.0,
                    vmax=scene.vmax, s=size_pt ** 2, linewidths=0, zorder=1)
    fig.colorbar(sc, cax=cax, label="speed [m/s]")
    if spheres is not None and len(spheres):
        cu, cv, _ = scene.project(np.asarray(spheres.centers, dtype=np.float64))
        for x, y, d, col in zip(cu, cv, np.asarray(spheres.diameters), np.asarray(spheres.colors)):
            ax.add_patch(Circle((x, y), d / 2.0, fill=False, lw=1.2, zorder=2,
                                edgecolor=tuple(np.clip(col[:3], 0, 1))))
    ax.set_title(title)
    return fig


def _rgb(fig) -> np.ndarray:
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy()


def _iter_images(log: Log, topic: str, view: str, every: int,
                 on_frame: Callable[[int, int], None] | None):
    if every < 1:
        raise ReplayError(f"--every must be >= 1, got {every}")
    log.check_topic(topic)
    if log.topics[topic]["schema"] != POINTCLOUD_SCHEMA_NAME:
        raise ReplayError(f"{topic} is not a point cloud (schema {log.topics[topic]['schema']})")
    scene = _Scene(log, topic, view, every)
    name = (log.graph or {}).get("name", log.path.stem)
    for i, (pc, spheres) in enumerate(_frames(log, topic, every)):
        fig = _draw(scene, pc, spheres, f"{name}  {topic}  t = {pc.time:.4f} s  ({len(pc)} particles)")
        yield i, pc, fig
        if on_frame:
            on_frame(i + 1, scene.n_frames)


def render_frames(log: Log, out_dir: str | Path, topic: str = "/particles", view: str = "iso",
                  every: int = 1, on_frame: Callable[[int, int], None] | None = None) -> list[Path]:
    """Write ``out_dir/frame_00000.png``, ... (one per rendered frame); returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, _pc, fig in _iter_images(log, topic, view, every, on_frame):
        path = out / f"frame_{i:05d}.png"
        fig.savefig(path, dpi=DPI)
        paths.append(path)
    return paths


def frame_rate(log: Log, topic: str) -> float:
    """Frames per simulated second of a topic, from its message count and time range."""
    s = log.summary
    n = log.topics.get(topic, {}).get("count", 0)
    if n > 1 and s.get("duration"):
        return (n - 1) / s["duration"]
    return 30.0


def write_video(log: Log, path: str | Path, topic: str = "/particles", view: str = "iso",
                every: int = 1, fps: float | None = None,
                on_frame: Callable[[int, int], None] | None = None) -> int:
    """Encode the frames to ``path`` (H.264 MP4 by the suffix); returns the frame count.
    ``fps`` defaults to the log's frame rate (real time), at most 60."""
    try:
        import imageio.v2 as imageio
    except ImportError as exc:  # pragma: no cover - a dependency
        raise ReplayError(f"--video needs imageio and imageio-ffmpeg ({exc})") from None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rate = fps or min(60.0, max(1.0, frame_rate(log, topic) / every))
    n = 0
    writer = imageio.get_writer(str(path), fps=rate, macro_block_size=16)
    try:
        for _i, _pc, fig in _iter_images(log, topic, view, every, on_frame):
            writer.append_data(_rgb(fig))
            n += 1
    finally:
        writer.close()
    return n


def _numeric_columns(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    t = data["log_time"]
    return {k: v for k, v in data.items() if k != "log_time" and v.dtype.kind in "fiub"
            and v.ndim in (1, 2) and len(v)
            and not (v.shape == t.shape and np.allclose(v, t, rtol=0, atol=1e-9))}  # = time


def plot_metrics(log: Log, out_dir: str | Path, topics: list[str] | None = None) -> list[Path]:
    """One PNG per metric topic (all non-geometry topics when ``topics`` is None), named after
    the topic (``/metrics/front`` -> ``metrics_front.png``); returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if topics is None:
        topics = [t for t, info in log.topics.items()
                  if info["schema"] not in (POINTCLOUD_SCHEMA_NAME, SCENEUPDATE_SCHEMA_NAME)
                  and info["count"] > 0]
    paths = []
    for topic in topics:
        data = log.series(topic)
        cols = _numeric_columns(data)
        if not cols:
            continue
        front = "T" in cols and "Z" in cols
        panels = (["Z(T)"] if front else []) + list(cols)[:8]
        fig = _figure()
        nrow = len(panels)
        fig.set_size_inches(WIDTH / DPI, max(3.0, 2.2 * nrow))
        axes = fig.subplots(nrow, 1, squeeze=False)[:, 0]
        t = data["log_time"]
        for ax, key in zip(axes, panels):
            if key == "Z(T)":
                from runtime.reference import MARTIN_MOYCE_SQUARE
                ax.plot(cols["T"], cols["Z"], label="sphgraph")
                ref = np.asarray(MARTIN_MOYCE_SQUARE)
                ax.plot(ref[:, 0], ref[:, 1], "o", label="Martin & Moyce 1952")
                ax.set_xlabel("T = t sqrt(g/a)")
                ax.set_ylabel("Z = x_front / a")
                ax.legend(loc="upper left")
                continue
            v = cols[key]
            if v.ndim == 1:
                ax.plot(t, v)
            else:
                for j in range(min(v.shape[1], 10)):
                    ax.plot(t, v[:, j], label=f"[{j}]")
                ax.legend(loc="upper right", fontsize="small", ncol=5)
            ax.set_ylabel(key)
            ax.set_xlabel("simulated time [s]")
            ax.grid(True, alpha=0.3)
        fig.suptitle(f"{topic} ({log.topics[topic]['schema']})")
        fig.tight_layout()
        path = out / (topic.strip("/").replace("/", "_") + ".png")
        fig.savefig(path, dpi=DPI)
        paths.append(path)
    return paths
