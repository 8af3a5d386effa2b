"""model: the DiffHuman networks, diffusion, training, sampling and evaluation (torch).

Never imports mitsuba: examples are read through dataprep.format.schema / dataprep.format.exr (numpy + OpenEXR).
"""
