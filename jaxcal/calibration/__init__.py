"""From frames to calibrations: predictor, plumb lines, fusion, result type, exports, video."""
