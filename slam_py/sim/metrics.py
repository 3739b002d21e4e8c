"""Trajectory error after rigid alignment (absolute trajectory error, ATE)."""

from __future__ import annotations

import numpy as np


def align_rigid(estimate_xy: np.ndarray, truth_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the rotation R and translation t minimising |R @ est + t - truth| (Umeyama)."""
    mu_e = estimate_xy.mean(axis=0)
    mu_t = truth_xy.mean(axis=0)
    cov = (truth_xy - mu_t).T @ (estimate_xy - mu_e)
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    rot = u @ np.diag([1.0, d]) @ vt
    return rot, mu_t - rot @ mu_e


def ate_rmse(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Return the position RMSE (m) of estimated poses against the truth after alignment."""
    est = np.asarray(estimate)[:, :2]
    ref = np.asarray(truth)[:, :2]
    rot, trans = align_rigid(est, ref)
    residual = est @ rot.T + trans - ref
    return float(np.sqrt((residual ** 2).sum(axis=1).mean()))
