"""The default detector geometry (DESIGN.md), in a module that imports nothing, so the
command line can print it in ``--help`` without loading numpy."""

DEFAULT_SDD = 1000.0  # mm, source to detector
DEFAULT_PIXEL_SPACING = (1.6, 1.6)  # mm (du, dv)
DEFAULT_SHAPE = (128, 128)  # (H, W)
DEFAULT_SOD = 700.0  # mm, source to object
