"""Meshes: files in, files out, floor plans and texturing.

Holds: Mesh files <-> MeshScene: one reader per format (PLY, OBJ+MTL, glTF, tile folders), writers,
  floor plans -> room meshes, and texturing from posed images (colorize).
May import: geometry, util, errors, renderers.
"""
