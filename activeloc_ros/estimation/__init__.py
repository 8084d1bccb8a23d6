"""Estimation: the stereo sensor model, the world-frame Kalman filter, the pixel-space filter."""
