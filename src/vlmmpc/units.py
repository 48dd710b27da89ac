"""Units of the columns a run writes (``metrics.csv``, ``calls.csv``, ``trajectories/*.parquet``).

Imports nothing heavy: the CLI reads it to print units in ``--help``.
"""

from __future__ import annotations

#: metrics.csv: column → (unit, meaning). "" = dimensionless, "bool" = True/False, "count".
METRIC_UNITS: dict[str, tuple[str, str]] = {
    "min_pet": ("s", "minimum car-following post-encroachment time (NaN: never followed a moving road user; 0: an at-fault contact)"),
    "min_headway": ("s", "minimum bumper time headway gap/v to the road user ahead (NaN: none while moving)"),
    "min_ttc": ("s", "minimum time to collision with the road user ahead (NaN: none; inf: never closing)"),
    "max_drac": ("m/s²", "maximum deceleration rate to avoid a crash with the road user ahead (NaN: none)"),
    "rms_acc": ("m/s²", "RMS of the acceleration (TABLE 5's smoothness)"),
    "rms_jerk": ("m/s³", "RMS of the jerk"),
    "max_abs_acc": ("m/s²", "largest |a|"),
    "max_abs_jerk": ("m/s³", "largest |jerk|"),
    "comfortable": ("bool", "within nuPlan's comfort bounds"),
    "collision": ("bool", "an at-fault contact with a vehicle or road user"),
    "collision_time": ("s", "scene time of the first at-fault contact (NaN: none)"),
    "collision_speed": ("m/s", "ego speed at that contact"),
    "collision_object": ("", "instance token of the object of the first at-fault contact (empty: none)"),
    "collision_class": ("", "its nuPlan class: active_front or stopped_track (empty: none)"),
    "contacts_not_at_fault": ("count", "contacts the ego was not at fault for (hit from behind, side, stopped)"),
    "contact_not_at_fault_object": ("", "instance token of the first such contact (empty: none)"),
    "contact_not_at_fault_class": ("", "its class: active_rear, active_lateral or stopped_ego"),
    "stop_line_overrun": ("bool", "crossed a binding stop line (red light)"),
    "stop_line_overruns": ("count", "binding stop lines crossed"),
    "crossing_overrun": ("bool", "took the crossing point of a road user still crossing"),
    "crossing_overruns": ("count", "such crossing points taken"),
    "progress": ("", "simulated over logged distance travelled"),
    "pet_paper": ("s", "the authors' centre time-headway, for comparison only"),
    "n_calls": ("count", "upper-layer calls made"),
    "calls_valid_first": ("count", "calls valid on the first answer"),
    "calls_clamped": ("count", "calls whose answer was clamped into the bounds"),
    "calls_valid": ("count", "calls with a valid θ after retries (clamped ones included)"),
    "calls_fallback": ("count", "calls without a valid θ (the θ in force kept)"),
    "calls_transport_error": ("count", "calls that failed in transport (server down, timeout, refused)"),
    "calls_skipped_busy": ("count", "upper-layer slots skipped because the previous call was still running"),
    "latency_mean_s": ("s", "mean upper-layer response time"),
    "solver_failures": ("count", "MPC solves that failed (fallback input used)"),
    "n_steps": ("count", "10 Hz control steps"),
    "solve_ms_median": ("ms", "median MPC solve time"),
    "wall_s": ("s", "wall-clock time of the run"),
}

#: trajectories/*.parquet columns (one row per control step)
TRAJECTORY_UNITS: dict[str, str] = {
    "t": "s", "s": "m (rear axle along the path)", "front_s": "m (front bumper)", "v": "m/s", "a": "m/s²",
    "u": "m/s² (MPC input)", "gap": "m (bumper gap to the nearest obstacle respected)", "obstacle_v": "m/s",
    "lead_gap": "m (bumper gap to the nearest road user ahead)", "lead_v": "m/s (its along-path speed, signed)",
    "N": "control steps (sim.dt, 0.1 s by default)", "Q": "", "R": "", "Q_h": "", "v_d": "m/s", "h_d": "s", "solve_time_ms": "ms",
}


def metrics_help() -> str:
    """A short units legend for ``--help`` epilogs."""
    short = ["min_pet", "min_headway", "min_ttc", "max_drac", "rms_acc", "rms_jerk", "collision_time",
             "collision_speed", "progress", "latency_mean_s", "solve_ms_median"]
    parts = [f"{k} ({METRIC_UNITS[k][0] or 'ratio'})" for k in short]
    return ("Units (SI): metrics.csv " + ", ".join(parts) + "; collision, *_overrun are booleans, "
            "*_overruns and contacts_not_at_fault counts. Trajectories: t s, s/front_s m, v m/s, a/u m/s², "
            "gap m, v_d m/s, h_d s, N control steps (sim.dt, 0.1 s by default). See docs/api.md.")
