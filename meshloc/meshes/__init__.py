"""Meshes: files in, files out, floor plans and texturing.

Holds: Mesh files <-> MeshScene: one reader per format (PLY, OBJ+MTL, glTF, tile folders, 3D Tiles,
  CityJSON), writers (PLY, GLB, 3D Tiles, CityJSON), floor plans -> room meshes, and texturing from
  posed images (colorize).
May import: geometry, util, errors, renderers.
"""
