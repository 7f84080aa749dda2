"""Multi-person total motion capture appliance (library).

Subpackages, one per stage or concern (algorithm stages take and return arrays and
never import the bus):

- ``geometry``     cameras, rig calibration I/O, projection, triangulation
- ``skeletons``    joint names, limb/PAF pairs and conversions (BODY25, Shelf, SMPL-X, hands, face)
- ``datasets``     readers/writers for the 4D Association layout and ground truth
- ``association``  4D body association (parsing / cross-view / temporal edges, limb bundles, tracks)
- ``evaluation``   PCP and other metrics
- ``bootstrap``    hand and face RoIs and double-check NMS
- ``bodymodels``   parametric body models (anny, optional SMPL-X)
- ``fitting``      two-stage parametric fitting
- ``feedback``     model rendering into views and soft visibility masks
- ``render``       CPU rasterizer shared by the studio simulator and feedback
- ``inference``    batched detector service back-ends (onnxruntime / TensorRT)
- ``capture``      camera grabbers (V4L2, Aravis, USB trigger)
- ``sim``          the synthetic studio: people, motions, rig, detection simulator
- ``bus``          Zenoh sessions, key expressions, msgpack codecs and schemas
- ``service``      service base class and the process supervisor
- ``viz``          rerun logging
- ``commands``     the ``appliance`` console script's subcommands
"""

__version__ = "0.1.0"
