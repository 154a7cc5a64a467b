"""The indoor development set: the crop protocol on seed 1 with 2 crops per panorama (64 crops),
which none of the README's reported seeds uses, with every PnP place try dumped (tries.json).
Gate thresholds and the retrieval variants were chosen here.

    .venv/bin/python benchmarks/indoor_dev.py local          # the preset (local views + rings)
    .venv/bin/python benchmarks/indoor_dev.py rings          # rings only
    .venv/bin/python benchmarks/indoor_dev.py rings_upright  # rings only, upright PnP
    .venv/bin/python benchmarks/indoor_dev.py probe_8 --seed 4 --crops 4  # more development crops
    # the verification's renders coloured from the photos (renderers.projective), kept out of the gate's folder:
    .venv/bin/python benchmarks/indoor_dev.py projective4 --out benchmarks/results/indoor_dev_projective/projective4
    # the same with the re-render check rendered from the atlas
    .venv/bin/python benchmarks/indoor_dev.py projective4_pnp --out benchmarks/results/indoor_dev_projective/projective4_pnp

Writes benchmarks/results/indoor_dev_480/VARIANT/ (report.json/.md, per_query.csv, tries.json with the
load average at start and end) and prints, from the tries, the most inliers any wrong place got
and what other inlier thresholds of the gate would have given.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
from pathlib import Path

import numpy as np

from indoor_eval import with_load  # benchmarks/ is the script's path
from indoor_gate import config as gate_config, per_query, place_try

from meshloc.evaluation import indoor as ev
from meshloc.evaluation.indoor import PRESETS, indoor_config_from_preset, run_indoor_eval
from meshloc.indoor.verify import verify_image
from meshloc.localization.refine import RefineConfig
from meshloc.localization.verify import add_rerender
from meshloc.util.presets import merge

ROOT = Path(__file__).resolve().parents[1]
TOUR = ROOT.parent / "shared" / "data" / "zind" / "sample_tour" / "000"
# the development runs of the 480 px preset (benchmarks/results/indoor_dev/ holds those of the 320 px one)
DEV = ROOT / "benchmarks" / "results" / "indoor_dev_480"
VARIANTS = {
    "local": {},
    "local_interleave": {"localize": {"merge": "interleave"}},
    "local_interleave_8": {"localize": {"merge": "interleave", "refine": {"verify": {"places": 8}}}},
    # every place tried to the end (no early stop): evidence at many wrong places, for the gate's checks
    "probe_8": {"localize": {"merge": "interleave", "refine": {"verify": {"places": 8, "stop_inliers": 10 ** 6}}}},
    # the verification's renders coloured from the 4 source panoramas nearest the render (renderers.projective)
    "projective4": {"projective_sources": 4},
    "projective4_first": {"projective_sources": 4, "projective_rounds": "first"},  # its first PnP round only
    # every PnP round coloured from the photos, the re-render check from the atlas
    "projective4_pnp": {"projective_sources": 4, "projective_rounds": "pnp"},
    "rings": {"database": {"local": None}},
    "rings_upright": {"database": {"local": None}, "localize": {"refine": {"verify": {"solver": "upright"}}}},
    # the "indoor-320" preset's settings: 4 cm texels from 1024 px panoramas, 320 x 240 crops matched at 320 px
    "texel4_320": PRESETS["indoor-320"],
    # the sharper texture alone: "indoor-320" (its crops, verification width and gate of 60, as this variant
    # was run) on the indoor preset's 2 cm texels from the full panoramas
    "texel2_320": merge(PRESETS["indoor-320"], {k: PRESETS["indoor"][k] for k in ("texel_size_m", "source_width")}),
}


def summary(out: Path) -> None:
    tries = json.loads((out / "tries.json").read_text())["tries"]
    rows = list(csv.DictReader(open(out / "per_query.csv")))
    ok = [r for r in rows if r["refine_status"] == "ok"]
    tex = [r for r in rows if r["textured"] == "1"]
    good = sum(float(r["refine_t_m"]) < 0.5 for r in ok)
    print(f"{out.name}: {good} of {len(rows)} within 50 cm, {sum(float(r['refine_t_m']) > 1 for r in ok)} wrong; "
          f"textured {sum(r in ok and float(r['refine_t_m']) < 0.5 for r in tex)} of {len(tex)}")
    wrong = sorted(t["inliers"] for t in tries if t["err_m"] is not None and t["err_m"] > 1.0)
    print(f"  most inliers at a wrong place (> 1 m): {wrong[-5:]}")
    pairs = [(t, place_try(t)) for t in tries if t["err_m"] is not None]
    for floor in (30, 40, 50, 60, 80, 100):  # the gate itself at other minimums, without the checks (indoor_gate.py)
        good, bad = per_query(pairs, gate_config(floor, None))
        print(f"  gate at {floor} inliers: {good} within 50 cm, {bad} wrong")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("variant", choices=sorted(VARIANTS))
    ap.add_argument("--seed", type=int, default=1, help="crop seed (0, 2, 3 are the reported ones)")
    ap.add_argument("--crops", type=int, default=2, help="crops per panorama")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default benchmarks/results/indoor_dev_480/NAME)")
    args = ap.parse_args()
    if args.seed in (0, 2, 3):
        ap.error("seeds 0, 2 and 3 are the README's reported seeds, not development data")
    name = args.variant if (args.seed, args.crops) == (1, 2) else f"{args.variant}_seed{args.seed}_crops{args.crops}"
    out = args.out or DEV / name
    tries: list[dict] = []

    def localize(self, spec):  # CropFold.localize, keeping every place try with its error
        p, cfg = self.protocol.by_name[spec.pano], self.protocol.config
        c = ev.cut_crop(self.protocol.images[spec.pano], p, spec, cfg)
        res = self.loc.localize(c.image, c.camera, gravity=(c.pitch_deg, c.roll_deg), name=c.name)
        textured = c.room_id in self.fold.textured_rooms
        vcfg = self.loc.config.refine.verify
        cam_v = verify_image(c.image, c.camera, vcfg)[1]
        for t in res.refined.tries or []:
            row = {"name": c.name, "textured": textured,
                   "hyp_err_m": float(np.linalg.norm(t.hypothesis.position[:2] - c.pose.center[:2])),
                   "hyp_yaw_err_deg": float(abs((t.hypothesis.yaw_deg - c.pose.yaw_pitch_roll[0] + 180) % 360 - 180)),
                   "err_m": None if t.pose is None else float(np.linalg.norm(t.pose.center - c.pose.center)),
                   "center": None if t.pose is None else t.pose.center.tolist(),
                   "inliers": t.n_inliers, "reason": t.reason}
            if t.evidence is not None:  # every solved place's evidence, the re-render one included
                e = t.evidence
                if e.rr_agree is None:
                    add_rerender(e, t.refinement, cam_v, vcfg.gate.checks, renderer=self.loc.check_renderer,
                                 matcher=self.loc.matcher, max_rel_jump=RefineConfig().max_rel_jump)
                cov = e.covariance
                row.update(e.funnel(), n_lifted=e.n_lifted,
                           hyp_shift_m=float(np.linalg.norm(t.pose.center[:2] - t.hypothesis.position[:2])),
                           std_center_m=None if cov is None else float(np.linalg.norm(cov.std_center_m)),
                           std_rot_deg=None if cov is None else cov.std_rot_deg)
            tries.append(row)
        return ev.QueryRecord.from_result(c, self.fold.index, textured, res)

    ev.CropFold.localize = localize
    cfg = indoor_config_from_preset(seed=args.seed, crops=args.crops, **VARIANTS[args.variant])
    load0 = os.getloadavg()[0]
    run_indoor_eval(TOUR, out, cfg, log=lambda s: None)
    load1 = os.getloadavg()[0]
    with_load(out / "report.json", load0, load1)
    doc = {"load_avg_start": load0, "load_avg_end": load1, "tries": tries}
    (out / "tries.json").write_text(json.dumps(doc) + "\n")
    summary(out)


if __name__ == "__main__":
    main()
