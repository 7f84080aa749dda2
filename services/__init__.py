"""One thin module per appliance process (``python -m services.<name> --config FILE [--section NAME]``).

Each module documents its inputs (keys), outputs (keys) and settings at the top; none imports
another. Bus keys: appliance.bus.keys; message types: appliance.bus.schemas.

- router: the Zenoh router every other service connects to (loopback endpoint).
- replay_source: a 4D Association layout dataset -> calibration + per-frame body detections.
- association: body detections -> tracked 3D BODY25 skeletons (appliance.association).
- recorder: skeletons -> JSON Lines file (the ``appliance replay`` output format).
- rerun_logger: calibration, detections, skeletons -> rerun (.rrd file or viewer).
"""
