"""One example from one scan, camera and environment: the Mitsuba scene, the shaded RGB, the observation maps, the denoiser, the 3D points."""
