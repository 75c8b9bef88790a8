# The speed-band chain certificate (docs/theory.md section 6.2): a 3-follower platoon
# source whose verified queries transfer to a chain of any length up to the limit
# that reuse computes (corwa reuse; about 2.5 million followers with these constants).
# Sections: system -> corwa_crown.scenarios.platoon.system.PlatoonConfig, band -> corwa_crown.scenarios.band.queries.BandConfig.
# Units: m, m/s, m/s^2, s.
system:
  name: platoon
  n_followers: 3
  dt: 0.1
  s_star: 20.0
  v_star: 15.0
  s_min: 5.0
  u_max: 5.0
  operating:
    s: [0.0, 40.0]
    v: [9.0, 21.0]
  # headway error e = s - s* - h (v - v*) within +-3.5 m here (band.init_a)
  initial:
    s: [18.5, 21.5]
    v: [14.2, 15.8]
  # contains {|e| <= goal_a, dist(v, leader band) <= goal_g}
  goal:
    s: [13.0, 27.0]
    v: [12.5, 17.5]
  leader:
    kind: random
    speed: 15.0
    speed_range: [13.5, 16.5]    # the band [L, H]: the certificate's g = dist(v, band)
    accel_range: [-1.0, 1.0]     # not used by this certificate (the model (P) reads v_0(k) only)
    initial_speed_range: [13.5, 16.5]
    hold_steps: 10
    trace_csv: leader_trace.csv
  # k_v must be 1 / headway: the headway error then decays on its own, e+ = (1 - T h k_s) e
  nominal:
    k_s: 0.4
    k_v: 0.4
    headway: 2.5
band:
  rate_a: 0.95          # Lambda_aa = -0.95 h k_s
  kappa_factor: 1.02    # Lambda_ga = 1.02 k_s
  delta_a: 1.0e-7       # slack; the chain's goal level grows by about 3.6e-7 m/s per follower
  delta_g: 1.0e-7
  box_a: 3.51           # verified box {|e| <= 3.51 m, dist(v, band) <= 2.45 m/s}: no saturation there
  box_g: 2.45
  init_a: 3.501
  init_g: 0.001
  goal_a: 0.5
  goal_g: 0.9
  barrier_rate: 6.0
