"""A localhost control endpoint for scripted cameras (``z3d view --control-port P``).

It drives the viewer through the same server-side calls a GUI event makes, so a test or a
benchmark can move the virtual camera and read back exactly what was predicted and shown:

- ``GET /state``: :meth:`ViewerApp.state` as JSON (the shown prediction's request id,
  camera, settings, latency, panel digest; the latest error and the request it belongs to
  (``error_request``); the running request);
- ``POST /camera`` ``{"cam_from_world": 4x4, "K": 3x3?}``: move the virtual camera there
  (OpenCV world -> camera; ``K`` in source-image pixels, default unchanged) and predict;
  answers ``{"request_id": n}``;
- ``POST /snap`` ``{"index": i}``: snap to the i-th listed camera;
- ``POST /settings`` ``{"method"?, "steps"?, "samples"?}``: set the GUI's controls and predict;
- ``POST /save``: press both save buttons; answers ``{"prediction": dir, "camera": file}``.

It binds 127.0.0.1 only and is off unless asked for.
"""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import numpy as np

from z3d.viewer.app import ViewerApp

__all__ = ["ControlClient", "ControlServer", "wait_until_up"]


def _matrix(doc: dict, key: str, shape: tuple[int, int]) -> np.ndarray | None:
    if doc.get(key) is None:
        return None
    try:
        arr = np.asarray(doc[key], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{key}: not a numeric matrix") from None
    if arr.shape != shape or not np.isfinite(arr).all():
        raise ValueError(f"{key}: expected a finite {shape[0]}x{shape[1]} matrix, got shape {arr.shape}")
    return arr


class ControlServer:
    """Serves the endpoint on ``127.0.0.1:port`` from a background thread (``port=0``: any free one)."""

    def __init__(self, app: ViewerApp, *, port: int = 0) -> None:
        self.app = app
        handler = self._handler()
        self.httpd = ThreadingHTTPServer(("127.0.0.1", port), handler)
        self.httpd.daemon_threads = True
        self.port = int(self.httpd.server_address[1])
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="z3d-view-control")
        self._thread.start()

    def _handler(self) -> type[BaseHTTPRequestHandler]:
        app = self.app

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - keep stderr quiet
                return

            def _reply(self, code: int, payload: dict) -> None:
                body = (json.dumps(payload) + "\n").encode()
                self.send_response(code)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self) -> None:
                if self.path == "/state":
                    self._reply(200, app.state())
                else:
                    self._reply(404, {"error": f"{self.path}: unknown (GET /state)"})

            def do_POST(self) -> None:
                try:
                    length = int(self.headers.get("Content-Length") or 0)
                    doc = json.loads(self.rfile.read(length) or b"{}")
                    if not isinstance(doc, dict):
                        raise ValueError("body: expected a JSON object")
                    if self.path == "/camera":
                        pose = _matrix(doc, "cam_from_world", (4, 4))
                        if pose is None:
                            raise ValueError("cam_from_world: missing")
                        self._reply(200, {"request_id": app.move_camera(pose, K=_matrix(doc, "K", (3, 3)))})
                    elif self.path == "/snap":
                        index = int(doc.get("index", 0))
                        if not 0 <= index < len(app.inputs.cameras):
                            raise ValueError(f"index: {index} is not in [0, {len(app.inputs.cameras)})")
                        self._reply(200, {"request_id": app.snap_to_camera(index)})
                    elif self.path == "/settings":
                        unknown = sorted(set(doc) - {"method", "steps", "samples"})
                        if unknown:
                            raise ValueError(
                                f"body: unknown field(s) {unknown}; known: method, steps, samples"
                            )
                        self._reply(200, {"request_id": app.configure(**doc)})
                    elif self.path == "/save":
                        self._reply(
                            200, {"prediction": str(app.save_prediction()), "camera": str(app.save_camera())}
                        )
                    else:
                        self._reply(
                            404, {"error": f"{self.path}: unknown (POST /camera, /snap, /settings, /save)"}
                        )
                except (ValueError, OSError, json.JSONDecodeError) as err:
                    self._reply(400, {"error": str(err)})

        return Handler

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self._thread.join(5.0)


class ControlClient:
    """The endpoint's client side (stdlib only), for tests, benchmarks and scripts."""

    def __init__(self, port: int) -> None:
        self.base = f"http://127.0.0.1:{port}"

    def _call(self, path: str, payload: dict | None = None, *, timeout: float = 30.0) -> dict:
        import urllib.error
        import urllib.request

        data = None if payload is None else json.dumps(payload).encode()
        request = urllib.request.Request(
            self.base + path, data=data, method="GET" if data is None else "POST"
        )
        try:
            with urllib.request.urlopen(request, timeout=timeout) as response:
                return json.loads(response.read())
        except urllib.error.HTTPError as err:
            raise ValueError(f"{path}: {json.loads(err.read()).get('error', err)}") from None

    def state(self) -> dict:
        return self._call("/state")

    def move(self, cam_from_world: np.ndarray, K: np.ndarray | None = None) -> int:
        payload = {"cam_from_world": np.asarray(cam_from_world).tolist()}
        if K is not None:
            payload["K"] = np.asarray(K).tolist()
        return int(self._call("/camera", payload)["request_id"])

    def snap(self, index: int) -> int:
        return int(self._call("/snap", {"index": index})["request_id"])

    def configure(self, **settings: object) -> int:
        return int(self._call("/settings", dict(settings))["request_id"])

    def save(self) -> dict:
        return self._call("/save", {})

    def wait_shown(self, request_id: int, *, timeout: float = 60.0) -> dict:
        """The shown prediction once it is ``request_id``'s; raises on a reported error or timeout."""
        import time

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            state = self.state()
            shown = state.get("shown") or {}
            if shown.get("request_id") == request_id:
                return shown
            if state.get("error") and state.get("error_request") == request_id:
                raise RuntimeError(f"request {request_id}: {state['error']}")
            time.sleep(0.05)
        raise TimeoutError(f"request {request_id}: not shown within {timeout:.0f} s")


def wait_until_up(port: int, *, process=None, timeout: float = 90.0) -> ControlClient:
    """A client once ``127.0.0.1:port`` answers ``/state`` (fails early if ``process`` exits)."""
    import time

    client = ControlClient(port)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process is not None and process.poll() is not None:
            raise RuntimeError(f"the viewer exited with code {process.returncode} before serving")
        try:
            client.state()
            return client
        except OSError:
            time.sleep(0.2)
    raise TimeoutError(f"127.0.0.1:{port}: the control endpoint did not answer within {timeout:.0f} s")
