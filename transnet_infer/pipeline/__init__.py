"""The two stages' geometry and data preparation: camera rays, crops, input normalisation, point
sampling and rotation recovery. Pure numpy (and opencv for the crops); no model runs here.
"""

# Stage 2's z within this many degrees of the normal of the plane an instance stands on takes the
# normal (``support.support_plane``; ``Estimator(upright_within=...)``): chosen on training scenes
# (docs/RESULTS.md, "z from the support plane"); a lying object (90 degrees off) keeps the network's.
# Here, not in support.py, so that the command line reads it without importing numpy.
DEFAULT_UPRIGHT_WITHIN = 30.0
