"""Verification of accepted poses, the pose covariance and the calibrated confidence (no map needed).

The localizer-level checks (a wrong fix rejected, a right one kept, the confidence gate) are in
tests/test_localize.py, on its ``world`` fixture.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from meshloc.errors import MeshlocError
from meshloc.geometry.camera import Camera
from meshloc.geometry.covariance import pose_covariance, rotation_exp
from meshloc.geometry.pnp import solve_pnp
from meshloc.geometry.pose import Pose
from meshloc.localization.confidence import (
    ConfidenceModel, confidence, expected_calibration_error, fit_logistic, model_for, stored_models,
)
from meshloc.localization.strategies import LfrScore
from meshloc.localization.verify import (
    VERIFICATION_FAILED, Evidence, VerifyConfig, confidence_features, coverage, evidence_from_funnel,
    heading_difference, lfr_second_ratio, verdict,
)


def _rotation_vector(R: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(R, np.float64))[0].reshape(3)


def test_pose_covariance_agrees_with_monte_carlo():
    """Perturb the 2D points with known noise, re-solve, compare the spread with the prediction."""
    rng = np.random.default_rng(0)
    cam = Camera.from_fov(640, 480, 60)
    truth = Pose.from_yaw_pitch([1.0, -2.0, 1.6], 20.0, 3.0)
    # points 6-30 m in front of the camera, spread over the image
    uv = np.column_stack([rng.uniform(20, 620, 120), rng.uniform(20, 460, 120)])
    depth = rng.uniform(6, 30, 120)
    Xc = cam.unproject(uv) * depth[:, None]
    X = (Xc - truth.t) @ truth.R  # camera -> world
    clean, _ = cam.project(truth.transform(X))
    sigma = 1.0
    centres, rots = [], []
    for _ in range(250):
        obs = clean + rng.normal(0, sigma, clean.shape)
        res = solve_pnp(obs, X, cam, threshold_px=6.0, prior_pose=truth, max_iterations=200)
        assert res.pose is not None
        centres.append(res.pose.center)
        rots.append(_rotation_vector(res.pose.R @ truth.R.T))
    emp_c = np.std(centres, axis=0)
    emp_rot = math.degrees(math.sqrt(np.linalg.eigvalsh(np.cov(np.array(rots).T)).max()))
    pred = pose_covariance(truth, clean, X, cam, sigma_px=sigma)
    assert pred is not None and pred.n_points == 120
    assert np.all(np.abs(pred.std_center_m / emp_c - 1) < 0.3), (pred.std_center_m, emp_c)
    assert abs(pred.std_rot_deg / emp_rot - 1) < 0.3, (pred.std_rot_deg, emp_rot)
    # without a given sigma the residuals' own is used: about the noise that was added
    obs = clean + rng.normal(0, sigma, clean.shape)
    own = pose_covariance(truth, obs, X, cam)
    assert 0.8 < own.sigma_px < 1.2
    # too few points, a panorama: no covariance
    assert pose_covariance(truth, clean[:3], X[:3], cam) is None
    assert pose_covariance(truth, clean, X, Camera.equirectangular(512)) is None
    # the rotation parametrisation is the one documented: R = exp([w]x) R0
    w = np.array([0.01, -0.02, 0.005])
    assert _rotation_vector(rotation_exp(w)) == pytest.approx(w, abs=1e-12)


def _ev(**kw) -> Evidence:
    base = dict(n_inliers=200, n_lifted=250, reproj_px=1.2, coverage=0.5, prior_dist_m=3.0, prior_acc_m=3.0,
                heading_diff_deg=10.0, heading_acc_deg=20.0, rr_agree=220, rr_matches=260, lfr_second_ratio=0.3,
                round_shift_m=0.1)
    base.update(kw)
    return Evidence(**base)


def test_each_check_fails_with_a_one_line_reason_and_passes_when_off():
    on = VerifyConfig(prior_sigmas=3.0, prior_min_m=10.0, heading_sigmas=3.0, heading_min_deg=45.0,
                      rerender_min_ratio=0.5, min_coverage=0.2, min_inlier_ratio=0.5, lfr_max_second_ratio=0.8,
                      max_round_shift_m=1.0)
    assert verdict(_ev(), on) is None
    cases = {
        "prior": _ev(prior_dist_m=30.0),  # 30 m > max(3 x 3 m, 10 m)
        "heading": _ev(heading_diff_deg=85.0, heading_acc_deg=20.0),  # 85° > max(3 x 20°, 45°)
        "inlier ratio": _ev(n_inliers=100, n_lifted=250),
        "coverage": _ev(coverage=0.1),
        "re-render": _ev(rr_agree=50),
        "lfr margin": _ev(lfr_second_ratio=0.9),
        "rounds": _ev(round_shift_m=3.0),
    }
    for check, ev in cases.items():
        why = verdict(ev, on)
        assert why is not None and why.startswith(f"{VERIFICATION_FAILED}: {check}: ") and "\n" not in why, why
        assert verdict(ev, VerifyConfig()) is None  # every check off by default
    # the prior check allows prior_min_m however small the claimed accuracy, and needs a prior
    assert verdict(_ev(prior_dist_m=9.0, prior_acc_m=1.0), on) is None
    assert verdict(_ev(prior_dist_m=None, prior_acc_m=None), on) is None
    # the heading check allows heading_min_deg however small the claimed accuracy
    assert verdict(_ev(heading_diff_deg=40.0, heading_acc_deg=5.0), on) is None
    assert verdict(_ev(heading_diff_deg=50.0, heading_acc_deg=5.0), on).startswith(f"{VERIFICATION_FAILED}: heading")
    # measurements that are absent (no LFr, one round, no re-render) never fail
    assert verdict(_ev(lfr_second_ratio=None, round_shift_m=None, rr_agree=None, rr_matches=None), on) is None
    with pytest.raises(MeshlocError, match="min_coverage"):
        VerifyConfig(min_coverage=1.5)
    with pytest.raises(MeshlocError, match="needs verify.rerender"):
        VerifyConfig(rerender=False, rerender_min_ratio=0.5)


def test_cheap_rerender_check_has_its_own_count_and_threshold():
    cheap = VerifyConfig(rerender_match="cheap", rerender_cheap_min_ratio=0.3)
    # the cheap count is judged alone: a low full count (not measured in this mode) is not its business
    assert verdict(_ev(rr_agree=None, rr_matches=None, rr_cheap_agree=80, rr_cheap_matches=300), cheap) is None
    why = verdict(_ev(rr_agree=None, rr_matches=None, rr_cheap_agree=40, rr_cheap_matches=300), cheap)
    assert why is not None and why.startswith(f"{VERIFICATION_FAILED}: re-render (cheap match): 40 matches"), why
    assert _ev(rr_cheap_agree=40).rr_cheap_ratio == pytest.approx(0.2)
    # "both": each count against its own threshold
    both = VerifyConfig(rerender_match="both", rerender_min_ratio=0.5, rerender_cheap_min_ratio=0.3)
    assert verdict(_ev(rr_agree=220, rr_cheap_agree=80), both) is None
    assert verdict(_ev(rr_agree=50, rr_cheap_agree=80), both).startswith(f"{VERIFICATION_FAILED}: re-render: ")
    assert verdict(_ev(rr_agree=220, rr_cheap_agree=40), both).startswith(f"{VERIFICATION_FAILED}: re-render (cheap")
    # a threshold on a count the mode does not measure, or an unknown mode, is refused at construction
    with pytest.raises(MeshlocError, match="rerender_cheap_min_ratio needs verify.rerender_match 'cheap'"):
        VerifyConfig(rerender_cheap_min_ratio=0.3)
    # in "cheap" mode the full threshold judges matchers without a cheaper match (their only match)
    assert verdict(_ev(rr_agree=50, rr_cheap_agree=None), VerifyConfig(rerender_match="cheap", rerender_min_ratio=0.5,
                                                                        rerender_cheap_min_ratio=0.3)) is not None
    with pytest.raises(MeshlocError, match="rerender_match must be one of full, cheap, both"):
        VerifyConfig(rerender_match="lightglue")
    # the cheap counts survive the results.csv round trip that threshold choice reads
    ev = _ev(rr_cheap_agree=80, rr_cheap_matches=300)
    back = evidence_from_funnel(ev.n_inliers, {**ev.funnel(), "n_lifted": ev.n_lifted})
    assert (back.rr_cheap_agree, back.rr_cheap_matches, back.rr_agree) == (80, 300, 220)
    # one re-render input for the confidence model: the full match's when measured, else the cheap one's
    assert "rr_ratio" in confidence_features(ev) and "rr_cheap_ratio" not in confidence_features(ev)
    alone = confidence_features(_ev(rr_agree=None, rr_matches=None, rr_cheap_agree=80, rr_cheap_matches=300))
    assert alone["rr_cheap_ratio"] == pytest.approx(0.4) and "rr_ratio" not in alone
    # no shipped model takes the cheap agreement: such a fix gets the model without a re-render input
    without = {k: v for k, v in alone.items() if k != "rr_cheap_ratio"}
    assert confidence(alone) is not None and confidence(alone) == confidence(without)


def test_heading_difference_wraps_and_skips_steep_cameras():
    cam = Pose.from_yaw_pitch([0.0, 0.0, 1.6], 350.0, -10.0)
    assert heading_difference(cam, 10.0, 75.0) == pytest.approx(20.0)  # across north, not 340
    assert heading_difference(cam, 170.0, 75.0) == pytest.approx(180.0)
    assert heading_difference(Pose.from_yaw_pitch([0.0, 0.0, 80.0], 90.0, -60.0), 80.0, 75.0) == pytest.approx(10.0)
    assert heading_difference(Pose.from_yaw_pitch([0.0, 0.0, 80.0], 90.0, -85.0), 80.0, 75.0) is None  # nadir-ish


def test_evidence_round_trips_through_the_funnel_columns():
    ev = _ev()
    back = evidence_from_funnel(ev.n_inliers, {"n_lifted": ev.n_lifted, **ev.funnel()})
    assert back is not None
    for attr in ("n_inliers", "n_lifted", "reproj_px", "coverage", "prior_dist_m", "prior_acc_m",
                 "heading_diff_deg", "heading_acc_deg", "rr_agree",
                 "rr_matches", "lfr_second_ratio", "round_shift_m"):
        assert getattr(back, attr) == pytest.approx(getattr(ev, attr)), attr
    assert evidence_from_funnel(10, {"n_lifted": 20}) is None  # recorded without verification


def test_coverage_and_lfr_margin():
    cam = Camera.from_fov(800, 600, 60)
    corner = np.array([[10.0, 10.0], [20.0, 30.0], [50.0, 40.0]])  # one cell of 100 x 100 px
    assert coverage(corner, cam, (8, 6)) == pytest.approx(1 / 48)
    spread = np.array([[x + 50.0, y + 50.0] for x in range(0, 800, 100) for y in range(0, 600, 100)])
    assert coverage(spread, cam, (8, 6)) == 1.0 and coverage(np.zeros((0, 2)), cam) == 0.0
    xyz = np.array([[0.0, 0, 0], [6.0, 0, 0], [40.0, 0, 0]])
    lfr = [LfrScore(0, 300, 200), LfrScore(1, 280, 190), LfrScore(2, 200, 120)]
    # view 1 is 6 m away (the same place); view 2 is 40 m away: 120 / 200
    assert lfr_second_ratio(lfr, 0, xyz, 20.0) == pytest.approx(0.6)
    assert lfr_second_ratio(lfr[:2], 0, xyz, 20.0) is None and lfr_second_ratio([], 0, xyz, 20.0) is None


def test_confidence_is_a_probability_monotone_in_inliers_and_picks_its_model():
    models = stored_models()
    assert models
    for prior in (True, False):
        for rr in (True, False):
            feats = [confidence_features(_ev(n_inliers=n, n_lifted=max(n, 250), prior_dist_m=3.0 if prior else None,
                                             prior_acc_m=3.0 if prior else None, rr_agree=n if rr else None))
                     for n in (30, 60, 120, 250)]
            # the inlier ratio rises with n here too; fix it to isolate the inlier count
            for f in feats:
                f["inlier_ratio"] = 0.8
                if "rr_ratio" in f:
                    f["rr_ratio"] = 1.0
            c = [confidence(f, models) for f in feats]
            assert all(v is not None and 0.0 <= v <= 1.0 for v in c)
            assert all(b >= a for a, b in zip(c, c[1:])), c
    f = confidence_features(_ev(prior_dist_m=None, prior_acc_m=None))
    assert "prior_z" not in f
    m = model_for(f, models)
    assert m is not None and set(m.features) <= set(f)


def test_fit_logistic_keeps_inliers_monotone_and_ece_on_hand_made_bins():
    rng = np.random.default_rng(1)
    n = 400
    x = rng.normal(0, 1, (n, 2))
    y = (rng.random(n) < 1 / (1 + np.exp(-(2.0 * x[:, 0] - 1.0 * x[:, 1])))).astype(float)
    m = fit_logistic(x, y, ["log_inliers", "other"])
    assert m.coef[0] > 0 and m.coef[1] < 0
    # a feature whose fitted weight would be negative is held at 0 when it must be monotone
    m2 = fit_logistic(-x, y, ["log_inliers", "other"])
    assert m2.coef[0] == 0.0 and m2.coef[1] > 0
    assert ConfidenceModel.from_dict(m.to_dict()) == m
    ece, bins = expected_calibration_error([0.05, 0.15, 0.95, 0.95], [False, False, True, False], n_bins=10)
    # bins: [0, .1) conf .05 acc 0; [.1, .2) conf .15 acc 0; [.9, 1] conf .95 acc .5
    assert ece == pytest.approx(0.25 * 0.05 + 0.25 * 0.15 + 0.5 * 0.45)
    assert [b["n"] for b in bins] == [1, 1, 2]


def test_the_shipped_confidence_model_is_fitted_not_the_placeholder():
    """The package constant must come from benchmarks/calibrate_confidence.py: one model per set of
    inputs (with / without prior and re-render), fitted on named seeds, never the one-feature stub."""
    from meshloc.localization.confidence_model import MODELS

    assert MODELS["fitted_on"] != "placeholder" and "seeds" in MODELS["fitted_on"]
    keys = set(stored_models())
    base = {"coverage", "inlier_ratio", "log_inliers", "reproj_px"}
    for extra in (set(), {"prior_z"}, {"rr_ratio"}, {"prior_z", "rr_ratio"}):
        assert "+".join(sorted(base | extra)) in keys
    # a fix that verification would refuse (re-render disagrees, far from its prior) is given a
    # lower confidence than a clean one with the same inlier count
    clean = confidence(confidence_features(_ev()))
    bad = confidence(confidence_features(_ev(rr_agree=20, prior_dist_m=40.0, coverage=0.1, n_lifted=600)))
    assert bad < clean, (bad, clean)


def test_rerender_agreement_count_check():
    """A minimum count of agreeing re-render matches, judged apart from the ratio (for a check rendered
    otherwise than the PnP's renders, whose agreement does not scale with the PnP's inliers)."""
    count = VerifyConfig(rerender_min_agree=20)
    assert verdict(_ev(rr_agree=20), count) is None
    why = verdict(_ev(rr_agree=19), count)
    assert why == f"{VERIFICATION_FAILED}: re-render: 19 matches agree with the estimate < 20", why
    assert verdict(_ev(rr_agree=None, rr_matches=None), count) is None  # not measured: not this check's business
    # both thresholds: a count well above the minimum can still fail the ratio
    assert verdict(_ev(rr_agree=60), VerifyConfig(rerender_min_agree=20, rerender_min_ratio=0.5)).startswith(
        f"{VERIFICATION_FAILED}: re-render: 60 matches agree with the estimate, ")
    with pytest.raises(MeshlocError, match="rerender_min_agree must be >= 1"):
        VerifyConfig(rerender_min_agree=0)
    with pytest.raises(MeshlocError, match="rerender_min_agree needs verify.rerender"):
        VerifyConfig(rerender=False, rerender_min_agree=20)
