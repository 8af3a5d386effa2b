"""dataprep: textured human scans + HDRIs -> shaded images and pixel-aligned observation sets.

The pipeline reads top to bottom: scans (load, validate) -> clean -> canonical (frame, scale)
-> scene (Mitsuba) -> observe (front/back maps) + shade (path-traced RGB) -> exr/schema (write).
"""
