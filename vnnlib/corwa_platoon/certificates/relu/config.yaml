system:
  name: platoon
  factory: corwa_crown.scenarios.platoon.system:platoon_factory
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
    - 16.0
    - 24.0
    v:
    - 13.5
    - 16.5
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
    - 13.0
    - 17.0
    accel_range:
    - -1.0
    - 1.0
    initial_speed_range:
    - 13.0
    - 17.0
    hold_steps: 10
    trace_csv: leader_trace.csv
  nominal:
    k_s: 0.05
    k_v: 0.7
    headway: 1.5
nets:
  hidden:
  - 8
  act: relu
  V_features: 2
  V_eps: 0.0001
  V_quad_rank: 2
  V_quad: abs
  V_phi: abs
  V_input: state
  V_components: 2
  V_abs: relu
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
  levels: fixed
  level_values:
  - 2.608948002086335
  - 1.7800092151274056
  - 2.609361052738298
  - 2.317649955430182
  - 2.6094779445993765
  - 2.8737902322797932
  init_factor: 1.03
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
  coordinates: modal
  goal_form: reach
