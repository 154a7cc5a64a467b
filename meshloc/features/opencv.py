"""Classical features from OpenCV: SIFT (L2) and ORB (Hamming), Lowe ratio test + mutual check."""

from __future__ import annotations

from functools import cached_property
from typing import Any

import cv2
import numpy as np

from meshloc.features import Features, Matcher, Matches, to_gray


def ratio_mutual_match(desc0: np.ndarray, desc1: np.ndarray, norm: int, ratio: float) -> tuple[np.ndarray, ...]:
    """Indices (i0, i1) and scores (1 - d1/d2) of pairs passing the ratio test 0->1 and being mutual NNs."""
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))
    if desc0 is None or desc1 is None or len(desc0) < 1 or len(desc1) < 2:
        return empty
    bf = cv2.BFMatcher(norm, crossCheck=False)
    knn = bf.knnMatch(desc0, desc1, k=2)
    back = np.array([m.trainIdx for m in bf.match(desc1, desc0)], np.int64)  # NN of each desc1 in desc0
    i0, i1, sc = [], [], []
    for pair in knn:
        if len(pair) < 2:
            continue
        a, b = pair
        # ratio on distances (not squared): Lowe's test; b.distance == 0 only if a is 0 too
        if a.distance < ratio * b.distance and back[a.trainIdx] == a.queryIdx:
            i0.append(a.queryIdx)
            i1.append(a.trainIdx)
            sc.append(1.0 - a.distance / b.distance)
    if not i0:
        return empty
    return np.array(i0, np.int64), np.array(i1, np.int64), np.array(sc, np.float32)


class _OpenCVMatcher(Matcher):
    norm: int = cv2.NORM_L2
    ratio: float = 0.8

    def _make_detector(self) -> Any:
        raise NotImplementedError

    @cached_property
    def detector(self) -> Any:
        return self._make_detector()

    def _detect(self, image: np.ndarray):
        kps, desc = self.detector.detectAndCompute(to_gray(image), None)
        if not kps:
            dtype = np.uint8 if self.norm == cv2.NORM_HAMMING else np.float32
            return np.zeros((0, 2)), np.zeros(0), np.zeros((0, self.detector.descriptorSize()), dtype), {}
        pts = np.array([k.pt for k in kps], np.float64) + self._centre_offset(kps)
        extra = {
            "scales": np.array([k.size for k in kps], np.float32),
            "oris": np.deg2rad(np.array([k.angle for k in kps], np.float32)),
        }
        return pts, np.array([k.response for k in kps], np.float32), desc, extra

    def _centre_offset(self, kps) -> np.ndarray | float:
        """What to add to ``KeyPoint.pt`` for COLMAP coordinates (OpenCV centres pixels at integers)."""
        return 0.5

    def match_features(self, f0: Features, f1: Features) -> Matches:
        i0, i1, sc = ratio_mutual_match(f0.descriptors, f1.descriptors, self.norm, self.ratio)
        return Matches.from_indices(f0, f1, i0, i1, sc)


class SiftMatcher(_OpenCVMatcher):
    name = "sift"
    family = "sift"

    def _make_detector(self) -> Any:
        # precise upscale: the default 2x first octave reports every keypoint 0.25 px too far right
        # and down (measured on Gaussian blobs at known positions; see tests)
        return cv2.SIFT_create(nfeatures=self.max_keypoints, enable_precise_upscale=True)


class OrbMatcher(_OpenCVMatcher):
    name = "orb"
    family = "orb"
    norm = cv2.NORM_HAMMING
    scale_factor = 1.2

    def _stored_descriptors(self, descriptors: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(descriptors, np.uint8)  # binary: Hamming distance

    def _make_detector(self) -> Any:
        # FAST threshold lowered from 20: rendered views are often low-contrast
        return cv2.ORB_create(nfeatures=self.max_keypoints, scaleFactor=self.scale_factor, fastThreshold=10)

    def _centre_offset(self, kps) -> np.ndarray:
        # ORB scales level-l pixel indices by f**l without the pixel-centre shift, so the centre of
        # a level-l pixel is half a *level* pixel, 0.5 * f**l, from its reported position
        level = np.array([k.octave for k in kps], np.float64)
        return 0.5 * self.scale_factor ** level[:, None]
