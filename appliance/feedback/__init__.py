"""Feedback (paper section "Feedback Mechanism"): the previous frame's people rendered into
every view, softened by a distance transform, reweight the next frame's temporal edges.

- :mod:`appliance.feedback.proxy`: a capsule body proxy of BODY25 skeletons (until the
  fitting stage's models are rendered instead).
- :mod:`appliance.feedback.masks`: z-buffered instance masks per view, soft occupancy
  ``tau``, and the reweighting ``z^k(c) <- tau^k(c) / sum_i tau^i(c) z^k(c)``.

Used by the Associator (``[association] feedback = 1``, or masks passed to ``step``).
"""
