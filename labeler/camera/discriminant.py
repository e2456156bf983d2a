"""The camera label as a per-frame discriminant (an extension of method step 11).

The paper scores every patch by its cosine to the mean trajectory feature.  On winter scenes
where snowbanks, fields and the road are all white, every patch is close to that prototype
(docs/camera-tuning.md: C 22-46 IoU with EfficientNet-Lite0 features, whatever the
calibration).  What the camera lacks is *negative* evidence, and the autolabel has it without
any human label:

* positives: the trajectory patches (road by construction) and the patches the lidar label
  calls road with confidence (known and l_lidar >= ``positive_threshold``, 0.97);
* negatives: the patches the lidar label calls background with confidence (known and
  l_lidar <= ``negative_threshold``, 0.2) and the top ``top_rows`` (15 %) of the patch rows
  (sky, tree tops, facades: never road in a forward camera), minus any positive.

A ridge regression on the patch features (targets +1 / -1, the two classes weighted equally,
penalty ``ridge`` x the mean feature variance, unpenalised bias) is fitted on them per frame,
and every patch gets l_cam = sigmoid(4 s), s = w . f + b (s is about +1 on road and -1 on
background, so l_cam is about 0.98 / 0.02 on the training classes and 0.5 on the fitted
boundary).  The camera then labels what the lidar does not reach (beyond its range, its
field of view, under it) and disagrees with it where the appearance says otherwise.

Options against copying the lidar's mistakes (docs/camera-tuning.md):

* ``appearance_filter`` (``camera_positive_filter``): a first model is fitted on the trajectory
  alone against the negatives; lidar-given positives are kept only where that model also
  calls them road (score > ``margin``), i.e. where they look like the driven surface.  With
  ``"both"`` lidar-given negatives that score as high as the trajectory (> 1 - margin) are
  dropped too.
* ``side_negatives`` (``camera_side_negatives`` k > 0): in every patch row the trajectory
  crosses, the patches more than k trajectory widths beside it are negative (a lane is about
  one trajectory wide; the road rarely extends more than two lanes beside the ego track).
  Gives the camera alone (no lidar) negative evidence below the top rows.
* ``lidar_negative_filter`` (``camera_negative_margin``, off by default; measured at 0.1
  within ``camera_negative_margin_within`` = 2 trajectory widths, ``trajectory_corridor``): a first
  model of the trajectory against the negatives no lidar cue gave (top rows, far sides)
  scores every patch; lidar-given negatives near the trajectory that score above the margin
  (they look like the driven surface: the G cue's ruts, the oncoming lane's tracks, the lane
  ridge) are not learnt.  ``camera_negative_corridor`` (off) drops every lidar negative near
  the trajectory instead.

* ``height_positives`` (``camera_height_positives``, off by default): with the H+G teacher,
  patches the height cue alone calls road with confidence (the gradient cue calling the
  oncoming lane's tracks, the lane ridge and the edge bands non-road leaves them at
  l_lidar ~0.5, neither class) become positives where a model of the trajectory against the
  negatives scores them above a margin, near the trajectory.

* ``trajectory_check`` (``camera_trajectory_check``, off by default): a second model, taught
  by the trajectory alone (the C row's samples: the trajectory against the top rows and the
  far sides), checks the lidar-taught label; where it calls a patch less road-like, the label
  falls halfway to it, l_cam = min(l, (l + l_traj) / 2).  The lidar teaches the camera what
  the lidar gets wrong (a level shoulder, a flush yard); the trajectory alone does not, so
  where the two disagree the camera's confidence falls.  Where the trajectory-taught model
  calls more road than the lidar-taught one, nothing changes.  ``camera_trajectory_check_below``
  b < 1 narrows it to the patches the trajectory-taught model calls less road than b
  (l_traj < b): where it only doubts, the label stays.

All functions are pure and vectorised; ``CameraLabeler`` (``labeler.camera.label``) holds the
model of the last frame that had enough samples (the 200-rule, counted on the positives).
"""
from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from ..config import CAMERA_POSITIVE_FILTERS as POSITIVE_FILTERS, NEGATIVE_SOURCES  # listed once, in config
from .prototype import CameraLabelError

SCORE_SLOPE = 4.0  # l_cam = sigmoid(SCORE_SLOPE * s)


def patch_label(label: np.ndarray, grid_shape: tuple[int, int], min_known: float = 0.5) -> np.ndarray:
    """A pixel label (H, W), NaN = unknown, reduced to the patch grid (h, w).

    Each patch gets the mean of its known pixels (exact area average, ``cv2.resize``
    INTER_AREA, the grid convention of ``labeler.camera.registry``) where at least
    ``min_known`` of its area is known, else NaN.
    """
    lab = np.asarray(label, np.float32)
    if lab.ndim != 2:
        raise CameraLabelError(f"lidar: expected an (H, W) pixel label, got shape {lab.shape}")
    h, w = int(grid_shape[0]), int(grid_shape[1])
    if h > lab.shape[0] or w > lab.shape[1]:
        raise CameraLabelError(f"lidar: {lab.shape} is smaller than the patch grid {(h, w)}")
    known = np.isfinite(lab)
    kf = cv2.resize(known.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    vs = cv2.resize(np.where(known, lab, 0.0).astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    ok = kf >= min_known - 1e-6
    out = np.full((h, w), np.nan, np.float32)
    out[ok] = vs[ok] / kf[ok]
    return out


def training_patches(
    trajectory: np.ndarray,
    lidar: np.ndarray | None,
    positive_threshold: float = 0.97,
    negative_threshold: float = 0.2,
    top_rows: float = 0.15,
    negatives: str = "lidar+top",
) -> tuple[np.ndarray, np.ndarray]:
    """(positive, negative) (h, w) bool patch masks, disjoint.

    ``trajectory`` (h, w) bool; ``lidar`` (h, w) patch lidar label (NaN = unknown) or None
    (then only the trajectory is positive and only the top rows can be negative).
    """
    traj = np.asarray(trajectory, bool)
    if traj.ndim != 2:
        raise CameraLabelError(f"trajectory: expected (h, w) patches, got shape {traj.shape}")
    if negatives not in NEGATIVE_SOURCES:
        raise CameraLabelError(f"camera_negatives: must be one of {NEGATIVE_SOURCES}, got {negatives!r}")
    if not 0 <= top_rows < 1:
        raise CameraLabelError(f"camera_negative_top_rows: must be in [0, 1), got {top_rows}")
    pos = traj.copy()
    neg = np.zeros_like(traj)
    if lidar is not None:
        lp = np.asarray(lidar, np.float32)
        if lp.shape != traj.shape:
            raise CameraLabelError(f"lidar: patch shape {lp.shape} differs from the trajectory's {traj.shape}")
        with np.errstate(invalid="ignore"):
            pos |= lp >= positive_threshold  # NaN compares False: unknown is neither
            if negatives in ("lidar+top", "lidar"):
                neg |= lp <= negative_threshold
    if negatives in ("lidar+top", "top"):
        neg[: int(round(top_rows * traj.shape[0]))] = True
    return pos, neg & ~pos




def _beside(trajectory: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray]:
    """(rows (h,) bool: the rows the trajectory crosses, far (h, w) bool: patches more than
    ``k`` times the row's trajectory width left of its leftmost or right of its rightmost
    patch)."""
    traj = np.asarray(trajectory, bool)
    if traj.ndim != 2:
        raise CameraLabelError(f"trajectory: expected (h, w) patches, got shape {traj.shape}")
    h, w = traj.shape
    rows = traj.any(axis=1)
    left = np.argmax(traj, axis=1)
    right = w - 1 - np.argmax(traj[:, ::-1], axis=1)
    width = right - left + 1
    cols = np.arange(w)[None, :]
    far = (cols < (left - k * width)[:, None]) | (cols > (right + k * width)[:, None])
    return rows, far


def side_negatives(trajectory: np.ndarray, k: float) -> np.ndarray:
    """(h, w) bool: in each row the trajectory crosses, patches more than ``k`` times the row's
    trajectory width left of its leftmost or right of its rightmost patch."""
    traj = np.asarray(trajectory, bool)
    out = np.zeros(traj.shape, bool)
    if k <= 0:
        return out
    rows, far = _beside(traj, k)
    out[rows] = far[rows]
    return out


def trajectory_corridor(trajectory: np.ndarray, k: float) -> np.ndarray:
    """(h, w) bool: in each row the trajectory crosses, the trajectory's span widened by ``k``
    times the row's trajectory width on each side (k = 0: the span itself)."""
    traj = np.asarray(trajectory, bool)
    out = np.zeros(traj.shape, bool)
    if k < 0:
        raise CameraLabelError(f"camera_negative_corridor: must be >= 0, got {k}")
    rows, far = _beside(traj, k)
    out[rows] = ~far[rows]
    return out


def lidar_negative_filter(features: np.ndarray, trajectory: np.ndarray, lidar_negative: np.ndarray,
                          clean_negative: np.ndarray, ridge: float = 1e-2, margin: float = 0.0,
                          min_patches: int = 16) -> np.ndarray:
    """The lidar-given negatives minus those that look like the trajectory.

    A model fitted on the trajectory patches against ``clean_negative`` (negatives no lidar cue
    gave: the top rows, the far sides) scores every patch; lidar negatives scoring above
    ``margin`` (s is about +1 on the trajectory, -1 on the clean negatives) are dropped.  Too
    few trajectory or clean negative patches: unchanged.
    """
    traj = np.asarray(trajectory, bool)
    ln, cn = np.asarray(lidar_negative, bool), np.asarray(clean_negative, bool) & ~traj
    if traj.sum() < min_patches or cn.sum() < min_patches:
        return ln
    s0 = ridge_score(features, fit_discriminant(features, traj, cn, ridge))
    return ln & ~(s0 > margin)


def height_positives(features: np.ndarray, trajectory: np.ndarray, height: np.ndarray,
                     negative: np.ndarray, threshold: float = 0.97, margin: float = 0.0,
                     within: float = 2.0, ridge: float = 1e-2, min_patches: int = 16) -> np.ndarray:
    """(h, w) bool: the patches the height cue alone calls road that look like the trajectory.

    ``height``: the (h, w) patch label of the height cue alone (NaN = unknown).  A model fitted
    on the trajectory patches against ``negative`` scores every patch; returned are the
    patches with ``height`` >= ``threshold``, a score above ``margin`` and within ``within``
    trajectory widths beside the trajectory in its rows (0: everywhere), the trajectory
    itself excluded.  Too few trajectory or negative patches: none.
    """
    traj = np.asarray(trajectory, bool)
    hp = np.asarray(height, np.float32)
    if hp.shape != traj.shape:
        raise CameraLabelError(f"height: patch shape {hp.shape} differs from the trajectory's {traj.shape}")
    neg = np.asarray(negative, bool) & ~traj
    out = np.zeros(traj.shape, bool)
    if traj.sum() < min_patches or neg.sum() < min_patches:
        return out
    with np.errstate(invalid="ignore"):
        cand = (hp >= threshold) & ~traj  # NaN compares False: unknown is no candidate
    if within > 0:
        cand &= trajectory_corridor(traj, within)
    if not cand.any():
        return out
    s0 = ridge_score(features, fit_discriminant(features, traj, neg, ridge))
    return cand & (s0 > margin)


def appearance_filter(features: np.ndarray, trajectory: np.ndarray, positive: np.ndarray,
                      negative: np.ndarray, ridge: float = 1e-2, margin: float = 0.0,
                      which: str = "appearance", min_patches: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """(positive, negative) with the lidar's samples kept only where they look like it.

    A model fitted on the trajectory patches against ``negative`` scores every patch; the
    positives beyond the trajectory are kept where the score exceeds ``margin``; with
    ``which="both"`` the negatives that score above ``1 - margin`` (as road-like as the
    trajectory itself) are dropped too.  Too few trajectory or negative patches: unchanged.
    """
    if which not in POSITIVE_FILTERS:
        raise CameraLabelError(f"camera_positive_filter: must be one of {POSITIVE_FILTERS}, got {which!r}")
    traj = np.asarray(trajectory, bool)
    pos, neg = np.asarray(positive, bool), np.asarray(negative, bool)
    if which == "none" or traj.sum() < min_patches or neg.sum() < min_patches:
        return pos, neg
    s0 = ridge_score(features, fit_discriminant(features, traj, neg & ~traj, ridge))
    pos = traj | (pos & (s0 > margin))
    if which == "both":
        neg = neg & ~(s0 > 1.0 - margin)
    return pos, neg & ~pos


def trajectory_check(label: np.ndarray, trajectory_label: np.ndarray, below: float = 1.0) -> np.ndarray:
    """min(l, (l + l_traj) / 2) where l_traj < ``below``, l elsewhere: the lidar-taught camera
    label, halfway down to the label of the model taught by the trajectory alone where that one
    is lower (and, with ``below`` < 1, calls the patch less road than ``below``).  Same-shape
    float arrays; NaN (unknown) in either stays NaN."""
    l = np.asarray(label, np.float32)
    t = np.asarray(trajectory_label, np.float32)
    if l.shape != t.shape:
        raise CameraLabelError(f"trajectory_label: shape {t.shape} differs from the label's {l.shape}")
    checked = np.minimum(l, np.float32(0.5) * (l + t))
    return np.where(t >= np.float32(below), l, checked).astype(np.float32)


def fit_ridge(X: np.ndarray, y: np.ndarray, ridge: float = 1e-2,
              weight: np.ndarray | None = None) -> np.ndarray:
    """Class-balanced ridge regression of +1 (y True) / -1 (y False) on X (N, D).

    Minimises sum_i a_i (w . x_i + b - t_i)^2 + lam |w|^2 with a_i = 1 / (2 N_class(i)) and
    lam = ``ridge`` x trace(sum_i a_i x_i x_i^T) / D (so the penalty is relative to the
    features' scale); the bias b is not penalised.  ``weight`` (N,) > 0: a_i = weight_i /
    (2 x the sum of its class's weights) instead.  Returns (D + 1,) float32: w then b.
    """
    X = np.asarray(X, np.float32)
    y = np.asarray(y, bool)
    if X.ndim != 2 or y.shape != (len(X),):
        raise CameraLabelError(f"features: expected (N, D) with N labels, got {X.shape} and {y.shape}")
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        raise CameraLabelError(f"samples: need both classes, got {n_pos} positive and {n_neg} negative")
    if ridge < 0:
        raise CameraLabelError(f"camera_ridge: must be >= 0, got {ridge}")
    if weight is None:
        a = np.where(y, 0.5 / n_pos, 0.5 / n_neg).astype(np.float64)
    else:
        wt = np.asarray(weight, np.float64)
        if wt.shape != y.shape or not (wt > 0).all():
            raise CameraLabelError(f"weight: expected {y.shape[0]} positive weights, got shape {wt.shape}")
        a = np.where(y, 0.5 / wt[y].sum(), 0.5 / wt[~y].sum()) * wt
    Xa = np.concatenate([X, np.ones((len(X), 1), np.float32)], axis=1)
    Xw = Xa * a[:, None].astype(np.float32)
    A = (Xw.T @ Xa).astype(np.float64)
    b = Xw.T @ np.where(y, 1.0, -1.0).astype(np.float32)
    D = X.shape[1]
    lam = ridge * max(float(np.trace(A[:D, :D])) / D, 1e-12)
    A[np.arange(D), np.arange(D)] += lam
    try:
        w = np.linalg.solve(A, b.astype(np.float64))
    except np.linalg.LinAlgError:  # singular only without penalty: least squares instead
        w = np.linalg.lstsq(A, b.astype(np.float64), rcond=None)[0]
    return w.astype(np.float32)


def ridge_score(features: np.ndarray, model: np.ndarray) -> np.ndarray:
    """s = w . f + b for features (..., D) and a (D + 1,) model -> (...)."""
    f = np.asarray(features, np.float32)
    m = np.asarray(model, np.float32).reshape(-1)
    if f.shape[-1] + 1 != len(m):
        raise CameraLabelError(f"model: {len(m) - 1} weights for {f.shape[-1]}-d features")
    return f @ m[:-1] + m[-1]


def discriminant_label(score: np.ndarray, slope: float = SCORE_SLOPE) -> np.ndarray:
    """l_cam = sigmoid(slope * s), float32 in (0, 1)."""
    z = np.clip(np.asarray(score, np.float32) * np.float32(slope), -40.0, 40.0)
    return (1.0 / (1.0 + np.exp(-z))).astype(np.float32)


def patch_samples(features: np.ndarray, positive: np.ndarray, negative: np.ndarray,
                  sure: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """(X (N, D), y (N,) bool): the features of the positive, then the negative patches.

    ``sure`` ((h, w) bool, inside ``positive``): (X, y, s), s (N,) bool marking those
    positives; the memory's gate keeps them without a vote (:func:`agreeing_samples`: the
    trajectory's own patches, road by the method's definition)."""
    f = np.asarray(features, np.float32)
    pos, neg = np.asarray(positive, bool), np.asarray(negative, bool)
    if f.ndim != 3 or pos.shape != f.shape[:2] or neg.shape != f.shape[:2]:
        raise CameraLabelError(
            f"features {f.shape}: expected (h, w, D) with (h, w) masks, got {pos.shape} and {neg.shape}"
        )
    X = np.concatenate([f[pos], f[neg]])
    y = np.concatenate([np.ones(int(pos.sum()), bool), np.zeros(int(neg.sum()), bool)])
    if sure is None:
        return X, y
    sure = np.asarray(sure, bool)
    if sure.shape != pos.shape:
        raise CameraLabelError(f"sure: shape {sure.shape} differs from the patch grid {pos.shape}")
    if (sure & ~pos).any():
        raise CameraLabelError("sure: marks patches that are not positives")
    return X, y, np.concatenate([sure[pos], np.zeros(int(neg.sum()), bool)])


def fit_discriminant(features: np.ndarray, positive: np.ndarray, negative: np.ndarray,
                     ridge: float = 1e-2) -> np.ndarray:
    """The per-frame model from (h, w, D) features and the two (h, w) patch masks (the
    memory's fit, with earlier frames' samples: :func:`fit_samples`)."""
    return fit_ridge(*patch_samples(features, positive, negative), ridge)


def neighbour_vote(X: np.ndarray, samples: tuple[np.ndarray, np.ndarray], k: int = 5,
                   chunk: int = 2048) -> np.ndarray:
    """(N,) float32: the fraction of road among the ``k`` samples ((X, y) of
    :func:`patch_samples`) nearest to each row of ``X`` (N, D), by Euclidean distance."""
    Xs, ys = samples[0], samples[1]
    Xs = np.asarray(Xs, np.float32)
    ys = np.asarray(ys, bool)
    X = np.asarray(X, np.float32)
    if X.ndim != 2 or Xs.ndim != 2 or X.shape[1] != Xs.shape[1]:
        raise CameraLabelError(f"features: expected (N, D) and (M, D), got {X.shape} and {Xs.shape}")
    if int(k) < 1 or not len(ys):
        raise CameraLabelError(f"camera_memory_gate: {k} neighbours of {len(ys)} samples")
    k = min(int(k), len(ys))  # a frame with fewer samples: all of them vote
    sq = (Xs * Xs).sum(axis=1)
    vote = np.empty(len(X), np.float32)
    for i in range(0, len(X), chunk):
        d = X[i:i + chunk] @ Xs.T
        d *= -2.0
        d += sq[None, :]  # |x - s|^2 less |x|^2: the same order along each row
        rows = np.arange(len(d))
        road = np.zeros(len(d), np.float32)
        for _ in range(k):  # k passes of argmin: a few times faster than argpartition for small k
            near = d.argmin(axis=1)
            road += ys[near]
            d[rows, near] = np.inf
        vote[i:i + chunk] = road / k
    return vote


def agreeing_samples(earlier: tuple[np.ndarray, ...], samples: tuple[np.ndarray, ...],
                     k: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """``earlier`` ((X, y) or (X, y, sure) of :func:`patch_samples`) without the positives most
    of whose ``k`` nearest ``samples`` (this frame's) are negatives (``camera_memory_gate``: an
    earlier frame's road that looks like what this frame calls background); the negatives and
    the ``sure`` positives (the trajectory's) all kept, without a vote."""
    X, y = earlier[0], np.asarray(earlier[1], bool)
    ask = y if len(earlier) < 3 else y & ~np.asarray(earlier[2], bool)  # the positives voted on
    keep = ~ask
    if ask.any():
        keep[ask] = neighbour_vote(X[ask], samples, k) >= 0.5
    return X[keep], y[keep]


def fit_samples(samples: tuple[np.ndarray, ...], ridge: float = 1e-2,
                earlier: Sequence[tuple[np.ndarray, ...]] = (), decay: float = 1.0,
                gate: int | None = None) -> np.ndarray:
    """The model from this frame's ``samples`` and the ``earlier`` frames' ((X, y) or (X, y,
    sure) of :func:`patch_samples`, the latest first), the k-th weighted ``decay ** k``
    (``camera_memory``).  ``gate`` (k): the earlier frames' positives only where most of
    their k nearest samples of this frame are road, the sure ones all
    (:func:`agreeing_samples`)."""
    X, y = samples[0], samples[1]
    if not earlier:
        return fit_ridge(X, y, ridge)
    if gate is not None:
        earlier = [agreeing_samples(s, samples, gate) for s in earlier]
    Xs, ys, ws = [X], [y], [np.ones(len(y))]
    for k, (Xk, yk, *_) in enumerate(earlier, start=1):
        Xs.append(Xk)
        ys.append(yk)
        ws.append(np.full(len(yk), float(decay) ** k))
    return fit_ridge(np.concatenate(Xs), np.concatenate(ys), ridge, np.concatenate(ws))
