"""The presets moved to the library (``diffrad._pipeline._presets``)."""

from .._pipeline._presets import DEFAULT_QUALITY, QUALITY, Quality, quality

__all__ = ["DEFAULT_QUALITY", "QUALITY", "Quality", "quality"]
