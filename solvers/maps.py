"""Painted (u, v) maps a plan names: boundary regions and material variation
(the texture convention of facepetsc.texture)."""

from facepetsc import texture
from facepetsc.errors import InputError

__all__ = ["read_map", "variation_factor"]

MIN_MAP_PIXELS = 8


def read_map(path, what):
    """A painted (u, v) map as RGB; refused when too small to hold a region.

    Maps scale to the mesh's (u, v) box (facepetsc.texture), so any larger
    size and aspect ratio is valid."""
    rgb = texture.read_rgb(path)
    if min(rgb.shape[:2]) < MIN_MAP_PIXELS:
        raise InputError(f"plan: {what} {path} is {rgb.shape[1]}x{rgb.shape[0]} pixels; "
                         f"a map needs at least {MIN_MAP_PIXELS} pixels each way")
    return rgb


def variation_factor(path, uv, tris, variation):
    """Per-triangle factor 1 + variation * (2 g - 1), g in [0, 1] the map's grey
    value at the triangle's centroid (mid grey = 1; the texture convention of
    facepetsc.texture)."""
    rgb = read_map(path, "material map").astype(float)
    grey = rgb.mean(axis=2) / 255.0
    centroids = uv[tris].mean(axis=1)
    g = texture.sample(grey, centroids, uv.min(axis=0), uv.max(axis=0))
    return 1.0 + variation * (2.0 * g - 1.0)
