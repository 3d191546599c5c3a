"""The two stages' geometry and data preparation: camera rays, crops, input normalisation, point
sampling and rotation recovery. Pure numpy (and opencv for the crops); no model runs here.
"""
