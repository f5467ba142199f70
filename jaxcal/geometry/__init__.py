"""The camera model: the division model on points, warps, two-view geometry."""
