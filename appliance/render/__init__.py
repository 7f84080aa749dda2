"""CPU rendering of people and the studio room: RGB, instance mask and depth per view.

Public API::

    from appliance.render import Mesh, Renderer, RenderResult, point_visibility, Room
    renderer = Renderer(width, height, room=True)
    res = renderer.render(camera, [Mesh(vertices, faces, colors, instance=0), ...])
    res.rgb (H, W, 3) uint8; res.instance (H, W) int16 (-1 room/background);
    res.depth (H, W) float32 camera-frame z in metres (room included), inf where nothing.

See :mod:`appliance.render.renderer` for conventions and :mod:`appliance.render.rasterizer`
for the algorithm (numba, OpenCV pixel centres, distortion applied per vertex).
"""

from appliance.render.mesh import Mesh
from appliance.render.renderer import RenderResult, Renderer, point_visibility
from appliance.render.room import Room

__all__ = ["Mesh", "Renderer", "RenderResult", "Room", "point_visibility"]
