"""Masked circular correlation of a query ring with every database ring, and its peaks.

Three similarities, all over every cyclic column shift s at once (real FFTs along columns):

- ``"ncc"``: the masked, zero-mean normalised cross-correlation (Padfield, "Masked object
  registration in the Fourier domain", 2012): query and database cells centred over the
  columns the query sees, at every shift. Exact, but the database's windowed means need one
  inverse FFT per (panorama, cell row): the slow one.
- ``"query-ncc"``: the query centred over what it sees, the database not. The numerator is
  the exact NCC's (the query's zero mean cancels the database's windowed mean); the
  denominator uses the database's uncentred energy under the mask. Rings are normalised by
  the database mean first, so the two differ little, and the sums over cells happen in the
  frequency domain: one complex matrix product per frequency, ~20x faster.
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


class RingIndex:
    """Database rings (P, W, D), normalised, with their column FFTs precomputed once."""

    def __init__(self, rings: np.ndarray, centered: bool | str = True, chunk: int = 64) -> None:
        rings = np.asarray(rings, np.float32)
        if rings.ndim != 3:
            raise ValueError(f"rings must be (P, columns, D), got shape {rings.shape}")
        self.n, self.columns, self.dim = rings.shape
        self.mode = _mode(centered)
        self.chunk = int(chunk)
        if self.mode == "ncc":
            # float64: varg = sum m g^2 - (sum m g)^2 / N cancels, float32 would not survive it
            r64 = rings.astype(np.float64)
            self._G = np.fft.rfft(r64, axis=1)  # (P, F, D)
            self._G2 = np.fft.rfft(r64 ** 2, axis=1)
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
            return self._correlate_ncc(q, mf, N)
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

    def _correlate_ncc(self, q: np.ndarray, mf: np.ndarray, N: np.ndarray) -> np.ndarray:
        act = N > 0
        q, mf, N = q[:, act], mf[:, act], N[act]
        qm = q * mf
        A = qm.sum(axis=0)
        FQ = np.fft.rfft(qm, axis=0)  # (F, d)
        FM = np.fft.rfft(mf, axis=0)
        varq = float((qm * q).sum() - (A * A / N).sum())
        Fnum = np.conj(FQ - (A / N)[None, :] * FM)
        FMc = np.conj(FM)
        out = np.zeros((self.n, self.columns), np.float32)
        W = self.columns
        for s in range(0, self.n, self.chunk):
            G = self._G[s:s + self.chunk][:, :, act]
            G2 = self._G2[s:s + self.chunk][:, :, act]
            num = np.fft.irfft(np.einsum("fd,pfd->pf", Fnum, G), n=W, axis=1)
            varg = np.fft.irfft(np.einsum("fd,pfd->pf", FMc, G2), n=W, axis=1)
            Gm = np.fft.irfft(FMc[None] * G, n=W, axis=1)  # (p, W, d): sum_w m g(w + s)
            varg = varg - np.einsum("pwd,d->pw", Gm * Gm, 1.0 / N)
            eps = 1e-9 * float(N.sum())
            den = np.sqrt(max(varq, 0.0) * np.maximum(varg, 0.0))
            out[s:s + self.chunk] = np.clip(np.where(den > eps, num / np.maximum(den, eps), 0.0), -1.0, 1.0)
        return out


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
    out: list[Peak] = []
    for i in order:
        pi, ci = int(p[i]), int(c[i])
        a, b, d = scores[pi, (ci - 1) % W], scores[pi, ci], scores[pi, (ci + 1) % W]
        den = a - 2 * b + d
        off = 0.5 * (a - d) / den if den < -1e-12 else 0.0
        out.append(Peak(pi, float((ci + np.clip(off, -0.5, 0.5)) % W), float(b)))
    return out
