"""Augmented State EKF (AS-EKF): the current pose corrected by late measurements.

The state is augmented with the past ``N`` poses, ``X_k = [x_k, x_{k-1}, ...,
x_{k-N}]`` (size ``3(N+1)``). A measurement taken ``d`` ticks ago updates block
``d``; the cross-covariances carry the correction to the current pose. With a
known lag this is mathematically the same as re-filtering from history.

Cost per tick is O(n) for the predict and one O(n^2) pass for an update
(``n = 3(N+1)``), never an n x n by n x n product:

* the blocks live in a ring buffer: the shift of the augmented state is a change
  of the head index, not a copy; the new block overwrites the oldest, which
  falls off;
* an update is a rank-3 correction ``P -= C^T S^-1 C`` with ``C`` the 3 x n block
  row of the measured pose, done in place by BLAS ``dgemm`` (one read-modify-write
  of P, no n x n temporaries).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg.blas import dgemm

from estimator import motion
from estimator.base import EstimatorBase
from estimator.pmf import OnlinePmf

#: Covariance entries smaller than this are set to zero (see :meth:`AsEkf._flush_tiny`).
TINY = 1e-100
#: A learned pmf is refreshed after this many measurements.
RELEARN_EVERY = 50
#: Up to this many possible lags, the pmf mode gathers their block rows of P.
GATHER_MAX_LAGS = 8
#: Every covariance entry is checked for being tiny once in this many ticks
#: (:meth:`AsEkf._flush_tiny`), counted by the filter itself.
FLUSH_EVERY = 64


class AsEkf(EstimatorBase):
    """AS-EKF for measurements of known lag (ticks), with a ring buffer of clones.

    Parameters
    ----------
    x0 : (3,) initial state.
    P0, Q, R : (3, 3) initial, per-tick process and measurement covariances.
    horizon_steps : N, the largest usable lag (ticks).
    gate_chi2 : Mahalanobis gate on the NIS (0: off).
    velocity_noise : the velocity noise's densities ``(a1, a2, a3, a4)``, added
        to ``Q`` through the motion Jacobian each tick
        (:func:`estimator.motion.velocity_noise`); zeros for ``Q`` alone.

    Notes
    -----
    The clones start fully correlated (``P0`` in every block): the filter
    believes the robot sat at ``x0`` before it started, which is what a replay
    filter started at ``x0`` assumes, so the two agree from the first tick.
    """

    name = "asekf"

    def __init__(
        self,
        x0: np.ndarray,
        *,
        P0: np.ndarray,
        Q: np.ndarray,
        R: np.ndarray,
        horizon_steps: int,
        gate_chi2: float = 0.0,
        velocity_noise: tuple[float, ...] = motion.NO_VELOCITY_NOISE,
    ) -> None:
        if horizon_steps < 0:
            raise ValueError("horizon_steps must be >= 0")
        super().__init__(max_lag=int(horizon_steps), gate_chi2=gate_chi2)
        self.N = int(horizon_steps)
        self._m = self.N + 1
        self._X = np.tile(np.asarray(x0, dtype=float), (self._m, 1))  # (m, 3), ring of clones
        self._P = np.tile(np.asarray(P0, dtype=float), (self._m, self._m))  # (n, n), C order
        self._head = 0
        self._ticks_to_flush = FLUSH_EVERY
        self.Q = np.array(Q, dtype=float)
        self.R = np.array(R, dtype=float)
        self.velocity_noise = motion.velocity_alphas(velocity_noise)

    def _process_noise(self, x: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
        """The process noise (3, 3) of a tick from ``x`` with ``u``: ``Q``, plus
        the velocity noise through the motion Jacobian when there is any."""
        if self.velocity_noise == motion.NO_VELOCITY_NOISE:
            return self.Q
        return motion.velocity_noise(self.Q, float(x[2]), u, dt_s, self.velocity_noise)

    # -- views ------------------------------------------------------------------
    def _pos(self, lag: int) -> int:
        """Ring position of the clone ``lag`` ticks old."""
        return (self._head - lag) % self._m

    def _rows(self, blocks: np.ndarray) -> np.ndarray:
        """Row indices of P for the ring positions ``blocks``."""
        return (3 * blocks[:, None] + np.arange(3)[None, :]).reshape(-1)

    @property
    def x(self) -> np.ndarray:
        return self._X[self._head].copy()

    @property
    def P(self) -> np.ndarray:
        h = 3 * self._head
        return self._P[h : h + 3, h : h + 3].copy()

    def estimate_at(self, lag_steps: int) -> np.ndarray:
        """The smoothed estimate (3,) of the pose ``lag_steps`` ticks ago (0..N)."""
        if not 0 <= lag_steps <= self.N:
            raise ValueError(f"lag {lag_steps} outside 0..{self.N}")
        return self._X[self._pos(lag_steps)].copy()

    def augmented(self) -> tuple[np.ndarray, np.ndarray]:
        """The augmented state (3(N+1),) and covariance in lag order (0 = now)."""
        order = np.array([self._pos(d) for d in range(self._m)])
        idx = self._rows(order)
        return self._X[order].reshape(-1), self._P[np.ix_(idx, idx)]

    # -- filter ----------------------------------------------------------------
    def _predict(self, u: np.ndarray, dt_s: float) -> None:
        u = np.asarray(u, dtype=float)
        old = self._head
        new = (old + 1) % self._m
        o, k = 3 * old, 3 * new
        F = motion.jacobian(self._X[old], u, dt_s)
        P = self._P
        # New block row F * (old top row); the oldest block (at `new`) falls off
        # because its row and column are overwritten here.
        row = F @ P[o : o + 3, :]
        top = F @ P[o : o + 3, o : o + 3] @ F.T + self._process_noise(self._X[old], u, dt_s)
        P[k : k + 3, :] = row
        P[:, k : k + 3] = row.T
        P[k : k + 3, k : k + 3] = 0.5 * (top + top.T)
        self._X[new] = motion.step(self._X[old], u, dt_s)
        self._head = new
        self._flush_tiny()

    def _flush_tiny(self) -> None:
        """Once every :data:`FLUSH_EVERY` calls (one a tick), zero every
        covariance entry below :data:`TINY`.

        While the robot turns in place, the position-heading cross-covariances
        of every pair of clones (two thirds of P) decay together, by about ten
        orders of magnitude in 50 ticks. Left alone they become subnormal floats,
        on which the CPU's arithmetic is 10-100x slower: an update's pass over P
        went from about 0.1 ms to 10 ms and more, which stalled the live loop.
        Flushing them changes P by less than 1e-100, far below any number this
        filter reports.

        The whole matrix is flushed at once, because a partial flush does not
        hold: each update's rank-3 correction (:meth:`_correct`) reseeds a zeroed
        entry from the tiny ones left in its row, so the decaying family lives on
        (flushing one band of rows a tick let half of P go subnormal on Table 1's
        raster). Zeroed all together, the family stays zero while the robot
        turns in place: the covariance's pose-heading blocks then get no new
        coupling until it drives again, and then a normal-sized one. One pass
        costs about 0.1 ms for n = 333 (1.5 µs a tick); in 64 ticks an entry
        just above TINY cannot decay to a subnormal.
        """
        self._ticks_to_flush -= 1
        if self._ticks_to_flush > 0:
            return
        self._ticks_to_flush = FLUSH_EVERY
        np.multiply(self._P, np.abs(self._P) >= TINY, out=self._P)

    def _fuse(self, zs: np.ndarray, lags: list[int]) -> int:
        """Known lags: gate each measurement on its own innovation, then fuse the
        rest in one rank-3k correction (a single pass over P however many
        measurements arrived in the tick; for these block-selecting measurements
        with independent noise it equals fusing them one after another)."""
        blocks, ys = [], []
        for z, lag in zip(zs, lags, strict=True):
            b = self._pos(lag)
            j = 3 * b
            y = motion.residual(z, self._X[b])
            if self._gate(y, self._P[j : j + 3, j : j + 3] + self.R):
                blocks.append(b)
                ys.append(y)
        if not blocks:
            return 0
        rows = self._rows(np.array(blocks))
        C = self._P[rows, :]  # (3k, n): fancy indexing copies the block rows
        S = C[:, rows]
        for i in range(0, len(rows), 3):
            S[i : i + 3, i : i + 3] += self.R
        self._correct(C, S, np.concatenate(ys))
        return len(blocks)

    def _apply(self, dx: np.ndarray) -> None:
        """Add the correction ``dx`` (n,) of the whole state (clones in ring order)."""
        self._X += dx.reshape(self._m, 3)
        self._X[:, 2] = motion.wrap_angles(self._X[:, 2])

    def _correct(self, C: np.ndarray, S: np.ndarray, y: np.ndarray) -> None:
        """Apply the low-rank update with cross-covariance ``C^T`` (n, r), innovation
        covariance ``S`` (r, r) and innovation ``y`` (r,).

        ``P -= C^T S^-1 C`` is computed as ``W^T W`` with ``W = L^T C`` and
        ``S^-1 = L L^T``, so the correction is symmetric to the last bit and P
        stays exactly symmetric. The standard (not Joseph) form is enough here:
        the gain is exact (S is small and well conditioned, R > 0), and Joseph's
        form would cost three passes over P instead of one; positive
        definiteness over 10^6 steps is checked by the tests.
        """
        L = np.linalg.cholesky(np.linalg.inv(0.5 * (S + S.T)))
        W = L.T @ C  # (r, n)
        self._apply(W.T @ (L.T @ y))
        # In place: P is symmetric and C-ordered, so its transpose is the
        # Fortran-ordered view BLAS updates without a copy.
        out = dgemm(-1.0, W, W, beta=1.0, c=self._P.T, trans_a=1, overwrite_c=1)
        if not np.shares_memory(out, self._P):  # pragma: no cover - BLAS contract
            self._P[...] = out.T


class AsEkfPmf(AsEkf):
    """AS-EKF for measurements of *unknown* lag with a known delay pmf.

    In the style of Choi et al. (ICRA 2009): the measurement is of clone ``i``
    with probability ``p_i``. Then ``zhat = sum p_i H x_{k-i}``, the cross
    covariance is ``sum p_i P[:, i] H^T`` and
    ``S = R + sum p_i (H P_ii H^T + (H x_{k-i} - zhat)(H x_{k-i} - zhat)^T)``.
    The spread term is what keeps the filter honest about not knowing the lag;
    without it the filter is over-confident. The ``lags`` given to
    :meth:`update` are ignored (only checked against the horizon).

    Parameters
    ----------
    pmf : (N+1,) probability of each lag 0..N (normalised here).
    min_prob : lags with less probability than this are left out of the sums.
    learner : when given, the pmf is learned from the lags offered with the
        measurements (stamped arrivals) and refreshed every
        :data:`RELEARN_EVERY` of them; the lags still do not enter the update.
    """

    name = "asekf_pmf"

    def __init__(
        self,
        x0: np.ndarray,
        *,
        P0: np.ndarray,
        Q: np.ndarray,
        R: np.ndarray,
        pmf: np.ndarray,
        gate_chi2: float = 0.0,
        min_prob: float = 1e-6,
        learner: OnlinePmf | None = None,
        velocity_noise: tuple[float, ...] = motion.NO_VELOCITY_NOISE,
    ) -> None:
        self.learner = learner
        self._since_relearn = 0
        pmf = np.asarray(pmf, dtype=float)
        if pmf.ndim != 1 or pmf.size == 0 or np.any(pmf < 0) or pmf.sum() <= 0:
            raise ValueError("pmf must be a non-empty, non-negative vector")
        super().__init__(
            x0,
            P0=P0,
            Q=Q,
            R=R,
            horizon_steps=pmf.size - 1,
            gate_chi2=gate_chi2,
            velocity_noise=velocity_noise,
        )
        self.min_prob = min_prob
        self.set_pmf(pmf)

    def set_pmf(self, pmf: np.ndarray) -> None:
        """Replace the delay pmf ((N+1,), e.g. learned online)."""
        pmf = np.asarray(pmf, dtype=float)
        if pmf.shape != (self._m,):
            raise ValueError(f"pmf must have {self._m} entries")
        lags = np.flatnonzero(pmf >= self.min_prob * pmf.max())
        self._lags = lags
        self._p = pmf[lags] / pmf[lags].sum()

    @property
    def pmf(self) -> np.ndarray:
        """The delay pmf in use, (N+1,)."""
        out = np.zeros(self._m)
        out[self._lags] = self._p
        return out

    def _fuse(self, zs: np.ndarray, lags: list[int]) -> int:
        if self.learner is not None:
            for lag in lags:
                self.learner.observe(lag)
            self._since_relearn += len(lags)
            if self._since_relearn >= RELEARN_EVERY:
                self._since_relearn = 0
                self.set_pmf(self.learner.pmf)
        fused = 0
        m = self._m
        for z in zs:
            blocks = (self._head - self._lags) % m
            Xs = self._X[blocks]  # (L, 3)
            ref = Xs[int(np.argmax(self._p)), 2]
            dyaw = motion.wrap_angles(Xs[:, 2] - ref)
            zhat = np.array([self._p @ Xs[:, 0], self._p @ Xs[:, 1], ref + self._p @ dyaw])
            D = np.column_stack([Xs[:, 0] - zhat[0], Xs[:, 1] - zhat[1], dyaw - (zhat[2] - ref)])
            P3 = self._P.reshape(m, 3, -1)  # block rows of P, a view
            if len(blocks) <= GATHER_MAX_LAGS:
                C = np.tensordot(self._p, P3[blocks], axes=1)  # (3, n)
            else:
                # sum_i p_i P[block i, :] as one matrix-vector product over all
                # block rows: cheaper than gathering many of them.
                w = np.zeros(m)
                w[blocks] = self._p
                C = (w @ P3.reshape(m, -1)).reshape(3, -1)
            diag = self._P.reshape(m, 3, m, 3)[blocks, :, blocks, :]  # (L, 3, 3): P_ii
            S = self.R + np.tensordot(self._p, diag, axes=1) + (D * self._p[:, None]).T @ D
            y = motion.residual(z, zhat)
            if not self._gate(y, S):
                continue
            self._correct(C, S, y)
            fused += 1
        return fused
