# Demo / default config: the certified 3-follower platoon (corwa demo).
# A *modal vector* certificate: each follower has one Lyapunov component per mode of its
# closed loop (nets.V_components = 2), Lambda and delta over the 6 components are designed
# from the nominal law's linearisation (prior.kind = modal, train/priors.py), and the on-D
# queries are stated in modal coordinates (certificate.coordinates = modal,
# certificate/modal.py).  docs/theory.md sections 5.10-5.11 state what that proves;
# docs/training.md why the scalar learned V (configs/train_platoon_scalar.yaml) cannot
# certify this chain and how the set sizes and gains below were chosen.
# Sections: system -> PlatoonConfig, nets -> NetsConfig, certificate -> CertificateConfig,
# train -> TrainConfig, prior -> corwa_crown.certify.PriorConfig, export -> ExportConfig.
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
  # +-4 m, +-1.5 m/s (initial speeds anywhere in the leader's range): with these gains no
  # follower's control saturates anywhere in its domain (the modal inequalities are exact
  # only without saturation)
  initial:
    s: [16.0, 24.0]
    v: [13.5, 16.5]
  goal:
    s: [15.0, 25.0]
    v: [12.5, 17.5]
  leader:
    kind: constant
    speed: 15.0
    speed_range: [13.5, 16.5]
    accel_range: [-1.0, 1.0]
    initial_speed_range: [13.5, 16.5]
    hold_steps: 10
    trace_csv: leader_trace.csv
  # u = k_s (s - s* - headway (v - v*)) + k_v (v_pred - v), clipped to +-u_max.
  # Softer than configs/train_platoon_scalar.yaml (0.3, 1.5, 1.0): modes 0.993 / 0.930
  # per step, and |u| <= 4.6 m/s^2 on every domain (docs/training.md, "modal design")
  nominal:
    k_s: 0.05
    k_v: 0.7
    headway: 1.5
nets:
  hidden: [16, 16]
  act: tanh
  V_components: 2     # one per closed-loop mode
  V_features: 8
  V_eps: 0.0001       # eps |z|_1 keeps each component positive definite; tiny so it
                      # barely perturbs the modal inequalities
  V_quad_rank: 2      # one R row per component (the modal row)
  V_quad: abs
  V_abs: relu         # |x| = relu(x) + relu(-x): CROWN keeps the exact side on a box split at 0
  V_input: state
  h_net_scale: 0.1
  pi_bound: clamp
  pi_net_scale: 0.0   # the policy is the clipped nominal law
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
  levels: init        # b: smallest levels with Lambda b + delta <= 0 above 1.01 x max V on X_I
  init_factor: 1.01
  coordinates: modal
  guard: true         # used by the queries that stay in state coordinates
  # barrier query with the successor's headway kink split into two outputs (min = the one-output
  # query, the same claim) plus a second CROWN pass with the other ReLU slopes: barrier_1 / 2 / 3
  # need 24 / 98 / 180 boxes instead of 59 / 383 / 2306 (issue 17)
  barrier_split: true
  margins:
    e_V: 0.0
    e_h: 0.0
    eps0: 0.01
    unsafe: 0.0
    domain: 0.0
    init_level: 0.0
    goal: 0.0
  kinds: [lyapunov, barrier, barrier_init, barrier_unsafe, domain, init_level, goal]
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
  verify_first: true  # the designed certificate is verified before any training
  # The verdicts are decided by box budgets (per query), the same on a quiet or a busy machine
  # (the largest proof, barrier_3 with barrier_split, needs 180 boxes); the timeouts and time
  # budgets are wall-clock safety caps, generous on purpose and reported when hit.
  verify_max_boxes: 50000
  final_max_boxes: 50000
  verify_timeout: 600.0
  final_timeout: 600.0
  final_budget: 1200.0
  time_budget: 1800.0
  cooperative: true
  train_policy: false
  freeze_certified: true
  early_stop: true
  threads: 1
  progress: true
  loss:
    sigma_ctrl: 0.05
    sigma_clf: 1.0
    sigma_cbf: 1.0
    cex_weight: 1.0
    margins:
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
  kind: modal
  modal_slack: 0.02         # rates 2 % slower, gains 2 % larger than the design: strict inequalities
  modal_delta_floor: 0.03   # delta_i >= 0.03: every Lyapunov output >= T * 0.03 = 3e-3
  V_scale: 1.0
  phi_scale: 0.0
export:
  onnx: true
  reverify_onnx: false
  instance_timeout: 120.0   # timeout column of instances.csv (file-based re-verification is slower than in-memory)
