"""Rotations (SO(3)), the official camera, homographies, crop geometry and the ray-cast renderer."""
