"""The funnel: where the queries get lost (retrieval, prior filter, LFr, refinement).

The localizer writes ``funnel_<key>`` columns per query (``gt_in_topk_25m``: a view within
25 m and 45 deg of the truth is in the retrieval list, ...). :func:`funnel_summary`
aggregates them over a results folder; :func:`funnel_sentence` says it in one sentence,
either every key generically or, given a :class:`FunnelRun`, as one run of an ablation.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from meshloc.datasets.results import QueryResult


def funnel_summary(results: Sequence[QueryResult]) -> dict[str, dict]:
    """Aggregate the funnel instrumentation, key by key in first-seen order.

    Boolean keys -> ``{"fraction": share true, "n": queries that carry the key}``;
    numeric keys -> ``{"median": ..., "mean": ..., "n": ...}``. A key mixing booleans and
    numbers is treated as numeric (True = 1).
    """
    values: dict[str, list] = {}
    for r in results:
        for k, v in r.funnel.items():
            values.setdefault(k, []).append(v)
    out: dict[str, dict] = {}
    for k, vs in values.items():
        if all(isinstance(v, bool) for v in vs):
            out[k] = {"fraction": sum(vs) / len(vs), "n": len(vs)}
        else:
            arr = np.asarray(vs, dtype=np.float64)
            out[k] = {"median": float(np.median(arr)), "mean": float(np.mean(arr)), "n": len(vs)}
    return out


@dataclass(frozen=True)
class FunnelRun:
    """What one run of an ablation was, so that its sentence names its own stages."""

    retrieval_k: int | None = None  # length of the retrieval list (None: no retrieval)
    lfr: bool = False  # the chosen view came out of LFr (else: retrieval top-1)
    oracle: bool = False  # refinement started at the ground truth
    recall: float | None = None  # recall of the run at ``threshold``
    threshold: tuple[float, float] = (5.0, 10.0)
    distance_m: int = 25  # which of the funnel's distances to report


# key pattern -> phrase(d, v, run); a run (FunnelRun) makes the phrase name its own stages
_PHRASES = (
    (re.compile(r"gt_in_topk_(\d+(?:\.\d+)?)m\Z"),
     lambda d, v, run: f"retrieval recall@{'k' if run is None else run.retrieval_k} within {d} m is {v}"),
    (re.compile(r"gt_in_prior_(\d+(?:\.\d+)?)m\Z"),
     lambda d, v, run: f"the prior filter keeps {v}" + (f" within {d} m" if run is None else "")),
    (re.compile(r"gt_in_lfr_(\d+(?:\.\d+)?)m\Z"), lambda d, v, run: f"LFr keeps {v} within {d} m"),
    (re.compile(r"gt_chosen_(\d+(?:\.\d+)?)m\Z"),
     lambda d, v, run: (f"the chosen view is within {d} m for {v}" if run is None else
                        f"LFr keeps {v}" if run.lfr else f"the top-1 view is within {d} m for {v}")),
)


def funnel_sentence(summary: Mapping[str, Mapping], run: FunnelRun | None = None) -> str:
    """One sentence from :func:`funnel_summary`.

    Without ``run``: every key, "retrieval recall@k within 25 m is 0.62; ...(n=20)." With
    ``run``: only its stages at ``run.distance_m`` and its recall, as the ablation prints it:
    "retrieval recall@50 within 25 m is 0.90; the prior filter keeps 0.85; LFr keeps 0.65;
    refinement localizes 0.70 within (5 m, 10°)".
    """
    if run is not None:
        parts = []
        if run.oracle:
            parts.append("refinement starts at the ground-truth pose")
        else:
            for key in ("gt_in_topk", "gt_in_prior", "gt_chosen"):
                s = summary.get(f"{key}_{run.distance_m}m")
                if s is not None:
                    parts.append(_phrase(f"{key}_{run.distance_m}m", f"{s['fraction']:.2f}", run))
        if run.recall is not None:
            m, deg = run.threshold
            parts.append(f"refinement localizes {run.recall:.2f} within ({m:g} m, {deg:g}°)")
        return "; ".join(parts)
    # the verification's evidence columns describe accepted poses, not where queries are lost
    summary = {k: v for k, v in summary.items() if not k.startswith("verify_")}
    ns = {s["n"] for s in summary.values()}
    parts = []
    for key, s in summary.items():
        n_note = "" if len(ns) == 1 else f" (n={s['n']})"
        if "fraction" in s:
            parts.append(_phrase(key, f"{s['fraction']:.2f}", None) + n_note)
        else:
            parts.append(f"{key}: median {s['median']:.4g}{n_note}")
    if not parts:
        return ""
    return "; ".join(parts) + (f" (n={ns.pop()})." if len(ns) == 1 else ".")


def _phrase(key: str, v: str, run: FunnelRun | None) -> str:
    for rx, phrase in _PHRASES:
        if m := rx.match(key):
            return phrase(m.group(1), v, run)
    return f"{key}: {v}"
