# Reduced config for CI (corwa demo --quick): runs the whole pipeline in ~1-2 min;
# does not aim for all-unsat.  See configs/train_platoon.yaml for the fields.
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
  act: tanh
  V_features: 8
  V_eps: 0.005
  V_quad_rank: 2
  V_quad: square
  h_net_scale: 0.1
  pi_bound: clamp
  pi_net_scale: 0.0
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
train:
  seed: 0
  n_samples: 600
  val_fraction: 0.2
  batch_size: 300
  lr: 0.003
  lr_decay: 0.95
  epochs: 2
  max_rounds: 1
  cex_variants: 20
  cex_sigma: 0.02
  cex_per_query: 32
  buffer_cap: 20000
  buffer_batch: 256
  attack_samples: 1024
  attack_restarts: 4
  attack_steps: 10
  verify_timeout: 2.0
  final_timeout: 3.0
  final_budget: 40.0
  time_budget: 30.0
  cooperative: true
  freeze_certified: true
  early_stop: true
  threads: 1
  progress: false
  loss:
    sigma_ctrl: 0.05
    sigma_clf: 1.0
    sigma_cbf: 1.0
    cex_weight: 1.0
    margins:        # hinge slacks; lyapunov must stay << T * delta
      lyapunov: 0.0002
      barrier: 0.0005
      barrier_init: 0.02
      barrier_unsafe: 0.01
      domain: 0.05
      init_level: 0.01
      goal: 0.005
    scales:
      lyapunov: 0.01
      barrier: 0.01
      goal: 0.05
      init_level: 0.05
prior:
  lyapunov: true
  V_scale: 1.0
  phi_scale: 0.1
export:
  onnx: true
  reverify_onnx: false
  instance_timeout: 10.0
