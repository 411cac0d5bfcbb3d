# Parameters of every Defender node: defender_node --name d1 --ros-args --params-file config/defender.yaml
# Generated from the defaults in target_protection/core/params.py (units and meaning documented there)
# by `defender_node --dump-params`; test_ros.py checks that the two agree.
/**:
  ros__parameters:
    control_rate_hz: 100.0
    target_ground:
      initial_std: [0.05, 0.05, 3.141592653589793, 0.5, 0.2, 0.05]
      process_std: [0.01, 0.01, 0.1, 0.6, 0.07, 0.0001]
      measurement_std: 0.02
      gate_probability: 0.999
      lost_after_rejections: 3
      reinit_consistent_fixes: 3
      max_speed: 1.0
      max_lag_s: 0.5
      future_tolerance_s: 0.001
      zupt_enabled: true
      zupt_enter_speed: 0.02
      zupt_position_noise_scale: 0.1
      zupt_yaw_rate_std: 0.33
      zupt_start_speed_std: 0.15
      zupt_start_yaw_rate_std: 0.5
      zupt_lateral_std: 0.03
      zupt_entry_window_s: 1.0
      zupt_entry_heading_std: 0.66
      zupt_unresolved_lateral: false
    target_aerial:
      initial_std: [1.0, 1.0, 3.141592653589793, 0.5, 0.3, 0.2]
      process_std: [0.03, 0.03, 0.2, 0.3, 0.1, 0.07]
      measurement_std: 0.02
      gate_probability: 0.999
      lost_after_rejections: 5
      reinit_consistent_fixes: 4
      max_speed: 2.0
      max_lag_s: 0.5
      future_tolerance_s: 0.001
      zupt_enabled: false
      zupt_enter_speed: 0.02
      zupt_position_noise_scale: 0.1
      zupt_yaw_rate_std: 0.33
      zupt_start_speed_std: 0.15
      zupt_start_yaw_rate_std: 0.5
      zupt_lateral_std: 0.03
      zupt_entry_window_s: 1.0
      zupt_entry_heading_std: 0.66
      zupt_unresolved_lateral: false
    phase_filter: {initial_std: 0.5, process_std: 0.15, rate_std: 0.15, rate_time_constant: 0.5,
      offset_drift_std: 0.03, measurement_std: 0.02, raw_centre_weight: 0.6, raw_centre_weight_intruder: 0.0,
      centre_outlier_nis: 30.0, estimate_std: 0.03, min_radius: 0.05, gap_guard: 0.05,
      radial_band: 0.0, missing_scans: 8, gate_probability: 0.999, reinit_after_rejections: 2,
      neighbour_law_limit: 0.5}
    encirclement: {r_min: 0.5, k_phi: 2.1, kappa: 0.0, k_r: 15.0, k_omega: 1.1, nominal_speed_time_constant: 1.0,
      omega_min: 0.0, omega_max: 3.0, phase_servo_limit: 0.2, approach_limit: 0.0,
      separation: 0.0, join_clearance: 0.0, closing_time: 0.0, closing_floor: 0.3,
      height_over_ground: 0.5, height_over_intruder: 0.0, acceleration_lead: 0.15,
      acceleration_time_constant: 0.07}
    flocking: {spacing: 0.95, interaction_ratio: 1.2, sigma_epsilon: 0.1, bump_h: 0.2,
      action_a: 5.0, action_b: 5.0, c1_alpha: 5.0, c2_alpha: 1.5, c1_gamma: 2.5, c2_gamma: 1.5,
      max_speed: 1.0, arrival_factor: 1.5, association_gate: 0.2, velocity_gain: 0.4,
      max_velocity_lead: 0.5, response_time: 0.14, rim_max_turn: 0.7853981633974483,
      rim_rank: false, rim_rank_turn_gain: 1.1, rim_gap: false}
    neutralization: {shrink_rate: 0.25, r_stop: 0.02, adaptive: true, breach_distance: 0.3,
      breach_time_fraction: 0.5, max_shrink_rate: 0.6}
    mission: {r_detec: 3.5, r_safe: 1.0, detect_scans: 3, detect_window_s: 0.5, zone_hysteresis: 0.3,
      intruder_lost_timeout_s: 2.0, takeoff_tolerance: 0.05}
    yaw: {enabled: true, field_of_view: 6.283185307179586, fov_margin: 0.26, min_distance: 0.1,
      search_lead: 1.5, sweep_period_s: 2.0}
