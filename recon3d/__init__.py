"""recon3d: marker-based motion reconstruction of constrained rigid-segment systems."""

__version__ = "0.1.0"
