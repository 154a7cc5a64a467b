"""Masked circular correlation of a query ring with every database ring, and its peaks.

Three similarities, all over every cyclic column shift s at once (real FFTs along columns):

- ``"ncc"``: the masked, zero-mean normalised cross-correlation (Padfield, "Masked object
  registration in the Fourier domain", 2012): query and database cells centred over the
  columns the query sees, at every shift. Exact. The numerator is one complex matrix
  product per frequency (the query's zero mean cancels the database's windowed mean); the
  database's windowed sums, which centre it, are differences of its circular prefix sums
  at the ends of the runs of columns the query sees (a perspective query sees one run per
  cell row), taken for all panoramas at once per group of cell rows with the same mask.
- ``"query-ncc"``: the query centred over what it sees, the database not. The numerator is
  the exact NCC's (the query's zero mean cancels the database's windowed mean); the
  denominator uses the database's uncentred energy under the mask. Rings are normalised by
  the database mean first, so the two differ little, and the sums over cells happen in the
  frequency domain: one complex matrix product per frequency, no windowed sums.
- ``"cosine"``: nothing centred (masked cosine similarity), as fast.

``score[p, s]`` compares query column w with database column w + s (cyclic).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MODES = ("ncc", "query-ncc", "cosine")


def masked_ncc_direct(q: np.ndarray, m: np.ndarray, g: np.ndarray, centered: bool | str = True) -> np.ndarray:
    """Reference O(W^2 D) implementation of :meth:`RingIndex.correlate` for one ring g (W, D).

    ``centered``: a mode of :data:`MODES`, or True ("ncc") / False ("cosine")."""
    mode = _mode(centered)
    W = len(q)
    out = np.zeros(W)
    m = m.astype(np.float64)
    for s in range(W):
        gs = np.roll(g, -s, axis=0)  # gs[w] = g[w + s]
        num = vq = vg = 0.0
        for d in range(q.shape[1]):
            md = m[:, d]
            n = md.sum()
            if n == 0:
                continue
            qd, gd = q[:, d], gs[:, d]
            qm = (md * qd).sum() / n if mode != "cosine" else 0.0
            gm = (md * gd).sum() / n if mode == "ncc" else 0.0
            num += (md * (qd - qm) * (gd - gm)).sum()
            vq += (md * (qd - qm) ** 2).sum()
            vg += (md * (gd - gm) ** 2).sum()
        out[s] = num / np.sqrt(vq * vg) if vq > 0 and vg > 0 else 0.0
    return out


def _mode(centered: bool | str) -> str:
    mode = ("ncc" if centered else "cosine") if isinstance(centered, bool) else centered
    if mode not in MODES:
        raise ValueError(f"correlation mode must be one of {', '.join(MODES)}, got {centered!r}")
    return mode


def mask_groups(m: np.ndarray) -> list[tuple[int, int, np.ndarray]]:
    """(d0, d1, runs) for every block of consecutive cell rows d0..d1-1 with the same
    non-empty column mask; ``runs``: (R, 2) circular [start, end) column runs (start < 2W, end <= start + W)."""
    W, D = m.shape
    new_block = np.ones(D, bool)
    new_block[1:] = (m[:, 1:] != m[:, :-1]).any(axis=0)
    starts = np.flatnonzero(new_block)
    out = []
    for d0, d1 in zip(starts, np.append(starts[1:], D)):
        col = m[:, d0]
        if not col.any():
            continue
        if col.all():
            out.append((int(d0), int(d1), np.array([[0, W]])))
            continue
        # rotate so that column 0 is unseen: every run then starts and ends inside [0, W)
        r = int(np.argmin(col))
        c = np.roll(col, -r).astype(np.int8)
        e = np.diff(np.concatenate([[0], c, [0]]))
        runs = np.stack([np.flatnonzero(e == 1), np.flatnonzero(e == -1)], axis=1) + r
        out.append((int(d0), int(d1), runs))
    return out


class RingIndex:
    """Database rings (P, W, D), normalised, with their column FFTs (and, for the exact NCC,
    circular prefix sums) precomputed once."""

    def __init__(self, rings: np.ndarray, centered: bool | str = True) -> None:
        rings = np.asarray(rings, np.float32)
        if rings.ndim != 3:
            raise ValueError(f"rings must be (P, columns, D), got shape {rings.shape}")
        self.n, self.columns, self.dim = rings.shape
        self.mode = _mode(centered)
        if self.mode == "ncc":
            # The NCC does not change when a constant is added to one database cell row (its
            # windowed mean is removed), so every (panorama, cell row) is centred over its own
            # columns first: the prefix sums then end at 0 (no wrap term). They stay float64:
            # varg = S2 - S1^2 / N cancels where a panorama is flat under the query's mask, and
            # float32 prefix sums there gave scores 0.2 off, a complex64 numerator 2e-3 (ZInD rooms).
            g = rings.astype(np.float64)
            g -= g.mean(axis=1, keepdims=True)
            gt = np.ascontiguousarray(g.transpose(2, 1, 0))  # (D, W, P): one cell row is one block
            self._Gt = np.ascontiguousarray(np.fft.rfft(g, axis=1).transpose(1, 2, 0))  # (F, D, P)
            zero = np.zeros((self.dim, 1, self.n))
            self._C = np.concatenate([zero, np.cumsum(gt, axis=1)[:, :-1]], axis=1)  # exclusive
            c2 = np.cumsum(gt * gt, axis=1)
            self._C2 = np.concatenate([zero, c2[:, :-1]], axis=1)
            self._T2 = c2[:, -1]  # (D, P) total energy
        else:
            # (F, D, P): per frequency one (1, D) @ (D, P) product; no cancellation, complex64 is enough
            self._Gt = np.ascontiguousarray(np.fft.rfft(rings, axis=1).transpose(1, 2, 0)).astype(np.complex64)
            self._G2t = np.ascontiguousarray(np.fft.rfft(rings ** 2, axis=1).transpose(1, 2, 0)).astype(np.complex64)

    @property
    def centered(self) -> bool:
        return self.mode == "ncc"

    def correlate(self, q: np.ndarray, m: np.ndarray) -> np.ndarray:
        """(P, W) masked similarity of query values q (W, D) with mask m (W, D), for every shift s."""
        q = np.asarray(q, np.float64)
        m = np.asarray(m, bool)
        if q.shape != (self.columns, self.dim) or m.shape != q.shape:
            raise ValueError(f"query ring must be {(self.columns, self.dim)}, got {q.shape} / {m.shape}")
        mf = m.astype(np.float64)
        N = mf.sum(axis=0)  # (D,)
        if not (N > 0).any():
            return np.zeros((self.n, self.columns), np.float32)
        if self.mode == "ncc":
            return self._correlate_ncc(q, m, N)
        q = q * mf
        if self.mode == "query-ncc":
            q = (q - (q.sum(axis=0) / np.maximum(N, 1))[None, :]) * mf
        varq = float((q * q).sum())
        W = self.columns
        FQ = np.conj(np.fft.rfft(q, axis=0)).astype(np.complex64)  # (F, D)
        FM = np.conj(np.fft.rfft(mf, axis=0)).astype(np.complex64)
        num = np.fft.irfft(np.matmul(FQ[:, None, :], self._Gt)[:, 0, :], n=W, axis=0)  # (W, P)
        varg = np.fft.irfft(np.matmul(FM[:, None, :], self._G2t)[:, 0, :], n=W, axis=0)
        eps = 1e-9 * float(N.sum())
        den = np.sqrt(max(varq, 0.0) * np.maximum(varg, 0.0))
        out = np.clip(np.where(den > eps, num / np.maximum(den, eps), 0.0), -1.0, 1.0)
        return np.ascontiguousarray(out.T, dtype=np.float32)

    def _correlate_ncc(self, q: np.ndarray, m: np.ndarray, N: np.ndarray) -> np.ndarray:
        W, P = self.columns, self.n
        mf = m.astype(np.float64)
        qc = (q - (q * mf).sum(axis=0) / np.maximum(N, 1)) * mf  # the query centred over what it sees
        varq = float((qc * qc).sum())
        FQ = np.conj(np.fft.rfft(qc, axis=0))  # (F, D)
        num_f = np.zeros((W // 2 + 1, P), complex)
        varg = np.zeros((W, P))
        s = np.arange(W)
        groups = mask_groups(m)
        nd = max(d1 - d0 for d0, d1, _ in groups)
        S1, tmp = np.empty((nd, W, P)), np.empty((nd, W, P))  # reused: no page faults
        for d0, d1, runs in groups:
            # sum_d sum_w qc g(w + s): per frequency a (1, d) @ (d, P) product
            num_f += np.matmul(FQ[:, None, d0:d1], self._Gt[:, d0:d1])[:, 0]
            C, S1g, tg = self._C[d0:d1], S1[:d1 - d0], tmp[:d1 - d0]
            C2g, T2g = self._C2[d0:d1].sum(axis=0), self._T2[d0:d1].sum(axis=0)
            for k, (a, b) in enumerate(runs):  # S1 = sum_w m g(w + s), every cell row and shift
                # mode="wrap": circular indices, and no buffered copy of ``out`` (mode="raise" makes one)
                C.take(b + s, axis=1, out=S1g if k == 0 else tg, mode="wrap")
                if k:
                    S1g += tg
                C.take(a + s, axis=1, out=tg, mode="wrap")
                S1g -= tg
                wraps = (b + s) // W - (a + s) // W  # the prefix sums of g^2 do not end at 0
                varg += C2g[(b + s) % W] - C2g[(a + s) % W] + wraps[:, None] * T2g[None]  # sum_d sum_w m g^2(w + s)
            varg -= np.einsum("dsp,dsp->sp", S1g, S1g) / N[d0]
        num = np.fft.irfft(num_f, n=W, axis=0)  # (W, P)
        eps = 1e-9 * float(N.sum())
        den = np.sqrt(max(varq, 0.0) * np.maximum(varg, 0.0))
        out = np.clip(np.where(den > eps, num / np.maximum(den, eps), 0.0), -1.0, 1.0)
        return np.ascontiguousarray(out.T, dtype=np.float32)


@dataclass(frozen=True)
class Peak:
    """A local maximum of one panorama's correlation: shift (sub-column) and score."""

    index: int  # database panorama
    shift: float  # columns, in [0, W)
    score: float


def find_peaks(scores: np.ndarray, per_row: int = 2, min_sep: int = 8, top_k: int | None = None) -> list[Peak]:
    """Up to ``per_row`` circular local maxima per row of (P, W) scores, refined by a parabola.

    Peaks closer than ``min_sep`` columns to a better one of the same row are dropped. With
    ``top_k`` only the best ``top_k`` peaks overall are returned (best first).
    """
    P, W = scores.shape
    left, right = np.roll(scores, 1, axis=1), np.roll(scores, -1, axis=1)
    cand = np.where((scores >= left) & (scores > right), scores, -np.inf)
    cols = np.arange(W)
    rows, shifts = [], []
    for _ in range(per_row):  # vectorised over rows: the best remaining peak, then clear around it
        c = np.argmax(cand, axis=1)
        v = cand[np.arange(P), c]
        ok = np.isfinite(v)
        rows.append(np.flatnonzero(ok))
        shifts.append(c[ok])
        d = np.abs(cols[None, :] - c[:, None])
        cand[np.minimum(d, W - d) < min_sep] = -np.inf
    p = np.concatenate(rows)
    c = np.concatenate(shifts)
    order = np.lexsort((c, p, -scores[p, c]))  # score, then panorama, then shift: deterministic
    if top_k is not None:
        order = order[:top_k]
    else:
        order = np.lexsort((-scores[p, c], p))  # row order, best first within a row
    # parabola through the peak and its neighbours, vectorised; float32 like the scores
    p, c = p[order], c[order]
    a, b, d = scores[p, (c - 1) % W], scores[p, c], scores[p, (c + 1) % W]
    den = a - 2 * b + d
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(den < -1e-12, 0.5 * (a - d) / den, 0)
    shift = (c.astype(scores.dtype) + np.clip(off, -0.5, 0.5).astype(scores.dtype)) % W
    return [Peak(int(pi), float(si), float(bi)) for pi, si, bi in zip(p, shift, b)]
