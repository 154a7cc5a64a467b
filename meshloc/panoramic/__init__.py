"""Panoramic queries: panorama-to-panorama retrieval, the face re-rank and a metric pose.

>>> describer = retrieval.create_panorama_descriptor("gem-xfeat", retrieval.StripSpec(width=512))
>>> db = PanoramaDatabase.render(renderer, Camera.equirectangular(512), poses, describer)
>>> loc = PanoramicLocalizer(db, describer, FaceReranker("sift"), top_k=10)
>>> res = loc.localize(pano_rgb, Camera.equirectangular(512))     # coarse -> fine -> pose
>>> res.pose.status, res.pose.pose, res.coarse_ranking, res.fine_ranking

The whole-panorama descriptor (the strip, registered as ``"pano-strip"``) is
:mod:`meshloc.retrieval.strip`'s. Stages (one module each): :mod:`~meshloc.panoramic.faces`
(exact pinhole faces of a panorama), :mod:`~meshloc.panoramic.coarse` (the database
panoramas, top-K, prior filter), :mod:`~meshloc.panoramic.fine` (face matching +
fundamental-matrix inliers, yaw offsets), :mod:`~meshloc.panoramic.pose` (lifting through
the candidate's depth, generalized PnP, the no_fix gate, the pipeline, whole dataset
folders), :mod:`~meshloc.panoramic.verify` (render-and-compare at the pose, before ok),
:mod:`~meshloc.panoramic.recall` (Recall@N), :mod:`~meshloc.evaluation.panoramas`
(the indoor fold protocol with panorama queries), :mod:`~meshloc.synth.street` (the
forward/backward street scenario for tests and benchmarks). Rig queries are read by
:mod:`meshloc.datasets.rig`; a panoramic map is built with ``meshloc map build --panorama``
(:meth:`meshloc.mapping.MapConfig.panoramic`) and read back with
:meth:`PanoramaDatabase.from_map`.

Holds: Panoramic and rig queries: panorama faces, coarse panorama retrieval, face re-rank,
  generalized metric pose.
May import: geometry, meshes, datasets, features, retrieval, mapping, localization, indoor, util,
  errors, renderers.
"""

from meshloc.panoramic.coarse import CoarseResult, PanoramaDatabase, PanoramaIndex
from meshloc.panoramic.faces import (Face, FaceLayout, FaceSampler, compose_panorama, face_to_pano, make_face,
                                     pano_to_face, resample_face)
from meshloc.panoramic.fine import CandidateScore, FaceReranker, FineConfig, FineResult, QueryViews
from meshloc.panoramic.pose import (PanoramaPose, PanoramicLocalizer, PanoramicResult, estimate_pose,
                                    localize_dataset)
from meshloc.panoramic.recall import (RECALL_NS, RecallReport, compare, merge_rankings, positives_by_distance,
                                      positives_by_frames, recall_at_n)
from meshloc.panoramic.verify import RenderCheck, RenderCheckConfig, RenderChecker

__all__ = [
    "RECALL_NS", "CandidateScore", "CoarseResult", "Face", "FaceLayout", "FaceReranker", "FaceSampler", "FineConfig",
    "FineResult", "PanoramaDatabase", "PanoramaIndex", "PanoramaPose", "PanoramicLocalizer", "PanoramicResult",
    "QueryViews", "RecallReport", "RenderCheck", "RenderCheckConfig", "RenderChecker", "compare", "compose_panorama", "estimate_pose", "face_to_pano", "localize_dataset",
    "make_face", "merge_rankings", "pano_to_face", "positives_by_distance", "positives_by_frames", "recall_at_n",
    "resample_face",
]
