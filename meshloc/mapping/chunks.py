"""The chunk files of a map build: ``MAP/work/chunks/chunk_00012.npz``, one per batch of views.

A chunk file is written (atomically) once its views are rendered and described, and marks
them done for ``--resume``. Besides the view ids, global descriptors, timings and (prefixed
``f_``) the views' local features, it records the build's config hash and the fingerprint of
the descriptor state it was described with: a chunk is reused only when both match the
build that finds it, so a map never mixes chunks of two builds or of two fitted states.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from meshloc.mapping.workers import ChunkResult, ViewBatch
from meshloc.util.files import atomic_path

CHUNKS_DIR = "chunks"


def chunk_name(k: int) -> str:
    return f"chunk_{k:05d}.npz"


def write_chunk(path: Path, res: ChunkResult, chash: str, dkey: str) -> None:
    """Write the chunk file of ``res`` for the build ``chash`` and descriptor fingerprint ``dkey``."""
    extra: dict[str, np.ndarray] = {}
    if res.features is not None:  # the chunk's local features, prefixed "f_"
        extra = {f"f_{k}": v for k, v in res.features.arrays().items()}
        extra.update(extract_s=np.float64(res.features.extract_s), lift_s=np.float64(res.features.lift_s))
    with atomic_path(path) as tmp:  # not fsynced: a chunk lost in a crash is redone; finalize fsyncs the map
        with open(tmp, "wb") as f:
            np.savez(f, ids=res.ids, descriptors=res.descriptors.astype(np.float32),
                     config_hash=np.str_(chash), descriptor_fingerprint=np.str_(dkey),
                     render_s=np.float64(res.render_s), describe_s=np.float64(res.describe_s), **extra)


def chunk_ok(path: Path, batch: ViewBatch, dim: int, chash: str, dkey: str, local: bool = False) -> bool:
    """Whether the chunk file holds ``batch``, described by the build ``chash`` with the descriptor
    state of fingerprint ``dkey`` (and, with ``local``, the views' local features)."""
    if not path.is_file():
        return False
    try:
        with np.load(path) as z:
            ok = (str(z["config_hash"]) == chash and str(z["descriptor_fingerprint"]) == dkey
                  and np.array_equal(z["ids"], batch.ids) and z["descriptors"].shape == (len(batch), dim)
                  and z["descriptors"].dtype == np.float32)
            if local:  # the local features of every view came with it
                ok = ok and "f_counts" in z.files and len(z["f_counts"]) == len(batch)
            return ok
    except (OSError, ValueError, KeyError, EOFError):
        return False  # an unreadable chunk (or one without these records: an older build) is redone
