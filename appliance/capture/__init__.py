"""Camera capture: sources (OpenCV / V4L2 devices and video files) and trigger sequence numbers.

- :mod:`appliance.capture.opencv_source`: :class:`OpenCVSource` (RGB frames, clear errors).
- :mod:`appliance.capture.trigger`: :class:`TriggerClock` (host arrival time -> the rig's
  trigger ``seq``, for hardware-synchronized cameras).

The grabber process is ``services/grabber.py``; Aravis (GigE Vision) sources follow.
"""
