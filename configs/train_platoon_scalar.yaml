# The scalar learned-V platoon config (one neural V per follower, eigen prior, CEGIS):
# the default demo config before the modal vector certificate; it proves 18 of 21 queries
# (the Lyapunov decrease queries are refuted; docs/training.md explains why).
# Run it with: corwa demo --config configs/train_platoon_scalar.yaml
# Sections system, nets, certificate: as configs/platoon.yaml (same values).
# train  -> corwa_crown.train.config.TrainConfig (CEGIS; paper values in its docstring:
#           30,000 samples, 80/20 split, lr 1e-3 with decay, <= 50 epochs/round, <= 100 rounds;
#           this file uses smaller values to fit the demo's 300 s goal on 2 CPU cores)
# prior  -> corwa_crown.certify.PriorConfig, export -> corwa_crown.certify.ExportConfig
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
  n_samples: 4000
  val_fraction: 0.2
  batch_size: 250
  lr: 0.003
  lr_decay: 0.95
  epochs: 25
  max_rounds: 20
  cex_variants: 20
  cex_sigma: 0.02
  cex_per_query: 32
  buffer_cap: 20000
  buffer_batch: 256
  attack_samples: 4096
  attack_restarts: 16
  attack_steps: 30
  verify_timeout: 10.0
  final_timeout: 60.0
  final_budget: 120.0
  time_budget: 200.0
  cooperative: true
  freeze_certified: true
  early_stop: true
  threads: 1
  progress: true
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
  instance_timeout: 60.0
