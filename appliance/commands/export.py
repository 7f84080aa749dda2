"""``appliance export RECORDING --format amass|bvh --out DIR``: per-person motion files.

Reads a recording of the ``smplx`` stream (services/stream_recorder.py) and writes one file
per tracked person into DIR: ``person_<id>.npz`` (AMASS-style: poses, trans, betas, gender,
mocap_frame_rate, plus expression and joints) or ``person_<id>.bvh`` (SMPL-X hierarchy,
offsets from the fitted shape, centimetres, Y up) for Blender, Unity and Maya. Formats:
appliance/client/export.py. ``--rigid``: BVH with rest offsets only (position channels on
the root alone). Prints the files written.
"""

from __future__ import annotations


def register(sub, groups) -> None:
    p = sub.add_parser("export", help="recording -> AMASS-style .npz or BVH per person", description=__doc__)
    p.add_argument("recording", help="a recording file (services/stream_recorder.py)")
    p.add_argument("--format", choices=("amass", "bvh"), required=True, help="amass (.npz) or bvh")
    p.add_argument("--out", required=True, help="output folder (created)")
    p.add_argument("--rigid", action="store_true", help="BVH: rest offsets only (root position channels)")
    p.set_defaults(func=run)


def run(args) -> int:
    from appliance.client.export import export_recording

    for path in export_recording(args.recording, args.format, args.out, rigid=args.rigid):
        print(path)
    return 0
