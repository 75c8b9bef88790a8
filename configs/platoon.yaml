# Certified 3-follower vehicle platoon (discrete time, T = 0.1 s).
# Units: m, m/s, m/s^2, s.  Sections map onto dataclasses:
#   system      -> corwa_crown.scenarios.platoon.system.PlatoonConfig (the "name" key picks the registry entry)
#   nets        -> corwa_crown.nets.NetsConfig
#   certificate -> corwa_crown.certificate.CertificateConfig
# Load with corwa_crown.certificate.load_platoon_setup("configs/platoon.yaml").
system:
  name: platoon
  n_followers: 3
  dt: 0.1
  s_star: 20.0          # desired spacing
  v_star: 15.0          # desired speed (= nominal leader speed)
  s_min: 5.0            # unsafe: s < s_min
  u_max: 5.0            # |u| <= u_max
  operating:            # X_i: where every condition is checked (contains the unsafe strip s < s_min)
    s: [0.0, 40.0]
    v: [9.0, 21.0]
  initial:              # X_I,i (+-4 m, +-1.5 m/s: no saturation on the modal domains; docs/training.md)
    s: [16.0, 24.0]
    v: [13.5, 16.5]
  goal:                 # G_i (contains (s*, v*))
    s: [15.0, 25.0]
    v: [12.5, 17.5]
  leader:
    kind: constant      # constant | random | trace
    speed: 15.0
    speed_range: [13.5, 16.5]    # v_0 in this range at all times (certificate assumption)
    accel_range: [-1.0, 1.0]     # (v_0+ - v_0)/T in this range (certificate assumption)
    initial_speed_range: [13.5, 16.5]
    hold_steps: 10
    trace_csv: leader_trace.csv  # used when kind = trace (package data folder, then CWD)
  nominal:              # u = k_s (s - s* - headway (v - v*)) + k_v (v_pred - v), clipped
    k_s: 0.05
    k_v: 0.7
    headway: 1.5        # constant time-headway [s]: string stable (0 = constant spacing, string unstable)

nets:
  hidden: [16, 16]
  act: tanh
  V_features: 8
  V_eps: 0.05
  V_quad_rank: 2
  h_net_scale: 0.1
  pi_bound: clamp       # clamp | tanh
  pi_net_scale: 0.0     # 0: policy starts as the clipped nominal law
  lambda_diag_init: -0.2   # nominal law contracts ~2.5 %/step (slow pole -0.25 1/s)
  lambda_diag_hi: -0.01
  lambda_offdiag_init: 0.1
  upsilon_diag_init: -1.0
  upsilon_diag_hi: 0.0
  upsilon_offdiag_init: 0.1
  delta_init: 0.05
  headway_tau: 1.0
  headway_margin: 0.5
  headway_unit: 10.0

certificate:
  beta: 4.0             # domain levels b = beta * c, c = (-Lambda)^-1 delta
  guard: true           # on-D conditions only claimed where V_j <= b_j
  margins:
    e_V: 0.0            # Theorem-3 error terms: 0 for the exact discrete model
    e_h: 0.0
    eps0: 0.01          # h >= eps0 on the initial set
    unsafe: 0.0
    domain: 0.0
    init_level: 0.0
    goal: 0.0
  kinds: [lyapunov, barrier, barrier_init, barrier_unsafe, domain, init_level, goal]
