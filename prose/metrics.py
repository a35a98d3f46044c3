"""Evaluation metrics (method.md "Metrics").

RRE: angle of R_gt^T R_est in degrees. RTE: ||t_est - t_gt|| in metres. A pair is registered
when RRE < 5° and RTE < 0.2 m; Registration Recall counts over **all** pairs, an invalid result
being a failure (averaging over valid pairs only would inflate it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RRE_MAX_DEG = 5.0
RTE_MAX_M = 0.2


def rotation_error_deg(r_est: np.ndarray, r_gt: np.ndarray) -> float:
    """Angle of R_gt^T R_est in degrees (both (3, 3) rotations)."""
    cos = (np.trace(np.asarray(r_gt).T @ np.asarray(r_est)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def translation_error(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(t_est, float) - np.asarray(t_gt, float)))


@dataclass
class PairError:
    rre_deg: float
    rte_m: float
    valid: bool

    @property
    def registered(self) -> bool:
        return self.valid and self.rre_deg < RRE_MAX_DEG and self.rte_m < RTE_MAX_M


def pair_error(T_est: np.ndarray, T_gt: np.ndarray, valid: bool, scale: float = 1.0) -> PairError:
    """Errors of an estimated transform (rotation taken as T[:3,:3] / scale) against the truth."""
    T_est, T_gt = np.asarray(T_est, float), np.asarray(T_gt, float)
    gt_scale = np.cbrt(np.linalg.det(T_gt[:3, :3]))
    return PairError(rotation_error_deg(T_est[:3, :3] / scale, T_gt[:3, :3] / gt_scale),
                     translation_error(T_est[:3, 3], T_gt[:3, 3]), bool(valid))


def summarize(errors: list[PairError]) -> dict:
    """RR and VR over all pairs; RRE / RTE mean and median over the valid pairs."""
    n = len(errors)
    valid = [e for e in errors if e.valid]
    rre = np.array([e.rre_deg for e in valid]) if valid else np.array([np.nan])
    rte = np.array([e.rte_m for e in valid]) if valid else np.array([np.nan])
    return {
        "pairs": n,
        "RR": sum(e.registered for e in errors) / n if n else float("nan"),
        "VR": len(valid) / n if n else float("nan"),
        "RRE_mean_deg": float(np.mean(rre)), "RRE_median_deg": float(np.median(rre)),
        "RTE_mean_m": float(np.mean(rte)), "RTE_median_m": float(np.median(rte)),
    }
