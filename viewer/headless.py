"""A minimal browser stand-in: a websocket client that viser accepts as a real tab.

viser registers a client once it reports its camera; this sends one ViewerCameraMessage, then
drains (and counts) what the server sends. ``click(ray_origin, ray_direction)`` sends a scene
click exactly as the browser does. Used by the tests and by ``python -m viewer.latency``.
"""

from __future__ import annotations

import threading
import time

import msgspec


def ws_url(target: int | str, host: str = "127.0.0.1", token: str | None = None) -> str:
    """The websocket URL of a viewer: ``target`` is its page URL (``app.url``, with ``?token=``)
    or a port (then ``token`` is passed in the query string)."""
    from urllib.parse import urlsplit

    if isinstance(target, str):
        u = urlsplit(target)
        scheme = "wss" if u.scheme == "https" else "ws"
        return f"{scheme}://{u.netloc}/" + (f"?{u.query}" if u.query else "")
    return f"ws://{host}:{int(target)}/" + (f"?token={token}" if token else "")


class HeadlessClient:
    """``target``: the viewer's URL (``app.url``: it carries the token) or a port plus ``token``."""

    def __init__(
        self,
        target: int | str,
        host: str = "127.0.0.1",
        width: int = 1280,
        height: int = 800,
        fov_rad: float = 0.42,
        token: str | None = None,
    ) -> None:
        import viser
        from websockets.sync.client import connect
        from websockets.typing import Subprotocol

        self.ws = connect(
            ws_url(target, host, token),
            subprotocols=[Subprotocol(f"viser-v{viser.__version__}")],
            max_size=None,
            open_timeout=20,
        )
        self.received_bytes = 0
        self.received_frames = 0
        self.last_frame_time = 0.0
        self._closed = False
        self._thread = threading.Thread(target=self._drain, name="headless-viser-client", daemon=True)
        self._thread.start()
        self._send(
            {
                "type": "ViewerCameraMessage",
                "wxyz": [1.0, 0.0, 0.0, 0.0],
                "position": [0.0, 0.0, 200.0],
                "fov": fov_rad,
                "near": 0.1,
                "far": 5000.0,
                "image_height": height,
                "image_width": width,
                "look_at": [0.0, 0.0, 0.0],
                "up_direction": [0.0, 1.0, 0.0],
            }
        )

    def _send(self, msg: dict) -> None:
        self.ws.send(msgspec.msgpack.encode(msg))

    def _drain(self) -> None:
        try:
            while True:
                data = self.ws.recv()
                self.received_bytes += len(data)
                self.received_frames += 1
                self.last_frame_time = time.perf_counter()
        except Exception:  # noqa: BLE001 - closed
            self._closed = True

    def click(self, ray_origin, ray_direction, screen_pos=(0.5, 0.5)) -> None:
        self._send(
            {
                "type": "ScenePointerMessage",
                "event_type": "click",
                "ray_origin": list(map(float, ray_origin)),
                "ray_direction": list(map(float, ray_direction)),
                "screen_pos": [list(screen_pos)],
                "modifier": None,
            }
        )

    def close(self) -> None:
        try:
            self.ws.close()
        except Exception:  # noqa: BLE001
            pass
        self._thread.join(2.0)


def start_tool_app(scenes, checkpoint, compare_checkpoint, **kwargs):
    """A ViewerApp for the offline tools (latency, screenshot): free port, no session recording,
    recordings into a temporary folder. ``scenes`` None: the bundled sample scenes."""
    import tempfile
    from pathlib import Path

    from pih.paths import sample_scenes_dir
    from viewer.app import ViewerApp

    return ViewerApp(
        scenes or sample_scenes_dir(),
        checkpoint=checkpoint,
        compare_checkpoint=compare_checkpoint,
        port=0,
        session_recording=False,
        record_dir=Path(tempfile.mkdtemp(prefix="pih-rec-")),
        **kwargs,
    ).start()


def open_scene(app, scene_name: str, compare: bool = False, timeout: float = 60.0):
    """Wait for the first tab, show the scenario folder ``scene_name`` in it (compare mode if asked)
    and return its session; a name the catalog does not hold raises ValueError naming the choices."""
    names = [e.path.name for e in app.catalog.entries]
    if scene_name not in names:
        raise ValueError(
            f"no scene {scene_name!r} under {app.catalog.root}; have {', '.join(names[:8])}"
            + (", ..." if len(names) > 8 else "")
        )
    s = app.wait_for_session(timeout=timeout)
    s.select(names.index(scene_name))
    if compare:
        s.set_compare(True)
    return s
