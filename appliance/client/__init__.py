"""Client side of the appliance: receive a studio's SMPL-X stream, pose people, drive avatars, export.

- :class:`StudioClient` (appliance.client.studio): connect to a studio, frames as dataclasses.
- :mod:`appliance.client.vmc`: poses -> VMC protocol (Unity humanoid bones) for avatar apps.
- :mod:`appliance.client.export`: recordings -> AMASS-style .npz and BVH.
- :mod:`appliance.client.smoothing`: One Euro smoothing of the stream (less jitter, some lag).
- :mod:`appliance.client.interpolation`: poses between the stream's frames (avatars drawn faster).
Guide: docs/clients.md.
"""

from appliance.client.frames import Frame, Person, decode_frame
from appliance.client.studio import StudioClient, StudioConnectionError

__all__ = ["Frame", "Person", "StudioClient", "StudioConnectionError", "decode_frame"]
