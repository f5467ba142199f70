"""The camera model: the division model on points, warps, two-view geometry."""

# The order of the four numbers in every array, record and table; here, apart from the modules
# that import jax, so that the command lines can name them before jax loads.
PARAMETER_NAMES = ("f", "cx", "cy", "lam")
