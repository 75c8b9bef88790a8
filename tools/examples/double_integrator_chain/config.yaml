# Certified LEARNING config for the three-agent double-integrator chain (chain.py).
# Sections map onto corwa_crown.certify.CertifyConfig; system fields onto chain.ChainConfig.
#
# The problem: the anchor that agent 1 is tied to jumps anywhere in [-0.8, 0.8] m every
# step (16x the earlier designed example's +-0.05 m).  The prior
# (modal rows R, Lambda, delta designed from the linearised nominal law u = -p - 2.5 v;
# learned parts zero) then does not prove goal_1: agent 1's designed ultimate
# parallelogram {|l_k x| <= c_1k} reaches |p| = 0.333 m > 0.3 m, outside the goal box
# (the anchor term delta_1 grows linearly with the band; agents 2 and 3 see it damped by
# the springs).  The true ultimate deviation is smaller (|p_1| <= 0.8 / 6 = 0.133 m), so a
# better-shaped V can prove the goal: run.py shows round 0 refuting goal_1 with an
# onnxruntime-confirmed counterexample.
# Learned by CEGIS (train.cegis: the paper's loss, PGD counterexamples + 20 Gaussian
# variants, verification every round), as configs/train_platoon_learned.yaml does for the
# platoon: every policy pi_i = clip(linear law + MLP residual, last layer starting at 0),
# every V_i's network part phi_i (V_ik = |r_ik| + |phi_ik| + eps |z|_1), every barrier MLP
# and Upsilon.  Kept at the design: R, Lambda, delta (train.fixed_parameters) and the
# domain levels b (certificate.levels: fixed), so the verified modal boxes do not move
# while the networks train.  The goal query is GoalReach (certificate.goal_form: reach):
# inside the goal box or some V component above its level, which a learned phi can prove.
system:
  name: chain
  n_agents: 3
  dt: 0.1
  k_c: 0.2
  k_p: 1.0
  k_d: 2.5
  u_max: 8.0          # |u_lin| <= 7 on the operating box: no saturation, the modal inequalities are exact
  anchor: 0.8         # the learned variant (the designed goal parallelogram fits the goal box up to about 0.70)
  box: 2.0
  initial: 0.5
  goal: 0.3
  p_unsafe: 1.8
  h_level: 1.7       # barrier prior 1.7 - |p|: strictly negative on the unsafe set |p| >= 1.8
nets:
  hidden: [8]         # small networks: the verifier bounds them inside 3-6 input queries
  act: tanh
  V_components: 2     # one Lyapunov component per closed-loop mode (modal prior)
  V_features: 2       # one phi output per component
  V_quad_rank: 2      # one R row per component (the modal row)
  V_quad: abs
  V_abs: relu         # |x| = relu(x) + relu(-x): CROWN keeps the exact side on a box split at 0
  V_eps: 0.0001
  V_input: state
  pi_bound: clamp
  pi_net_scale: 0.0   # the policy residual's last layer starts at zero and is trained
  pi_anchor: true     # pi(x*, w*) = 0 whatever the weights
  h_net_scale: 0.1    # the barrier MLP starts small and random and is trained
  lambda_diag_hi: -0.01
  upsilon_diag_init: -5.0
  upsilon_offdiag_init: 0.01
  upsilon_diag_hi: 0.0
prior:
  lyapunov: true
  kind: modal         # R, Lambda and delta designed from the linearised closed loop
  modal_slack: 0.02
  modal_delta_floor: 0.01   # every Lyapunov output at x* is >= T * 0.01 = 1e-3
  phi_scale: 0.01     # phi's last layer starts small and nonzero (|.| has zero gradient at 0)
certificate:
  beta: 6.0
  levels: fixed       # b from the prior by the "init" rule (1.01 x max V on X_I), then constant
  init_factor: 1.01
  coordinates: modal
  goal_form: reach
  guard: true
  kinds: [lyapunov, barrier, barrier_init, barrier_unsafe, domain, init_level, goal]
train:
  seed: 0
  n_samples: 4000
  batch_size: 250
  lr: 0.003
  epochs: 10
  max_rounds: 8
  cex_variants: 20
  cex_sigma: 0.02
  verify_first: false # round 0 (learned parts zero) is verified by run.py from ONNX files
  # verdicts decided by box budgets (the same on a quiet or busy machine); the
  # timeouts and time budgets below are wall-clock safety caps, reported when hit
  verify_max_boxes: 50000
  final_max_boxes: 50000
  verify_timeout: 300.0
  final_timeout: 300.0
  final_budget: 900.0
  time_budget: 900.0
  cooperative: true
  train_policy: true
  fixed_parameters: ['V.*.R.weight', 'Lambda.*', 'delta.*']
  near_margin: 1.0    # attacked queries also add their points below the loss margin to the buffer
  # verifier search (also used by run.py's round 0 and ablation): up to 4 extra split
  # levels per call while the frontier is small, sparser attacks (a trained lyapunov_2:
  # 81 s / 1.1k boxes with the defaults, 30 s / 10.7k boxes with these, loaded machine)
  bab: {max_multi_split: 4, attack_every: 8}
  freeze_certified: true
  early_stop: true
  threads: 1
  progress: false
  loss:
    sigma_ctrl: 0.05
    margins:
      lyapunov: 0.0005  # < T delta_min = 1e-3 (the output at x*)
      goal: 0.01
    scales:
      lyapunov: 0.01
      barrier: 0.01
      goal: 0.05
      init_level: 0.05
export:
  onnx: true
