"""Geometry: cameras, poses, frames, scenes and the 2D-3D solvers.

Holds: The geometry core: COLMAP cameras, world->camera poses, GeoFrame (WGS84 <-> CRS <-> local),
  the mesh scene, depth lifting, PnP solvers and the pose covariance.
May import: util, errors, renderers (its camera and mesh types are the base of Camera and
  MeshScene).
"""
