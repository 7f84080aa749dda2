"""A picture of fitted people: the meshes posed from ``smplx`` stream records, rendered into
some of the rig's views (CPU rasterizer, studio room), tiled into one PNG.

Each person is drawn in its track's colour (the palette of the studio's contact sheet), so
the picture shows what a client driving avatars from the stream would draw. Pixels are the
cameras' own (distortion included by the renderer's projection).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from appliance.errors import ApplianceError


def fitted_sheet(people: list[dict], cameras, path: str | Path, views: tuple[int, ...] = (0, 2, 4),
                 scale: float = 0.5, poser=None) -> Path:
    """Render stream people (``smplx`` message ``people`` items) into ``views`` of ``cameras``."""
    import cv2

    from appliance.fitting.posing import Poser
    from appliance.render import Mesh, Renderer
    from appliance.sim.export import _PALETTE

    if not people:
        raise ApplianceError("fitted sheet: no fitted people in that frame")
    poser = poser or Poser()
    meshes = []
    for k, p in enumerate(people):
        v, f = poser.mesh(p)
        color = np.array(_PALETTE[int(p["id"]) % len(_PALETTE)], dtype=np.uint8)
        meshes.append(Mesh(v.astype(np.float32), f.astype(np.int32), np.broadcast_to(color, v.shape).copy(), instance=k))
    renderer = Renderer(cameras[0].width, cameras[0].height, room=True)
    tiles = []
    for i in views:
        if i >= len(cameras):
            continue
        img = np.ascontiguousarray(renderer.render(cameras[i], meshes).rgb[..., ::-1])
        if scale != 1.0:
            img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        cv2.putText(img, f"camera {cameras[i].name}", (10, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2)
        tiles.append(img)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.concatenate(tiles, axis=1)):
        raise ApplianceError(f"{path}: cannot write the picture")
    return path
