# Certified LEARNING for the 3-follower platoon (issue 15): the modal design of
# configs/train_platoon.yaml is the prior, and the problem is one the prior alone does not
# prove: the leader's speed band is 13-17 m/s (the demo's 13.5-16.5 widened by 1/3).  The
# designed ultimate bound of follower 3 then leaves the goal box (the parallelogram
# {|y| <= c_3} sticks out by 0.17 m / m/s; goal_3 is refuted, 3 % of its sampled inputs).
# Learned on top of the prior by CEGIS (train.cegis, the paper's loss, PGD counterexamples
# + 20 Gaussian variants, verification every round): every policy pi_i = clipped (linear law
# + MLP residual), every V_i's network part phi_i (V_i = |modal rows| + |phi_i| + eps|z|),
# every barrier's MLP part and Upsilon.  Kept at the design: the modal rows R, Lambda, delta
# and the domain levels b (certificate.levels: fixed, from the prior), so the verified
# modal coordinates and boxes do not move while the networks train.  The goal query is
# stated as GoalReach (certificate.goal_form: reach): inside the goal box or some V
# component above its level, so a learned phi can prove it (certificate/goal_reach.py).
# Run: python3 tools/platoon_learned.py --out DIR  (or corwa demo --config this file)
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
    speed_range: [13.0, 17.0]
    accel_range: [-1.0, 1.0]
    initial_speed_range: [13.0, 17.0]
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
  hidden: [8]        # small networks: the verifier bounds them inside 4-5 input queries
  act: tanh
  V_components: 2     # one per closed-loop mode
  V_features: 2       # one phi output per component
  V_eps: 0.0001       # eps |z|_1 keeps each component positive definite; tiny so it
                      # barely perturbs the modal inequalities
  V_quad_rank: 2      # one R row per component (the modal row)
  V_quad: abs
  V_abs: relu         # |x| = relu(x) + relu(-x): CROWN keeps the exact side on a box split at 0
  V_input: state
  h_net_scale: 0.1   # the barrier's MLP part starts random (small) and is trained
  pi_bound: clamp
  pi_net_scale: 0.0   # the policy's MLP residual starts at zero (its last layer) and is trained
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
  # the barrier query with the successor's headway kink split into two outputs (min = the
  # one-output query: the same claim) plus a second CROWN pass with the other ReLU slopes
  # (issue 17): barrier_1 / 2 / 3 need 78 / 314 / 944 boxes instead of 323 / 2,363 / 8,544,
  # every other query and the trained nets unchanged
  barrier_split: true
  beta: 6.0
  levels: fixed       # b: the "init" rule on the prior (1.03 x max V on X_I, Lambda b + delta <= 0), then constant
  init_factor: 1.03   # room for the learned phi on X_I (init_level proves V < b)
  coordinates: modal
  goal_form: reach    # goal query that a learned V can help (certificate/goal_reach.py)
  guard: true         # used by the queries that stay in state coordinates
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
  epochs: 10
  max_rounds: 20
  cex_variants: 20
  cex_sigma: 0.02
  cex_per_query: 32
  buffer_cap: 20000
  buffer_batch: 256
  attack_samples: 4096
  attack_restarts: 16
  attack_steps: 30
  verify_first: false # round 0 (learned parts zero) is verified separately (platoon_learned.round_zero)
  # The verdicts are decided by box budgets (per query), the same on a quiet or a busy
  # machine; the hardest proof (a trained lyapunov_2) needs about 34,000 boxes.  The
  # timeouts and time budgets below are wall-clock safety caps, reported when hit.
  verify_max_boxes: 150000
  final_max_boxes: 150000
  verify_timeout: 900.0
  final_timeout: 900.0
  final_budget: 3600.0
  time_budget: 3600.0
  cooperative: true
  train_policy: true
  # designed parts kept: modal rows, Lambda, delta (levels are fixed above)
  fixed_parameters: ['V.*.R.weight', 'Lambda.*', 'delta.*']
  near_margin: 1.0    # attacked queries also add their points with output < the loss margin to the buffer
  # verifier search: up to 4 extra split levels per call while the frontier is small and
  # sparser attacks (measured on a trained lyapunov_2: timeout at 150 s with the defaults,
  # unsat in 88 s / 16.9k boxes with these, both on a loaded 2-core machine)
  bab: {max_multi_split: 4, attack_every: 8}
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
      lyapunov: 0.001   # < T delta_min = 3e-3 (the output at x*)
      barrier: 0.0005
      barrier_init: 0.02
      barrier_unsafe: 0.01
      domain: 0.05
      init_level: 0.01
      goal: 0.01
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
  phi_scale: 0.01      # phi's last layer starts small and nonzero (|.| has zero gradient at 0)
export:
  onnx: true
  reverify_onnx: false
  instance_timeout: 120.0   # timeout column of instances.csv (file-based re-verification is slower than in-memory)
