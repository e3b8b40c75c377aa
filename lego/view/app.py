"""The browser viewer: a viser server showing the splats, the segments of a level, the cameras, answers.

viser (the library of nerfstudio's viewer) serves a prebuilt web client and renders Gaussian splats
in the browser (WebGL, sorted on a worker); this module only sends it arrays and reacts to its
controls. One `Viewer` per server; every browser tab sees the same state (`Viewer.state`):

- **Level** slider: 0 shows the photo colours, k >= 1 colours each Gaussian by its node at level k
  (`ViewData.colours`). The field is re-sent with the new colours.
- **Click** in the scene picks the Gaussian under the cursor (`ViewData.pick`) and selects its node at
  the current level: id, label, level, parent, children, size, best views in the side panel, its
  `adj` (and relation) edges drawn as lines from its centroid; *Parent* / *First child* walk the
  hierarchy.
- **Query** box: the text goes to the same engine as ``lego-query`` (`lego_graph.query.query`); the
  answer nodes are highlighted (everything else dimmed), the chain's path is listed, and every
  client's camera moves to the best view of the best answer.
- **Cameras**: a frustum per photo with its thumbnail; *Go to view* moves the camera to photo i and
  shows it in the panel.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lego.view.data import ViewData

__all__ = ["Viewer", "ViewerState"]


@dataclass
class ViewerState:
    level: int = 0
    selected: int | None = None  # node id
    highlighted: list[int] = field(default_factory=list)  # answer node ids, best first
    query: str = ""
    answer: str = ""  # the answer as the panel shows it
    view: int | None = None  # the photo last gone to
    updates: int = 0  # how many times the splats were re-coloured

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _path_text(hit) -> str:
    """``mug #10 -> handle #46``: a hit's path in labels."""
    return " -> ".join(f"{s.label or s.object or 'node'} #{s.node_id}" for s in hit.path)


class Viewer:
    """A running viewer over `data` on ``host:port`` (``port=0``: a free one)."""

    def __init__(self, data: ViewData, *, host: str = "127.0.0.1", port: int = 8080, encoder=None) -> None:
        import viser

        self.data = data
        self.state = ViewerState()
        self._encoder = encoder
        self._lock = threading.RLock()
        with contextlib.redirect_stdout(sys.stderr):  # viser greets on stdout; stdout is for results
            self.server = viser.ViserServer(host=host, port=port, label=f"lego view: {data.title}", verbose=False)
        self.server.scene.set_up_direction(tuple(float(x) for x in data.up))
        self._add_cameras()
        self._draw_field()
        self._build_gui()
        self.server.scene.on_click()(self._on_click)
        self.server.on_client_connect(self._on_connect)

    # -- properties ---------------------------------------------------------------------------------
    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.port}"

    def stop(self) -> None:
        with contextlib.redirect_stdout(sys.stderr):
            self.server.stop()

    # -- scene ----------------------------------------------------------------------------------------
    def _draw_field(self) -> None:
        d = self.data
        rgb = d.colours(self.state.level, set(self.state.highlighted) or None)
        if d.points_mode:
            extent = float(np.linalg.norm(d.means.max(0) - d.means.min(0))) or 1.0
            self.server.scene.add_point_cloud("/field", d.means, rgb, point_size=extent / 800,
                                              point_shape="circle")
        else:
            self.server.scene.add_gaussian_splats("/field", d.means, d.covariances, rgb, d.opacities)
        self.state.updates += 1

    def _add_cameras(self) -> None:
        extent = float(np.linalg.norm(self.data.means.max(0) - self.data.means.min(0))) or 1.0
        self._frustums = []
        for i, cam in enumerate(self.data.cameras):
            frustum = self.server.scene.add_camera_frustum(
                f"/cameras/{i:04d}", fov=cam.fov_y, aspect=cam.aspect, scale=0.04 * extent,
                thickness=0.002 * extent, wxyz=cam.wxyz, position=cam.position, color=(90, 90, 90))
            frustum.on_click(lambda _e, i=i: self.go_to_view(i))
            self._frustums.append(frustum)

    def _sit_at(self, client, i: int, look_at: np.ndarray | None = None) -> None:
        """Put `client`'s camera at photo i (its frustum hidden, as one does not see one's own camera)."""
        cam = self.data.cameras[i]
        for j, f in enumerate(self._frustums):
            f.visible = j != i
        with client.atomic():
            client.camera.wxyz = cam.wxyz
            client.camera.position = cam.position
            client.camera.fov = cam.fov_y
            if look_at is not None:
                client.camera.look_at = np.asarray(look_at, np.float64)

    # -- GUI ------------------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        d = self.data
        top = d.levels[-1] if d.levels else 0
        gui.add_markdown(f"**{d.title}**: {d.n:,} Gaussians"
                         + (" (drawn as points)" if d.points_mode else "")
                         + (f", {len(d.graph)} nodes on levels 1-{top}" if d.graph is not None else ", no graph yet"))
        self.level = gui.add_slider("Level", min=0, max=max(top, 1), step=1, initial_value=0, disabled=top == 0,
                                    hint="0: photo colours; k: the segments of level k")
        self.level.on_update(lambda _e: self.set_level(int(self.level.value)))
        with gui.add_folder("Query"):
            self.query_box = gui.add_text("Ask", initial_value="", disabled=d.graph is None,
                                          hint="e.g. the handle of the mug")
            self.query_button = gui.add_button("Find", disabled=d.graph is None)
            self.query_button.on_click(lambda _e: self.ask(self.query_box.value))
            self.clear_button = gui.add_button("Clear")
            self.clear_button.on_click(lambda _e: self.clear())
            self.answer_md = gui.add_markdown("")
        with gui.add_folder("Segment"):
            self.node_md = gui.add_markdown("Click a segment in the scene.")
            self.parent_button = gui.add_button("Parent")
            self.parent_button.on_click(lambda _e: self._walk(up=True))
            self.child_button = gui.add_button("First child")
            self.child_button.on_click(lambda _e: self._walk(up=False))
        with gui.add_folder("Cameras"):
            n = len(d.cameras)
            self.view_number = gui.add_number("View", initial_value=0, min=0, max=max(n - 1, 0), step=1,
                                              disabled=n == 0)
            self.view_button = gui.add_button("Go to view", disabled=n == 0)
            self.view_button.on_click(lambda _e: self.go_to_view(int(self.view_number.value)))
            self.photo = gui.add_image(d.cameras[0].image, label="photo") if n and d.cameras[0].image is not None \
                else None
        self.frame_md = gui.add_markdown("")

    # -- actions (called by the GUI, usable from Python) ----------------------------------------------
    def set_level(self, level: int) -> None:
        with self._lock:
            top = self.data.levels[-1] if self.data.levels else 0
            level = max(0, min(int(level), top))
            if level == self.state.level:
                return
            self.state.level = level
            if self.level.value != level:
                self.level.value = level
            self._draw_field()

    def ask(self, text: str) -> None:
        from lego_graph.errors import LegoGraphError
        from lego_graph.query import query

        text = (text or "").strip()
        if not text or self.data.graph is None:
            return
        with self._lock:
            self.state.query = text
            try:
                res = query(self.data.graph, text, encoder=self._encoder)
            except LegoGraphError as exc:
                self.state.highlighted = []
                self.state.answer = f"cannot answer: {exc}"
                self.answer_md.content = self.state.answer
                self._draw_field()
                return
            hits = list(res.results[:1] if res.mode == "chain" else res.results)
            if getattr(res, "no_match", False) or not hits:
                self.state.highlighted = []
                self.state.answer = f"nothing in this scene matches {text!r}"
            else:
                self.state.highlighted = [h.node_id for h in hits]
                self.state.answer = "\n".join(f"- {_path_text(h)} (score {h.score:.2f})" for h in hits[:8])
            self.answer_md.content = self.state.answer
            self._draw_field()
            if self.state.highlighted:
                self.select(self.state.highlighted[0], move=True)

    def clear(self) -> None:
        with self._lock:
            self.state.highlighted, self.state.query, self.state.answer = [], "", ""
            self.answer_md.content = ""
            self.server.scene.remove_by_name("/edges") if hasattr(self.server.scene, "remove_by_name") else None
            self._draw_field()

    def select(self, node_id: int | None, *, move: bool = False) -> None:
        g = self.data.graph
        with self._lock:
            self.state.selected = node_id
            if node_id is None or g is None:
                self.node_md.content = "Click a segment in the scene."
                return
            n = g.node(int(node_id))
            views = ", ".join(f"{v.name or v.view} ({v.score:.2f})" for v in n.best_views[:3]) or "none"
            size = n.bbox_max - n.bbox_min
            self.node_md.content = "\n".join([
                f"**{n.label or 'node'} #{n.id}**, level {n.level}",
                f"- parent: {n.parent if n.parent is not None else 'the scene'}",
                f"- children: {', '.join(map(str, n.children)) or 'none'}",
                f"- {n.n_gaussians:,} Gaussians, extent {size[0]:.3f} x {size[1]:.3f} x {size[2]:.3f}",
                f"- best views: {views}",
            ])
            self._draw_edges(n)
            if move and n.best_views:
                self.go_to_view(n.best_views[0].view, look_at=n.centroid)

    def _draw_edges(self, n) -> None:
        g = self.data.graph
        others = [m for m in g.neighbours(n.id) if m not in n.children and m != n.parent]
        if not others:
            return
        pts = np.array([[n.centroid, g.node(int(m)).centroid] for m in others], np.float32)
        self.server.scene.add_line_segments("/edges", pts, colors=(230, 60, 30), line_width=2.0)

    def _walk(self, *, up: bool) -> None:
        g = self.data.graph
        if g is None or self.state.selected is None:
            return
        n = g.node(int(self.state.selected))
        target = n.parent if up else (n.children[0] if n.children else None)
        if target is not None:
            self.select(int(target))

    def go_to_view(self, i: int, look_at: np.ndarray | None = None) -> None:
        cams = self.data.cameras
        if not cams:
            return
        i = max(0, min(int(i), len(cams) - 1))
        cam = cams[i]
        self.view_number.value = i
        with self._lock:
            self.state.view = i
            for client in self.server.get_clients().values():
                self._sit_at(client, i, look_at)
            if self.photo is not None and cam.image is not None:
                self.photo.image = cam.image

    def _on_connect(self, client) -> None:
        """A new tab starts at the overview: the capture's camera farthest from the field's centre."""
        cams = self.data.cameras
        if cams:
            centre = self.data.means.mean(0)
            self._sit_at(client, int(np.argmax([np.linalg.norm(c.position - centre) for c in cams])))

    def _on_click(self, event) -> None:
        gaussian = self.data.pick(np.asarray(event.ray_origin), np.asarray(event.ray_direction))
        level = self.state.level or (self.data.levels[0] if self.data.levels else 0)
        self.select(self.data.node_at(gaussian, level) if gaussian is not None else None)

    def wait_for_client(self, timeout: float = 30.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.server.get_clients():
                return True
            time.sleep(0.05)
        return False
