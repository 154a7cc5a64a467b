"""Matchers whose weights are not installed: LoFTR and DeDoDe (kornia's networks), RoMa and
SuperPoint+LightGlue (selectable, but no implementation here).

Weights come from ``weights=PATH`` or ``$MESHLOC_WEIGHTS_DIR/<name>.pth``; without them,
creating the matcher fails with a message naming the file, never with a download.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from meshloc.util.torch_helpers import image_tensor, load_strict, read_checkpoint, read_state_dict, resolve_device
from meshloc.features import (
    FeatureError,
    Features,
    Matcher,
    Matches,
    check_mask,
    inside_mask,
    missing_weights_error,
    to_gray,
    to_rgb,
    weights_from_env,
)


class _LocalWeightsMatcher(Matcher):
    needs: str  # what file(s), for the error message

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        path = self.weights or weights_from_env(self.name)
        if path is None:
            raise missing_weights_error(self.name, self.needs)
        if not path.exists():
            raise FeatureError(f"{path}: weights not found (needed by {self.name})")
        self.weights_path: Path = path
        self._device = resolve_device(self.device, FeatureError)

    @classmethod
    def is_available(cls) -> bool:
        return weights_from_env(cls.name) is not None


class LoFTRMatcher(_LocalWeightsMatcher):
    """Detector-free: :meth:`extract` keeps LoFTR's backbone maps (no keypoints), matching runs
    the transformers on a pair. Matches have ``idx0 = idx1 = -1``."""

    name = "loftr"
    needs = "a LoFTR checkpoint (e.g. loftr_outdoor.ckpt from zju3dv/LoFTR)"

    @cached_property
    def model(self):
        from kornia.feature import LoFTR

        model = LoFTR(pretrained=None)  # None: build only, download nothing
        # zju3dv's files wrap the weights as {"state_dict": {"matcher.<key>": ...}}; LoFTR's own
        # load_state_dict strips "matcher."
        state = read_state_dict(self.weights_path, FeatureError)
        load_strict(model, state, self.weights_path, FeatureError, "LoFTR", allow_missing_buffers=True)
        return model.to(self._device)

    def extract(self, image: np.ndarray, mask: np.ndarray | None = None) -> Features:
        f = super().extract(image)
        if mask is not None:
            # no keypoints to filter yet: the mask applies to the matches
            f.extra["mask"] = check_mask(mask, (f.image_size[1], f.image_size[0]))
        return f

    def _detect(self, image: np.ndarray):
        x = torch.from_numpy(to_gray(image)).to(self._device)[None, None].float() / 255.0
        with torch.inference_mode():
            maps = self.model.extract_features(x)
        return np.zeros((0, 2)), np.zeros(0), np.zeros((0, 0), np.float32), {"loftr": maps}

    def match_features(self, f0: Features, f1: Features) -> Matches:
        with torch.inference_mode():
            out = self.model({"features0": f0.extra["loftr"], "features1": f1.extra["loftr"]})
        # LoFTR's keypoints already put pixel centres at +0.5 (COLMAP), so they only scale
        k0 = out["keypoints0"].double().cpu().numpy() * np.asarray(f0.extra["scale"])
        k1 = out["keypoints1"].double().cpu().numpy() * np.asarray(f1.extra["scale"])
        none = np.full(len(k0), -1, np.int64)
        m = Matches(k0, k1, out["confidence"].float().cpu().numpy(), none, none.copy())
        keep = np.ones(len(m), bool)
        for f, k in ((f0, k0), (f1, k1)):
            if "mask" in f.extra:
                keep &= inside_mask(k, f.extra["mask"])
        return m.select(keep)


class DeDoDeMatcher(_LocalWeightsMatcher):
    """DeDoDe L detector + B descriptor (kornia), matched by dual-softmax mutual NN as in DeDoDe."""

    name = "dedode"
    needs = (
        "a file with {'detector': state_dict, 'descriptor': state_dict}, or a folder holding "
        "dedode_detector_L*.pth and dedode_descriptor_B.pth (Parskatt/DeDoDe releases)"
    )
    inv_temperature = 20.0
    threshold = 0.01

    def _state_dicts(self) -> tuple[tuple[dict, Path], tuple[dict, Path]]:
        p = self.weights_path
        if p.is_dir():
            det = sorted(p.glob("dedode_detector_L*.pth"))
            desc = sorted(p.glob("dedode_descriptor_B*.pth"))
            if not det or not desc:
                raise FeatureError(f"{p}: needs dedode_detector_L*.pth and dedode_descriptor_B*.pth")
            return (read_checkpoint(det[-1], FeatureError), det[-1]), (read_checkpoint(desc[0], FeatureError), desc[0])
        ckpt = read_checkpoint(p, FeatureError)
        if not {"detector", "descriptor"} <= ckpt.keys():
            raise FeatureError(f"{p}: expected keys 'detector' and 'descriptor', got {sorted(ckpt)[:4]}")
        return (ckpt["detector"], p), (ckpt["descriptor"], p)

    @cached_property
    def model(self):
        from kornia.feature import DeDoDe

        model = DeDoDe(detector_model="L", descriptor_model="B", amp_dtype=torch.float32)
        (det, det_path), (desc, desc_path) = self._state_dicts()
        load_strict(model.detector, det, det_path, FeatureError, "DeDoDe detector L", allow_missing_buffers=True)
        load_strict(model.descriptor, desc, desc_path, FeatureError, "DeDoDe descriptor B", allow_missing_buffers=True)
        return model.eval().to(self._device)

    def _detect(self, image: np.ndarray):
        with torch.inference_mode():
            k, s, d = self.model(image_tensor(to_rgb(image), self._device), n=self.max_keypoints)
        # DeDoDe returns pixel i at i + 0.5 already (COLMAP)
        return k[0].double().cpu().numpy(), s[0].float().cpu().numpy(), torch.nn.functional.normalize(d[0], dim=-1), {}

    def match_features(self, f0: Features, f1: Features) -> Matches:
        if len(f0) == 0 or len(f1) == 0:
            return Matches.empty()
        with torch.inference_mode():
            sim = self.inv_temperature * (f0.descriptors @ f1.descriptors.T)
            p = sim.softmax(0) * sim.softmax(1)
            i1 = p.argmax(1)
            i0 = torch.arange(len(p), device=p.device)
            keep = (p.argmax(0)[i1] == i0) & (p[i0, i1] > self.threshold)
            i0, i1 = i0[keep], i1[keep]
            return Matches.from_indices(f0, f1, i0.cpu().numpy(), i1.cpu().numpy(), p[i0, i1].cpu().numpy())


class _Unavailable(_LocalWeightsMatcher):
    why: str

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)  # no weights -> the "which file" message first
        raise FeatureError(f"{self.name}: {self.why}")

    @classmethod
    def is_available(cls) -> bool:
        return False

    def _detect(self, image):  # pragma: no cover - never constructed
        raise NotImplementedError

    def match_features(self, f0, f1):  # pragma: no cover
        raise NotImplementedError


class RoMaMatcher(_Unavailable):
    name = "roma"
    needs = "a RoMa outdoor checkpoint (roma_outdoor.pth) and its DINOv2 ViT-L/14 backbone weights"
    why = "no RoMa implementation is installed (kornia 0.9.2 has none); use loftr or a sparse matcher"


class SuperPointLightGlue(_Unavailable):
    name = "superpoint-lightglue"
    needs = "superpoint_v1.pth and superpoint_lightglue.pth (in one folder)"
    why = "no SuperPoint network is installed (kornia 0.9.2 has LightGlue but not SuperPoint); use aliked-lightglue"
