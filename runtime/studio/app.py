"""The studio app: a viser server whose page holds the 3-D view and the control panel.

Panel: the timeline (always shown), then tabs: *Preview* (run, pause, step, resume, stop,
progress), *Parameters* (every node's parameters), *Match points* (the editor and saving),
*HR runs* (launch, progress, compare) and *Plots* (the preview's metric topics). The 3-D
view shows the runs side by side with their tank and obstacles, and the match points.

One thread ticks the playback ten times a second (following growing logs, advancing time);
GUI callbacks run on viser's threads; runs are child processes (:mod:`runtime.studio.jobs`).
:meth:`Studio.close` stops every job and the server.
"""
from __future__ import annotations

import json
import shutil
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import viser

from sphgraph.graph.model import GraphFile
from sphgraph.runtime.mcap_output import MCAP_FILENAME
from sphgraph.runtime.studio import scene
from sphgraph.runtime.studio.editor import Editor
from sphgraph.runtime.studio.jobs import Job, Jobs
from sphgraph.runtime.studio.launch import PREVIEW, HrControls, PreviewControls
from sphgraph.runtime.studio.panel import ParamPanel
from sphgraph.runtime.studio.placements import Placement
from sphgraph.runtime.studio.playback import Playback
from sphgraph.runtime.studio.plots import MetricPlots
from sphgraph.runtime.studio.runlog import RunLog
from sphgraph.runtime.studio.runs import Opened

DEFAULT_SPACING = 0.01


class Studio:
    def __init__(self, opened: Opened, host: str = "127.0.0.1", port: int = 8080,
                 device: str = "cpu", autorun: bool = False, warm_start: bool = True):
        self.opened = opened
        self.graph: GraphFile = opened.graph.model_copy(deep=True)
        self.graph_path = opened.graph_path
        self.workspace = Path(opened.workspace)
        self.device = device
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.jobs = Jobs(warm=warm_start)   # after the server: a taken port starts nothing
        self.server.gui.configure_theme(dark_mode=True, control_width="large",
                                        show_share_button=False)
        self.server.gui.set_panel_label(f"sphgraph studio: {self.graph.name}")
        self.server.scene.set_up_direction("+y")
        self._tanks: dict[str, list] = {}
        self._offset = np.zeros(3)
        self._scene_lock = threading.RLock()
        self._stop = threading.Event()
        self._build()
        self._camera()
        self._thread = threading.Thread(target=self._loop, name="studio-playback", daemon=True)
        self._thread.start()
        if opened.preview_log is None:   # the fluid at t = 0 while no frame is there yet
            threading.Thread(target=self._initial, name="studio-initial", daemon=True).start()
        if autorun and opened.preview_log is None:
            self.run_preview()   # a graph opened with no preview yet: play it as it runs

    # -- layout ------------------------------------------------------------------------------
    def _build(self) -> None:
        gui = self.server.gui
        self.playback = Playback(self)
        tabs = gui.add_tab_group()
        with tabs.add_tab("Preview"):
            self.preview = PreviewControls(self)
        with tabs.add_tab("Parameters"):
            self.params = ParamPanel(self)
        with tabs.add_tab("Match points"):
            self.editor = Editor(self, Placement.from_graph(self.graph))
        with tabs.add_tab("HR runs"):
            self.hr = HrControls(self)
        with tabs.add_tab("Plots"):
            self.plots = MetricPlots(self)
        o = self.opened
        if o.preview_log is not None:
            self.playback.set_log("lr", RunLog(o.preview_log))
        for name, path in o.hr_logs.items():
            self.playback.set_log(name, RunLog(path))
        if o.hr_logs:
            self.playback.view.value = "side by side"
        p = self.editor.placement
        if not p.editable or p.base.get("advect"):
            self.playback.recorded.value = True   # the editor cannot draw these: the log can
        if o.compare_json is not None:
            self.hr.show_compare(o.compare_json)
        self.playback.time = self.playback.end_time()
        self.playback.redraw(force=True)

    def _camera(self) -> None:
        lo, hi = self.scene_box()
        centre = 0.5 * (lo + hi)
        size = float(np.max(hi - lo))
        cam = self.server.initial_camera
        cam.look_at = tuple(centre)
        cam.position = tuple(centre + size * np.array([0.9, 0.75, 1.6]))
        cam.up = (0.0, 1.0, 0.0)

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:" \
               f"{self.server.get_port()}"

    # -- geometry ----------------------------------------------------------------------------
    def scene_box(self) -> tuple[np.ndarray, np.ndarray]:
        boxes = scene.boundary_boxes(self.graph)
        tank = next((b for b in boxes if scene.is_tank(b[1])), None)
        if tank is not None:
            return np.asarray(tank[2]), np.asarray(tank[3])
        x = self.preview_positions()
        if x is not None and len(x):
            return x.min(0), x.max(0)
        return np.zeros(3), np.full(3, 0.3)

    def scene_size(self) -> float:
        lo, hi = self.scene_box()
        return float(np.max(hi - lo))

    def spacing(self, log: RunLog | None = None) -> float:
        """The particle spacing of a run (its stored graph's resolution), else the graph's."""
        from sphgraph.nodes.params import ResolutionParams
        graph = log.graph if log is not None and log.graph else json.loads(self.graph.to_json())
        for node in graph.get("nodes", []):
            if node.get("type") == "param.resolution":
                try:
                    p = ResolutionParams.model_validate(node.get("params") or {})
                except ValueError:
                    break
                return float(getattr(p, p.level))
        return DEFAULT_SPACING

    def preview_log(self) -> RunLog | None:
        return self.playback.logs.get("lr")

    def preview_offset(self) -> np.ndarray:
        return self._offset

    def preview_positions(self) -> np.ndarray | None:
        log = self.preview_log()
        if log is None or not log.frames:
            return None
        return np.asarray(log.frame(log.index_at(self.playback.time)).positions, np.float64)

    def recorded_spheres(self):
        log = self.preview_log()
        return log.spheres_at(self.playback.time) if log is not None else None

    def default_region(self) -> tuple[list[float], list[float]]:
        """A new grid region: the middle of the fluid (of the tank when nothing ran yet)."""
        x = self.preview_positions()
        lo, hi = (x.min(0), x.max(0)) if x is not None and len(x) else self.scene_box()
        c, half = 0.5 * (lo + hi), 0.3 * (hi - lo)
        half = np.maximum(half, 2.0 * self.spacing())
        return (c - half).tolist(), (c + half).tolist()

    def default_save_path(self) -> Path:
        stem = self.graph_path.stem if self.graph_path is not None else self.graph.name
        return self.workspace / f"{stem}_studio.json"

    # -- callbacks from the parts ------------------------------------------------------------
    def on_time(self, t: float, offsets: dict[str, np.ndarray]) -> None:
        """After a redraw: tanks for the runs shown, the editor following the preview."""
        with self._scene_lock:
            self._draw_tanks(offsets)
            first = offsets.get("lr", next(iter(offsets.values()), np.zeros(3)))
            moved = not np.allclose(first, self._offset)
            self._offset = np.asarray(first, dtype=np.float64)
        if moved:
            self.editor.follow_offset()

    def _draw_tanks(self, offsets: dict[str, np.ndarray]) -> None:
        keys = {n: tuple(np.round(o, 9)) for n, o in offsets.items()} or {"_": (0.0, 0.0, 0.0)}
        if set(self._tanks) == set(keys.values()):
            return
        for handles in self._tanks.values():
            for h in handles:
                h.remove()
        self._tanks = {}
        sc = self.server.scene
        for offset in set(keys.values()):
            o = np.asarray(offset, dtype=np.float32)
            handles = []
            for nid, type_name, lo, hi in scene.boundary_boxes(self.graph):
                name = f"/boundary/{'_'.join(f'{c:g}' for c in offset)}/{nid}"
                if scene.is_tank(type_name):
                    handles.append(sc.add_line_segments(name, scene.box_segments(lo, hi) + o,
                                                        scene.TANK_COLOUR, thickness=1.5,
                                                        thickness_units="screen"))
                else:
                    lo_, hi_ = np.asarray(lo), np.asarray(hi)
                    handles.append(sc.add_box(name, scene.OBSTACLE_COLOUR, tuple(hi_ - lo_),
                                              position=tuple(0.5 * (lo_ + hi_) + o),
                                              opacity=0.6))
            self._tanks[offset] = handles

    def saved(self, path: Path, graph: GraphFile) -> None:
        """The editor saved the graph: it becomes the graph being edited."""
        self.graph = graph.model_copy(deep=True)
        self.graph_path = path
        self.editor.placement = Placement.from_graph(self.graph)

    def _initial(self) -> None:
        """The particles at the start, from the graph's emitters (one step of 1 ns, in this
        process, no output), shown until the preview's first frame arrives."""
        from sphgraph.runtime.session import prepare, run_graph
        try:
            prep = prepare(self.graph)
            state = run_graph(prep.graph, until=1e-9, progress=False, prepared=prep).state
        except Exception as e:  # an invalid graph: the preview run will say why
            self._warn(e)
            return
        fluid = next((v for v in state.values() if hasattr(v, "x") and hasattr(v, "v")), None)
        if fluid is not None:
            self.playback.set_initial(fluid.x.detach().cpu().numpy(),
                                      fluid.v.detach().cpu().norm(dim=1).numpy())

    # -- running the preview -----------------------------------------------------------------
    def run_preview(self) -> Job:
        """Run the graph as edited (parameters and match points) from t = 0 into
        ``workspace/lr``, replacing the preview shown."""
        p = self.editor.placement
        graph = p.apply_to(self.graph) if (p.node_id is not None or p.count) else self.graph
        self.workspace.mkdir(parents=True, exist_ok=True)
        graph_file = self.workspace / "preview.json"
        graph_file.write_text(graph.to_json() + "\n", encoding="utf-8")
        out = self.workspace / "lr"
        old = self.jobs.get(PREVIEW)
        if old is not None:
            old.stop(grace=1.0)
        shutil.rmtree(out, ignore_errors=True)
        until = float(self.preview.until.value)
        job = Job(PREVIEW, ["run", str(graph_file), "--out", str(out), "--until", repr(until),
                            "--device", self.device], end_time=until, out_dir=out,
                  on_change=self.preview.changed)
        self.playback.set_log("lr", RunLog(out / MCAP_FILENAME))
        self.playback.follow = True
        self.playback.follow_box.value = True
        return self.jobs.start(job)

    # -- the loop ----------------------------------------------------------------------------
    def _loop(self) -> None:
        while not self._stop.wait(0.1):
            try:
                self.playback.tick()
                self.plots.tick()
            except Exception as e:  # keep playing; say what went wrong once per kind
                self._warn(e)

    def _warn(self, e: Exception) -> None:
        key = type(e).__name__ + str(e)[:80]
        if getattr(self, "_warned", None) != key:
            self._warned = key
            print(f"studio: warning: {type(e).__name__}: {e}", flush=True)

    def serve_forever(self) -> None:
        """Serve until Ctrl-C (or SIGTERM), then :meth:`close`."""
        if threading.current_thread() is threading.main_thread():
            # both set here, so that no handler a library installed at import time stands in
            # for Python's on Ctrl-C while the studio serves
            signal.signal(signal.SIGINT, _interrupt)
            signal.signal(signal.SIGTERM, _interrupt)
        try:
            while not self._stop.is_set():
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
        finally:
            self.close()

    def close(self) -> None:
        """Stop every job, the playback thread and the server (idempotent)."""
        self._stop.set()
        self.jobs.close()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(5.0)
        try:
            self.server.stop()
        except Exception:  # already stopped
            pass

    def __enter__(self) -> "Studio":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _interrupt(_signum, _frame) -> None:
    raise KeyboardInterrupt
