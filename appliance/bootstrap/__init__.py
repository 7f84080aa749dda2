"""Hand and face bootstrapping (paper section "Hand and Face Bootstrapping").

- :mod:`appliance.bootstrap.rois`: coarse hand RoIs in every view from the 3D skeletons
  (a sphere of constant radius around the extrapolated hand centre, projected).
- :mod:`appliance.bootstrap.hand_association`: the double-check NMS that gives each hand box
  found in those RoIs to one (person, side), with the cross-modality (zeta) and cross-scale
  (xi) consistency scores.

Both take and return arrays (pixels, world metres); neither touches the bus. Face RoIs and
the bootstrapping service follow.
"""
