"""Pictures of a run log: point-cloud frames to PNG or MP4, metric series to PNG plots.

Frames: every message of a point-cloud topic (``/particles``) drawn from a fixed camera (an
orthographic view chosen by name; the frame limits and the speed colour scale are fixed over
the whole log, so frames line up in a video), particles coloured by speed, back to front, with
the match points of ``/match_points`` (the latest ``foxglove.SceneUpdate`` at or before each
frame) as circles of their diameter; with ``surface=True`` the liquid's surface mesh instead of
the particles (runtime.render_mesh).  Videos go through imageio with the ffmpeg binary that
the imageio-ffmpeg package ships.  Plots: one PNG per metric topic (``/metrics/front`` with the
Martin & Moyce reference, ``/control/residuals``, ``/solver/stats``, any other), each numeric
key against simulated time.

The drawing pieces are shared with ``runtime.compare.side_by_side`` (a grid of panels, one
camera and colour scale for all): :class:`Scene` (camera, limits, colour scale, spacing),
:func:`new_figure`, :func:`setup_axes`, :func:`draw_particles`, :func:`draw_spheres`.

matplotlib is used through its object API with the Agg canvas: no window, no global state.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from sphgraph.nodes.schemas import POINTCLOUD_SCHEMA_NAME, SCENEUPDATE_SCHEMA_NAME
from sphgraph.nodes.topics import MATCH_POINTS_TOPIC, PARTICLES_TOPIC
from sphgraph.runtime.replay import Log, PointCloud, ReplayError, Spheres

__all__ = ["VIEWS", "render_frames", "write_video", "plot_metrics", "MATCH_POINTS_TOPIC",
           "Scene", "new_figure", "setup_axes", "draw_particles", "draw_spheres", "DPI"]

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


class Scene:
    """What stays fixed over a set of frames: the camera (a named view), the frame limits (the
    box ``lo3``..``hi3`` projected, with 5% margin), the speed colour scale ``0..vmax`` and the
    particle spacing that sets the marker size.  :meth:`of_log` derives them from a log;
    ``runtime.compare.side_by_side`` builds one from the tank, shared by every panel."""

    def __init__(self, view: str, lo3, hi3, vmax: float, spacing: float | None = None,
                 n_frames: int = 0):
        self.right, self.up, self.toward = _camera(view)
        lo3, hi3 = np.asarray(lo3, dtype=np.float64), np.asarray(hi3, dtype=np.float64)
        if not (np.all(np.isfinite(lo3)) and np.all(np.isfinite(hi3))):
            lo3, hi3 = np.zeros(3), np.ones(3)
        self.lo3, self.hi3 = lo3, hi3
        self.n_frames = n_frames
        self.vmax = vmax if vmax > 0 else 1.0
        corners = box_corners(lo3, hi3)
        u, v = corners @ self.right, corners @ self.up
        pad = 0.05 * max(u.max() - u.min(), v.max() - v.min(), 1e-9)
        self.ulim = (u.min() - pad, u.max() + pad)
        self.vlim = (v.min() - pad, v.max() + pad)
        self.corners = corners
        self.spacing = spacing or 0.01 * max(hi3 - lo3)

    @classmethod
    def of_log(cls, log: Log, topic: str, view: str, every: int) -> "Scene":
        """Limits: the particles' bounding box over the rendered frames; colour scale: the
        largest 99.5th percentile of the speed; spacing: from the first frame's extent."""
        _camera(view)  # an unknown view fails before the log is read
        lo3, hi3 = np.full(3, np.inf), np.full(3, -np.inf)
        vmax, n_frames, spacing = 0.0, 0, None
        for pc, _ in _frames(log, topic, every):
            p = np.asarray(pc.positions, dtype=np.float64)
            if len(p):
                lo3, hi3 = np.minimum(lo3, p.min(0)), np.maximum(hi3, p.max(0))
                if spacing is None:
                    spacing = extent_spacing(p)
                if pc.speed is not None:
                    vmax = max(vmax, speed_scale(pc.speed))
            n_frames += 1
        if n_frames == 0:
            raise ReplayError(f"{log.path}: no frame to render on {topic}")
        return cls(view, lo3, hi3, vmax, spacing, n_frames)

    @property
    def aspect(self) -> float:
        """Height / width of the projected frame limits."""
        return (self.vlim[1] - self.vlim[0]) / max(self.ulim[1] - self.ulim[0], 1e-12)

    def project(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return p @ self.right, p @ self.up, p @ self.toward


_Scene = Scene  # the earlier private name


def extent_spacing(p: np.ndarray) -> float:
    """A particle spacing guess: (volume of the bounding box / N)^(1/d) over its d non-flat axes."""
    ext = np.maximum(p.max(0) - p.min(0), 1e-9)
    flat = ext > 1e-6
    return float(np.prod(ext[flat]) / len(p)) ** (1.0 / max(1, flat.sum()))


def speed_scale(speed) -> float:
    """The top of the speed colour scale of one frame: its 99.5th percentile."""
    s = np.asarray(speed, dtype=np.float64)
    return float(np.percentile(s, 99.5)) if len(s) else 0.0


def new_figure(width_px: int = WIDTH, height_px: int = HEIGHT):
    """A matplotlib Figure on an Agg canvas (no window, no global state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_px / DPI, height_px / DPI), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _figure():
    return new_figure()


def setup_axes(ax, scene: Scene) -> None:
    """Fixed limits, equal aspect, no ticks, and the box of the scene as a grey wire frame."""
    ax.set_xlim(*scene.ulim)
    ax.set_ylim(*scene.vlim)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xticks([])
    ax.set_yticks([])
    draw_box(ax, scene, scene.corners)


def box_corners(lo, hi) -> np.ndarray:
    """The 8 corners (8, 3) of the box [lo, hi]."""
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                     for z in (lo[2], hi[2])], dtype=np.float64)


def draw_box(ax, scene: Scene, corners, color: str = "0.8", lw: float = 0.8,
             zorder: float = 0) -> None:
    """A box's 12 edges (corners as :func:`box_corners` orders them) as a wire frame."""
    c = np.asarray(corners, dtype=np.float64)
    for i in range(8):
        for j in range(i + 1, 8):
            if np.count_nonzero(c[i] != c[j]) == 1:
                seg = c[[i, j]]
                ax.plot(seg @ scene.right, seg @ scene.up, color=color, lw=lw, zorder=zorder)


def draw_particles(ax, scene: Scene, positions, speed=None, spacing: float | None = None,
                   cmap: str = "viridis"):
    """Particles as discs coloured by speed on the scene's fixed scale, far ones first; the
    disc diameter is 0.7 ``spacing`` (default: the scene's) on screen.  Returns the mappable
    (for a colour bar)."""
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    speed = np.asarray(speed, dtype=np.float64) if speed is not None else np.zeros(len(p))
    u, v, depth = scene.project(p)
    order = np.argsort(depth)  # far first
    # marker diameter = 0.7 particle spacing on screen (grains stay visible)
    bbox = ax.get_window_extent()
    px_per_unit = min(bbox.width / (scene.ulim[1] - scene.ulim[0]),
                      bbox.height / (scene.vlim[1] - scene.vlim[0]))
    size_pt = max(0.7 * (spacing or scene.spacing) * px_per_unit * 72.0 / DPI, 0.5)
    return ax.scatter(u[order], v[order], c=speed[order], cmap=cmap, vmin=0.0,
                      vmax=scene.vmax, s=size_pt ** 2, linewidths=0, zorder=1)


FEW_POINTS = 24   # up to this many match points are drawn over the fluid, more behind it


def sphere_style(n: int, lw: float = 0.8, alpha: float = 0.75) -> dict[str, float]:
    """How ``n`` match points are drawn (:func:`draw_spheres`' lw, alpha, zorder): a few as
    clear outlines over the particles; many (a region tiled with overlapping spheres, as in the
    shipped control graphs) fainter in proportion and behind the particles, so that they
    outline the region without hiding the fluid they surround."""
    if n <= FEW_POINTS:
        return {"lw": lw, "alpha": alpha, "zorder": 2}
    return {"lw": min(lw, 0.5), "alpha": max(alpha * FEW_POINTS / n, 0.04), "zorder": 0.5}


def draw_spheres(ax, scene: Scene, centers, diameters, colors=None,
                 default_color=(1.0, 0.3, 0.1), lw: float = 1.2, alpha: float = 1.0,
                 zorder: float = 2) -> None:
    """Spheres (match points) as circles of their diameter (orthographic: exact outlines);
    ``zorder`` 2 draws them over the particles (at 1), under 1 behind them."""
    from matplotlib.patches import Circle

    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    if not len(centers):
        return
    diameters = np.broadcast_to(np.asarray(diameters, dtype=np.float64), (len(centers),))
    cols = (np.asarray(colors, dtype=np.float64) if colors is not None
            else np.tile(np.asarray(default_color, dtype=np.float64), (len(centers), 1)))
    cu, cv, _ = scene.project(centers)
    for x, y, d, col in zip(cu, cv, diameters, cols):
        ax.add_patch(Circle((x, y), d / 2.0, fill=False, lw=lw, zorder=zorder, alpha=alpha,
                            edgecolor=tuple(np.clip(col[:3], 0, 1))))


def _draw(scene: Scene, pc: PointCloud, spheres: Spheres | None, title: str, mesh=None):
    fig = _figure()
    ax = fig.add_axes((0.05, 0.05, 0.78, 0.88))
    setup_axes(ax, scene)
    if mesh is not None:   # the surface instead of the particles
        from sphgraph.runtime.render_mesh import draw_mesh
        draw_mesh(ax, scene, *mesh)
    else:
        cax = fig.add_axes((0.86, 0.15, 0.025, 0.7))
        sc = draw_particles(ax, scene, pc.positions, pc.speed)
        fig.colorbar(sc, cax=cax, label="speed [m/s]")
    if spheres is not None and len(spheres):
        draw_spheres(ax, scene, spheres.centers, spheres.diameters, spheres.colors,
                     **sphere_style(len(spheres), lw=1.2, alpha=1.0))
    ax.set_title(title)
    return fig


def _rgb(fig) -> np.ndarray:
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy()


def _iter_images(log: Log, topic: str, view: str, every: int,
                 on_frame: Callable[[int, int], None] | None, surface: bool = False,
                 settings=None):
    if every < 1:
        raise ReplayError(f"--every must be >= 1, got {every}")
    log.check_topic(topic)
    if log.topics[topic]["schema"] != POINTCLOUD_SCHEMA_NAME:
        raise ReplayError(f"{topic} is not a point cloud (schema {log.topics[topic]['schema']})")
    scene = Scene.of_log(log, topic, view, every)
    name = (log.graph or {}).get("name", log.path.stem)
    source = None
    if surface:   # the surface stands about a spacing outside the particles' box
        scene = Scene(view, scene.lo3 - scene.spacing, scene.hi3 + scene.spacing, scene.vmax,
                      scene.spacing, scene.n_frames)
        from sphgraph.runtime.render_mesh import SurfaceSource
        source = SurfaceSource(log, settings)
    for i, (pc, spheres) in enumerate(_frames(log, topic, every)):
        mesh = source.mesh_for(pc) if source is not None else None
        what = (f"surface, {len(mesh[1])} triangles" if mesh is not None
                else f"{len(pc)} particles")
        fig = _draw(scene, pc, spheres, f"{name}  {topic}  t = {pc.time:.4f} s  ({what})", mesh)
        yield i, pc, fig
        if on_frame:
            on_frame(i + 1, scene.n_frames)


def render_frames(log: Log, out_dir: str | Path, topic: str = PARTICLES_TOPIC, view: str = "iso",
                  every: int = 1, on_frame: Callable[[int, int], None] | None = None,
                  surface: bool = False, settings=None) -> list[Path]:
    """Write ``out_dir/frame_00000.png``, ... (one per rendered frame); returns the paths.
    ``surface``: draw the liquid's surface instead of the particles (``/surface`` when logged,
    else reconstructed per frame with ``settings``, see runtime.render_mesh)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, _pc, fig in _iter_images(log, topic, view, every, on_frame, surface, settings):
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


def write_video(log: Log, path: str | Path, topic: str = PARTICLES_TOPIC, view: str = "iso",
                every: int = 1, fps: float | None = None,
                on_frame: Callable[[int, int], None] | None = None, surface: bool = False,
                settings=None) -> int:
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
        for _i, _pc, fig in _iter_images(log, topic, view, every, on_frame, surface, settings):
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
                from sphgraph.runtime.reference import MARTIN_MOYCE_SQUARE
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
