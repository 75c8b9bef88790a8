system:
  name: platoon
  n_followers: 3
  dt: 0.1
  s_star: 20.0
  v_star: 15.0
  s_min: 5.0
  u_max: 5.0
  operating:
    s:
    - 0.0
    - 40.0
    v:
    - 9.0
    - 21.0
  initial:
    s:
    - 12.0
    - 28.0
    v:
    - 13.0
    - 17.0
  goal:
    s:
    - 15.0
    - 25.0
    v:
    - 12.5
    - 17.5
  leader:
    kind: constant
    speed: 15.0
    speed_range:
    - 13.5
    - 16.5
    accel_range:
    - -1.0
    - 1.0
    initial_speed_range:
    - 13.5
    - 16.5
    hold_steps: 10
    trace_csv: leader_trace.csv
  nominal:
    k_s: 0.3
    k_v: 1.5
    headway: 1.0
nets:
  hidden:
  - 16
  - 16
  act: relu
  V_features: 8
  V_eps: 0.005
  V_quad_rank: 2
  V_quad: abs
  V_phi: abs
  h_net_scale: 0.1
  pi_bound: clamp
  pi_net_scale: 0.0
  pi_anchor: true
  lambda_diag_init: -0.18
  lambda_diag_hi: -0.01
  lambda_offdiag_init: 0.05
  upsilon_diag_init: -1.0
  upsilon_diag_hi: 0.0
  upsilon_offdiag_init: 0.1
  delta_init: 0.009
  headway_tau: 1.0
  headway_margin: 0.5
  headway_unit: 10.0
certificate:
  beta: 6.0
  guard: true
  levels: beta
  init_factor: 1.05
  init_grid: 33
  goal_factor: 1.0
  margins:
    e_V: 0.0
    e_h: 0.0
    eps0: 0.01
    unsafe: 0.0
    domain: 0.0
    init_level: 0.0
    goal: 0.0
  kinds:
  - lyapunov
  - barrier
  - barrier_init
  - barrier_unsafe
  - domain
  - init_level
  - goal
