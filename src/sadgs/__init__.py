"""sadgs: queryable 3D semantic Gaussian fields (SAD-GS) from posed photos."""

__version__ = "0.1.0"
