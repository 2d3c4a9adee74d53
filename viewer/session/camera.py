"""The camera of one tab: straight down on the target (viser has no orthographic camera: a
narrow field of view, +y up), framing its history, its future and the road ahead."""

from __future__ import annotations

import numpy as np

from viewer.draw import SceneDrawing
from viewer.session.common import CAMERA_FOV_RAD


def aim_camera(cam, d: SceneDrawing, target: int | None = None, step: int | None = None) -> None:
    """Point ``cam`` (a tab's ``client.camera``) at drawing ``d``'s view box: of the scene's own
    focal agent and current step, or of agent row ``target`` at current step ``step``."""
    centre, half = d.view_box() if target is None else d.view_box(target, step)
    try:
        aspect = float(cam.aspect) if cam.aspect and np.isfinite(cam.aspect) else 16 / 9
    except Exception:  # noqa: BLE001 - no camera message yet
        aspect = 16 / 9
    tan = np.tan(CAMERA_FOV_RAD / 2)
    # The control panel covers the right ~quarter of a wide window: frame into the rest
    # (fit the box into 70 % of the width and shift the camera so the box sits left of centre).
    height = max(half[1] / tan, half[0] / (tan * max(aspect * 0.7, 0.5)))
    height = float(np.clip(height, 60.0, 900.0))
    shift = 0.15 * 2 * height * tan * aspect if aspect > 1.2 else 0.0
    cx, cy = float(centre[0] + shift), float(centre[1])
    try:
        cam.fov = float(CAMERA_FOV_RAD)
        cam.far = 5000.0
        cam.up_direction = (0.0, 1.0, 0.0)
        cam.position = (cx, cy, height)
        cam.look_at = (cx, cy, 0.0)
    except Exception:  # noqa: BLE001 - the camera of a tab that has not reported yet
        pass
