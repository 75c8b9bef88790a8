# Certify config for the three-agent double-integrator chain (chain.py).
# Sections map onto corwa_crown.certify.CertifyConfig; system fields onto chain.ChainConfig.
system:
  name: chain
  n_agents: 3
  dt: 0.1
  k_c: 0.2
  k_p: 1.0
  k_d: 2.5
  u_max: 8.0
  anchor: 0.05
  box: 2.0
  initial: 0.5
  goal: 0.3
  p_unsafe: 1.8
nets:
  hidden: [16, 16]
  V_components: 2     # one Lyapunov component per closed-loop mode (modal prior)
  V_quad_rank: 2
  V_quad: abs
  V_abs: relu
  V_eps: 0.0001
  V_input: state
  pi_net_scale: 0.0   # the policy is the clipped linear law (designed)
  pi_anchor: true
  h_net_scale: 0.0    # the barrier is the distance prior (designed)
  lambda_diag_hi: -0.01
  upsilon_diag_init: -5.0
  upsilon_offdiag_init: 0.01
  upsilon_diag_hi: 0.0
prior:
  lyapunov: true
  kind: modal         # V, Lambda and delta designed from the linearised closed loop
  modal_slack: 0.02
  modal_delta_floor: 0.01
  phi_scale: 0.0      # V is the modal design alone (its learned part starts at zero)
certificate:
  beta: 6.0
  levels: init
  init_factor: 1.01
  coordinates: modal
  guard: true
  kinds: [lyapunov, barrier, barrier_init, barrier_unsafe, domain, init_level, goal]
train:
  seed: 0
  verify_first: true  # the designed certificate is verified before any training
  max_rounds: 3
  # verdicts decided by box budgets (the same on a quiet or busy machine); the
  # timeouts and time budgets below are wall-clock safety caps, reported when hit
  verify_max_boxes: 50000
  final_max_boxes: 50000
  verify_timeout: 120.0
  final_timeout: 120.0
  final_budget: 900.0
  time_budget: 900.0
  train_policy: false
  progress: false
export:
  onnx: true
