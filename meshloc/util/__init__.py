"""Small helpers shared by every room.

Holds: Foundation helpers every room uses: atomic (and durable) file writes and hashes, the
  output-folder lock, image files and the one image check, paths confined to their folder (paths),
  torch helpers (threads, checkpoints), presets as dicts, the folder manifest convention.
May import: meshloc.errors.
"""
