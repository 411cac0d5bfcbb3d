"""The paper's reported figures (3 Crazyflies, one real run; SPEC §9), for side-by-side summaries."""

from __future__ import annotations

PAPER: dict[str, str] = {
    "phase1.target_rmse_m": "0.035/0.032/0.035",
    "phase1.z_error_max_m": "<= 0.03",
    "phase1.phase_gap_rmse_deg": "5.94/7.02/7.90",
    "phase1.true_gap_mean_deg": "121.8/126.5/145.5",
    "phase1.true_gap_min_deg": "60",
    "phase1.true_gap_max_deg": "180",
    "phase1.min_defender_distance_m": "0.5",
    "phase1.radius_min_m": "0.22",
    "phase1.radius_max_m": "0.85",
    "transition.target_rmse_m": "0.107/0.050/0.053",
    "phase2.target_rmse_m": "0.029/0.028/0.037",
    "phase2.z_error_max_m": "<= 0.10",
    "phase2.phase_gap_rmse_deg": "5.56/4.80/4.63",
    "phase2.true_gap_mean_deg": "120.2/121.0/133.9",
    "phase2_delay_s": "4.1",
    "event_times_s.neutralization_start": "43.6",
}

# Project targets over evaluation seeds 0-49 (SPEC §9): key -> (comparison, bound).
TARGETS: dict[str, tuple[str, float]] = {
    "phase1.target_rmse_m": ("<=", 0.026),
    "phase2.target_rmse_m": ("<=", 0.030),
    "phase1.phase_gap_rmse_deg": ("<=", 3.0),
    "phase2.phase_gap_rmse_deg": ("<=", 3.0),
    "phase1.containment_fraction": (">=", 0.99),
    "phase2.containment_fraction": (">=", 0.99),
    "collisions": ("<=", 0.0),
    "min_defender_distance_m": (">=", 0.5),
    "phase1.min_defender_distance_m": (">=", 0.5),
    "phase2.min_defender_distance_m": (">=", 0.5),
    "phase1.ahead_fraction": (">=", 0.99),
    "phase2.ahead_fraction": (">=", 0.99),
    "detection_latency_s": ("<=", 0.6),
}
