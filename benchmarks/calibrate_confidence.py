"""Fit the confidence models on development seeds; measure their calibration on held-out ones.

    python benchmarks/calibrate_confidence.py --fit 3,4 --test 0,1,2 [--l2 1] [--write]

Reads the results that ``benchmarks/verification.py run`` recorded (out/bench_verify/seed<S>/:
every ok answer of the grid with its ``funnel_verify_*`` evidence) and labels each ok answer by
whether it lies within (2 m, 5°) of the ground truth. Rows the preset's verification would
reject are kept for the fit: the model's inputs include what verification looks at, so
P(right | inputs) is the same on the rows it keeps, and the rejected ones are where the model
learns what a wrong fix looks like.

One logistic model per set of inputs (with / without the prior distance; without a re-render
agreement, with the full match's, or with the cheap match's). Writes benchmarks/results/confidence_calibration.json (coefficients, the
reliability bins and the ECE on the held-out seeds, on the ok answers that pass the preset's
verification) and, with ``--write``, the package constant meshloc/localization/confidence_model.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pprint
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from meshloc.util.files import write_json_atomic, write_text_atomic  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "confidence_calibration.json"
MODULE = ROOT / "meshloc" / "localization" / "confidence_model.py"
BASE_FEATURES = ("log_inliers", "inlier_ratio", "reproj_px", "coverage")
OPTIONAL = ("prior_z", "rr_ratio", "rr_cheap_ratio")  # one re-render input at most (confidence_features)
VERSION = "1"


def samples(seeds, target):
    """(feature dicts, labels, rows) of every recorded ok answer of ``seeds``."""
    from meshloc.localization.verify import confidence_features, evidence_from_funnel
    from verification import has_cheap_match, load_rows

    feats, labels, rows = [], [], []
    for s in seeds:
        for row in load_rows(s):
            r = row["result"]
            if r.status != "ok":
                continue
            ev = evidence_from_funnel(r.n_inliers, r.funnel)
            if ev is None:
                continue
            f = confidence_features(ev)
            # recorded with both re-render matches: the cheap one's input too, as the localizer computes it
            # (a matcher without a cheaper match never has one)
            if ev.rr_cheap_ratio is not None and has_cheap_match(row["matcher"]):
                f.update(confidence_features(dataclasses.replace(ev, rr_agree=None, rr_matches=None)))
            feats.append(f)
            labels.append(row["t_m"] <= target[0] and row["r_deg"] <= target[1])
            rows.append(row)
    return feats, np.asarray(labels, bool), rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit", default="3,4")
    ap.add_argument("--test", default="0,1,2")
    ap.add_argument("--write", action="store_true", help="write meshloc/localization/confidence_model.py")
    # the development fixes are nearly separable (a handful of wrong ones): a weak penalty fits
    # confidences of 1.0000 that no sample of this size supports; 1.0 keeps them near the base rate
    ap.add_argument("--l2", type=float, default=1.0, help="L2 penalty on the standardised coefficients")
    args = ap.parse_args()
    fit_seeds = [s for s in args.fit.split(",") if s]
    test_seeds = [s for s in args.test.split(",") if s]

    from meshloc.localization.confidence import TARGET, ConfidenceModel, expected_calibration_error, fit_logistic
    from meshloc.localization.config import PRESETS, LocalizerConfig
    from verification import decide

    feats, y, _ = samples(fit_seeds, TARGET)
    print(f"fit on seeds {fit_seeds}: {len(y)} ok answers, {int(y.sum())} within {TARGET}")
    models = []
    for extra in ((), ("prior_z",), ("rr_ratio",), ("prior_z", "rr_ratio"), ("rr_cheap_ratio",),
                  ("prior_z", "rr_cheap_ratio")):
        names = BASE_FEATURES + extra
        X = np.array([[f[n] for n in names] for f in feats if all(n in f for n in names)])
        yy = np.array([v for f, v in zip(feats, y) if all(n in f for n in names)])
        if not len(yy):  # e.g. no recorded cheap re-render: no model for it
            print(f"  {'+'.join(names)}: no samples, no model")
            continue
        m = fit_logistic(X, yy, names, l2=args.l2)
        models.append(m)
        print(f"  {'+'.join(names)}: coef {np.round(m.coef, 3).tolist()} intercept {m.intercept:.3f}")
    by_key = {"+".join(sorted(m.features)): m for m in models}

    # held-out calibration on what the pipeline answers: the ok rows that pass the preset's verification
    cfg = LocalizerConfig.from_dict(PRESETS["city"])
    doc = {"command": "python benchmarks/calibrate_confidence.py --fit " + ",".join(fit_seeds) + " --test "
                      + ",".join(test_seeds) + f" --l2 {args.l2:g}" + (" --write" if args.write else ""),
           "version": VERSION, "target": list(TARGET), "l2": args.l2, "fit_seeds": fit_seeds, "test_seeds": test_seeds,
           "n_fit": int(len(y)), "n_fit_within": int(y.sum()), "load_avg": list(os.getloadavg()),
           "verify": dataclasses.asdict(cfg.verify), "models": [m.to_dict() for m in models], "held_out": {}}
    all_c, all_ok = [], []
    for s in test_seeds + ["__all__"]:
        if s == "__all__":
            c, ok = all_c, all_ok
        else:
            _, _, rows = samples([s], TARGET)
            c, ok = [], []
            for row in rows:
                kept, _, conf = decide(row, cfg.verify, None, by_key)
                if kept and conf is not None:
                    c.append(conf)
                    ok.append(row["t_m"] <= TARGET[0] and row["r_deg"] <= TARGET[1])
            all_c += c
            all_ok += ok
        ece, bins = expected_calibration_error(c, ok)
        doc["held_out"][s] = {"n": len(c), "within": int(sum(ok)), "ece": ece, "bins": bins,
                              "mean_confidence": float(np.mean(c)) if c else None}
        print(f"held out {s}: {len(c)} verified fixes, {sum(ok)} within, mean confidence "
              f"{np.mean(c) if c else float('nan'):.3f}, ECE {ece:.3f}")
    write_json_atomic(OUT, doc)
    print(f"wrote {OUT}")
    if args.write:
        const = {"version": VERSION, "fitted_on": f"generated cities, seeds {', '.join(fit_seeds)} "
                                                  "(benchmarks/calibrate_confidence.py)",
                 "target": f"within ({TARGET[0]:g} m, {TARGET[1]:g} deg)",
                 "models": [ConfidenceModel.to_dict(m) for m in models]}
        text = ('"""Fitted confidence models (written by benchmarks/calibrate_confidence.py; do not edit by hand)."""'
                "\n\nMODELS = " + pprint.pformat(const, width=110, sort_dicts=False) + "\n")
        write_text_atomic(MODULE, text)
        print(f"wrote {MODULE}")


if __name__ == "__main__":
    main()
